"""Average the weights of several checkpoints of one fine-tuning run into one checkpoint (a "model soup",
Wortsman et al. 2022; stochastic weight averaging, Izmailov et al. 2018).

Why: PPO on this network swings from one checkpoint to the next (held-out selection score 0.35-0.77 between
checkpoints 10 iterations apart), and averaging checkpoints that share a start and a learning rate lands in
the middle of the basin they wander around. With --weights it interpolates instead: fine-tunes of one parent
by different recipes stay linearly connected (Wortsman et al. 2022), so a point between two of them can keep
some of each one's gains. The result is an ordinary checkpoint: score it with scripts/select_checkpoint.py
and export it with `dmca export`.

Usage: .venv/bin/python scripts/average_checkpoints.py --out runs/soup.pt [--weights W,W,...] CKPT [CKPT ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch


def average(paths: list[Path], weights: list[float] | None = None) -> dict:
    """Average of the ``model`` state dicts, uniform or with ``weights`` (one per checkpoint, >= 0, any sum:
    they are normalised); the other fields come from the latest checkpoint."""
    if weights is not None and (len(weights) != len(paths) or min(weights) < 0 or sum(weights) <= 0):
        raise ValueError(f"--weights needs one non-negative number per checkpoint ({len(paths)}) with a "
                         f"positive sum, got {weights}")
    w = torch.tensor(weights if weights is not None else [1.0] * len(paths), dtype=torch.float64)
    w = w / w.sum()
    cks = [torch.load(p, weights_only=False, map_location="cpu") for p in paths]
    nets = {json.dumps(c["net_config"], sort_keys=True) for c in cks}
    if len(nets) != 1:
        raise ValueError("the checkpoints have different network configs; average only checkpoints of one "
                         "architecture (one run, or runs started from one checkpoint)")
    last = max(cks, key=lambda c: (c.get("wall_s", 0.0), c.get("iteration", 0)))
    model = {}
    for k, v in cks[0]["model"].items():
        if v.is_floating_point():
            stack = torch.stack([c["model"][k].to(torch.float64) for c in cks])
            model[k] = torch.tensordot(w, stack, dims=1).to(v.dtype)
        else:
            model[k] = v
    out = {k: last[k] for k in ("iteration", "wall_s", "net_config", "train_config") if k in last}
    out.update(model=model, best=None, averaged=[str(p) for p in paths],
               averaged_iterations=[c.get("iteration") for c in cks], averaged_weights=w.tolist())
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoints", nargs="+", type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--weights", default=None,
                    help="comma-separated, one weight per checkpoint (normalised to sum 1); default: uniform")
    a = ap.parse_args()
    missing = [str(p) for p in a.checkpoints if not p.is_file()]
    if missing:
        print(f"average_checkpoints: no such checkpoint: {', '.join(missing)}", file=sys.stderr)
        return 2
    try:
        weights = None if a.weights is None else [float(x) for x in a.weights.split(",")]
    except ValueError:
        print(f"average_checkpoints: --weights must be comma-separated numbers, one per checkpoint "
              f"(e.g. 0.5,0.5), got {a.weights!r}", file=sys.stderr)
        return 2
    try:
        avg = average(a.checkpoints, weights)
    except ValueError as exc:
        print(f"average_checkpoints: {exc}", file=sys.stderr)
        return 2
    a.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(avg, a.out)
    print(f"{a.out}: average of {len(a.checkpoints)} checkpoints")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
