"""``dmca train --config FILE [--resume]``."""

from __future__ import annotations

import argparse

from dmca.errors import UserError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="a .json or .toml file of TrainConfig settings (defaults otherwise)")
    p.add_argument("--resume", action="store_true", help="continue from OUT_DIR/NAME/last.pt")
    p.add_argument("--iterations", type=int, help="run at most this many more PPO iterations now")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one setting (JSON value), repeatable")


def run(args: argparse.Namespace) -> int:
    import json

    from dmca.training import require_torch

    require_torch("dmca train")
    from dmca.training.config import TrainConfig

    cfg = TrainConfig.load(args.config) if args.config else TrainConfig()
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not hasattr(cfg, key):
            raise UserError(f"--set {item!r}: expected KEY=VALUE with KEY a TrainConfig field")
        try:
            setattr(cfg, key, json.loads(value))
        except json.JSONDecodeError:
            setattr(cfg, key, value)
    if args.iterations is not None and args.iterations < 0:
        raise UserError("--iterations must be >= 0")
    from dmca.training.train import train

    run_dir = train(cfg, resume=args.resume, max_iterations=args.iterations)
    print(f"run directory: {run_dir} (best checkpoint: {run_dir / 'best.pt'})")
    return 0
