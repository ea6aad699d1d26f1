"""Average the weights of several checkpoints of one fine-tuning run into one checkpoint (a "model soup",
Wortsman et al. 2022; stochastic weight averaging, Izmailov et al. 2018).

Why: PPO on this network swings from one checkpoint to the next (held-out selection score 0.35-0.77 between
checkpoints 10 iterations apart), and averaging checkpoints that share a start and a learning rate lands in
the middle of the basin they wander around. The result is an ordinary checkpoint: score it with
scripts/select_checkpoint.py and export it with `dmca export`.

Usage: .venv/bin/python scripts/average_checkpoints.py --out runs/soup.pt CKPT [CKPT ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch


def average(paths: list[Path]) -> dict:
    """Uniform average of the ``model`` state dicts; the other fields come from the latest checkpoint."""
    cks = [torch.load(p, weights_only=False, map_location="cpu") for p in paths]
    nets = {json.dumps(c["net_config"], sort_keys=True) for c in cks}
    if len(nets) != 1:
        raise ValueError("the checkpoints have different network configs; average only checkpoints of one "
                         "architecture (one run, or runs started from one checkpoint)")
    last = max(cks, key=lambda c: (c.get("wall_s", 0.0), c.get("iteration", 0)))
    model = {}
    for k, v in cks[0]["model"].items():
        stack = torch.stack([c["model"][k].to(torch.float64) for c in cks])
        model[k] = stack.mean(0).to(v.dtype) if v.is_floating_point() else v
    out = {k: last[k] for k in ("iteration", "wall_s", "net_config", "train_config") if k in last}
    out.update(model=model, best=None, averaged=[str(p) for p in paths],
               averaged_iterations=[c.get("iteration") for c in cks])
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoints", nargs="+", type=Path)
    ap.add_argument("--out", required=True, type=Path)
    a = ap.parse_args()
    missing = [str(p) for p in a.checkpoints if not p.is_file()]
    if missing:
        print(f"average_checkpoints: no such checkpoint: {', '.join(missing)}", file=sys.stderr)
        return 2
    try:
        avg = average(a.checkpoints)
    except ValueError as exc:
        print(f"average_checkpoints: {exc}", file=sys.stderr)
        return 2
    a.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(avg, a.out)
    print(f"{a.out}: average of {len(a.checkpoints)} checkpoints")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
