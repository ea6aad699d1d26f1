"""``dmca export``: a checkpoint (or an untrained net) -> ``OUT/NAME.links.onnx``, ``NAME.policy.onnx``,
``NAME.json``.

    dmca export --checkpoint runs/dmca/best.pt --out models/ --name dmca
    dmca export --untrained --seed 0 --out models/ --name untrained
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from dmca.errors import UserError
from dmca.training import require_torch


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, help="checkpoint file written by training (e.g. best.pt)")
    src.add_argument("--untrained", action="store_true", help="export a randomly initialised network")
    parser.add_argument("--out", type=Path, default=Path("models"), help="output folder (default: models/)")
    parser.add_argument("--name", default="dmca", help="model name: files NAME.links.onnx, NAME.policy.onnx, "
                        "NAME.json (default: dmca)")
    parser.add_argument("--seed", type=int, default=0,
                        help="initialisation seed for --untrained (default: 0)")
    parser.add_argument("--encoder", choices=("attention", "lstm"), default="attention",
                        help="encoder of the --untrained net (default: attention)")
    parser.add_argument("--no-communicate", action="store_true",
                        help="--untrained net without the communication aggregation")
    parser.add_argument("--evaluation", type=Path, default=None,
                        help="a JSON file whose content becomes the card's evaluation summary")


def _card_extra_from_metadata(meta: dict[str, Any]) -> dict[str, Any]:
    """Training facts for the card from checkpoint metadata (either checkpoint format)."""
    extra: dict[str, Any] = {}
    training: dict[str, Any] = dict(meta.get("training") or {})
    recipe = meta.get("recipe", meta.get("train_config"))
    if recipe is not None:
        training["recipe"] = recipe
    seed = meta.get("seed")
    if seed is None and isinstance(recipe, dict):
        seed = recipe.get("seed")
    if seed is not None:
        training["seed"] = seed
    wall = meta.get("wall_time_s", meta.get("wall_s"))
    if wall is not None:
        training["wall_time_s"] = float(wall)
    if "iteration" in meta:
        training["iteration"] = int(meta["iteration"])
    if meta.get("best") is not None and math.isfinite(float(meta["best"])):
        training["best_validation_score"] = float(meta["best"])
    if meta.get("averaged_iterations"):  # a weight average (scripts/average_checkpoints.py)
        training["averaged_iterations"] = [int(i) for i in meta["averaged_iterations"]]
    extra["training"] = training
    if meta.get("evaluation") is not None:
        extra["evaluation"] = meta["evaluation"]
    return json.loads(json.dumps(extra, default=str))  # plain JSON only


def run(args: argparse.Namespace) -> int:
    require_torch("dmca export")
    import torch

    from dmca.training.export import export_onnx
    from dmca.training.model import DMCANet, NetConfig, load_checkpoint

    torch.set_num_threads(1)
    if args.untrained:
        torch.manual_seed(int(args.seed))
        net = DMCANet(NetConfig(encoder=args.encoder, communicate=not args.no_communicate))
        extra: dict[str, Any] = {
            "training": {
                "recipe": "untrained (random initialisation)", "seed": int(args.seed), "wall_time_s": 0.0
            }
        }
    else:
        ckpt: Path = args.checkpoint
        if not ckpt.is_file():
            raise UserError(f"checkpoint {ckpt} does not exist; pass the best.pt of a training run")
        try:
            net, meta = load_checkpoint(ckpt)
        except Exception as exc:  # noqa: BLE001 - any load failure is a bad file for the user
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise UserError(f"cannot read checkpoint {ckpt}: {msg}") from exc
        extra = _card_extra_from_metadata(meta)
        extra["checkpoint"] = str(ckpt)
    if args.evaluation is not None:
        try:
            extra["evaluation"] = json.loads(Path(args.evaluation).read_text())
        except (OSError, ValueError) as exc:
            raise UserError(f"cannot read evaluation summary {args.evaluation}: {exc}") from exc
    try:
        res = export_onnx(net, args.out, args.name, extra)
    except ValueError as exc:
        raise UserError(str(exc)) from exc
    except OSError as exc:
        raise UserError(f"cannot write to {args.out}: {exc}") from exc
    diff = ", ".join(f"{k} {v:.1e}" for k, v in res.max_abs_diff.items())
    print(f"wrote {res.links}, {res.policy}, {res.card} ({'/'.join(sorted(set(res.exporter.values())))} "
          f"exporter; onnxruntime vs torch max abs diff: {diff})")
    return 0
