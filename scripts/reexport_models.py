"""Re-export shipped models from their checkpoints with the current exporter, keeping each card's facts.

The exporter's graphs change when the export gets faster (e.g. the folded policy graph); the weights do not.
For every named model whose card names a checkpoint that is still here, this writes new graphs and a new card
that keeps the old card's training section, evaluation summary and checkpoint, and records the old policy
graph's sha256 under ``reexported_from``. Models without their checkpoint are left as they are (named in
the output).

    .venv/bin/python scripts/reexport_models.py dmca dmca-lc      # from models/
    .venv/bin/python scripts/reexport_models.py --untrained-seed 0 untrained
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="+", help="model names in --models")
    ap.add_argument("--models", type=Path, default=ROOT / "models", help="models folder (default: models/)")
    ap.add_argument("--untrained-seed", type=int, default=None,
                    help="re-create the model named 'untrained' from this initialisation seed")
    args = ap.parse_args(argv)

    import torch

    from dmca.training.export import export_onnx
    from dmca.training.model import DMCANet, NetConfig, load_checkpoint

    torch.set_num_threads(1)
    status = 0
    for name in args.names:
        card_path = args.models / f"{name}.json"
        if not card_path.is_file():
            print(f"{name}: no card {card_path}", file=sys.stderr)
            status = 2
            continue
        old = json.loads(card_path.read_text())
        if name == "untrained" and args.untrained_seed is not None:
            torch.manual_seed(args.untrained_seed)
            net = DMCANet(NetConfig.from_dict(old["net_config"]))
        else:
            ckpt = Path(str(old.get("checkpoint") or ""))
            if not old.get("checkpoint") or not (ROOT / ckpt).is_file():
                print(f"{name}: left as it is (its checkpoint {ckpt or '(none)'} is not here)")
                continue
            net, _ = load_checkpoint(ROOT / ckpt)
        keep = {k: old[k] for k in ("training", "evaluation", "checkpoint") if old.get(k) is not None}
        keep["reexported_from"] = {"policy_sha256": old["graphs"]["policy"]["sha256"],
                                   "created_utc": old.get("created_utc")}
        with tempfile.TemporaryDirectory() as tmp:
            res = export_onnx(net, tmp, name, keep)
            for p in res.paths:
                shutil.move(str(p), args.models / p.name)
        card = json.loads(card_path.read_text())
        pol = card["graphs"]["policy"]
        print(f"{name}: policy graph {old['graphs']['policy']['bytes']} -> {pol['bytes']} bytes, parity "
              f"{card['parity_max_abs_diff']}")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
