"""How far a policy's agents detour on the antipodal circle, and how close they pass.

The circle's time to goal at small N is set by the route: at full speed (1 m/s, 10 steps per metre) every
extra metre of path is 10 steps. For each agent count this reports, over the given trials, the agents'
path lengths against the straight line (2 R), their closest approach to the circle's centre (the radius of
the roundabout they drive) and the smallest surface gap between any two agents, next to the makespan (the
evaluation's time to goal). Greedy actions, the evaluation's engine and policies (``dmca eval`` specs).

Usage: .venv/bin/python scripts/circle_paths.py --policy dmca --agents 4,6 --trials 300-302
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from dmca.errors import UserError
from dmca.evaluation.cli import parse_agent_counts, parse_trial_range
from dmca.evaluation.policies import make_policy
from dmca.sim_world.engine import BatchedEngine
from dmca.sim_world.scenarios import build
from dmca.sim_world.scenarios.circle import default_circle_radius


def circle_paths(policy_spec: str, n: int, trials: range, radius: float = 0.5, seed: int = 0) -> dict:
    """Route statistics of ``len(trials)`` circle episodes with ``n`` agents of ``radius`` metres."""
    policy = make_policy(policy_spec)
    policy.reset(seed)
    engine = BatchedEngine([build("circle", n, radius, trial=t) for t in trials])
    while not engine.done:
        engine.step(policy)
    paths, centre, gaps, makespans, arrived = [], [], [], [], []
    for rec in engine.records():
        pos = rec.positions  # (steps + 1, n, 2), the circle centred on the origin
        paths.append(np.linalg.norm(np.diff(pos, axis=0), axis=-1).sum(axis=0))
        centre.append(np.linalg.norm(pos, axis=-1).min(axis=0))
        gaps.append(float(np.min(rec.min_gap)))
        arrived.append(bool((rec.goal_step >= 0).all()))
        makespans.append(int(rec.goal_step.max()) if arrived[-1] else None)
    p, c = np.concatenate(paths), np.concatenate(centre)
    return {
        "policy": policy_spec, "n": n, "radius": radius, "trials": [trials.start, trials.stop - 1],
        "straight_m": 2.0 * default_circle_radius(n), "all_arrived": all(arrived),
        "path_m": [round(float(p.min()), 2), round(float(np.median(p)), 2), round(float(p.max()), 2)],
        "closest_to_centre_m": [round(float(c.min()), 2), round(float(np.median(c)), 2), round(float(c.max()), 2)],
        "min_gap_m": round(min(gaps), 2),
        "makespan": makespans,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="dmca", help="a dmca eval policy spec (default dmca)")
    ap.add_argument("--agents", default="4,6", help="comma-separated agent counts, each >= 2")
    ap.add_argument("--radius", type=float, default=0.5, help="agent radius, m, > 0 (default 0.5)")
    ap.add_argument("--trials", default="300-302", help="FIRST-LAST (keep clear of the reported 0-19)")
    ap.add_argument("--json", action="store_true", help="print JSON lines instead of a table")
    args = ap.parse_args(argv)
    try:
        counts = parse_agent_counts(args.agents)
        if any(n is None for n in counts):
            raise UserError("--agents: give agent counts, e.g. --agents 4,6")
        trials = parse_trial_range(args.trials)
        rows = [circle_paths(args.policy, n, trials, args.radius) for n in counts]
    except UserError as exc:
        print(f"circle_paths: {exc}", file=sys.stderr)
        return 2
    if args.json:
        for r in rows:
            print(json.dumps(r))
        return 0
    print("| policy | N | straight (m) | path min / median / max (m) | closest to centre (m) | min gap (m) "
          "| makespan |")
    print("|---|---:|---:|---|---|---:|---|")
    for r in rows:
        ms = ", ".join("NR" if m is None else str(m) for m in r["makespan"])
        print(f"| {r['policy']} | {r['n']} | {r['straight_m']:.1f} | {' / '.join(map(str, r['path_m']))} | "
              f"{' / '.join(map(str, r['closest_to_centre_m']))} | {r['min_gap_m']} | {ms} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
