"""Who a policy's agents collide with, when, and how far from their goals; and where the others that did not
arrive ended up.

For each agent count, every first collision of an agent is attributed to the nearest other body at that step:
another agent that collides in the same step (``mutual``: two moving agents met), an agent parked at its goal
(``parked``), an agent already stopped by an earlier collision (``wreck``), or a static obstacle. Also the
median step of the collisions and the agents' median distance to their goals then. The agents that neither
arrived nor collided are split into ``stuck`` and ``timeout`` (``dmca.sim_world.metrics``); for them, the median
distance to their goals at the end, and how many ended ``walled`` in: with a robot parked at its goal nearer
than any moving one, and their goal farther than that robot (a column of parked robots between them and home).
For ``parked_column``, also how many of its docking and of its trapped robots got home.
Greedy actions, the evaluation's engine and policies (``dmca eval`` specs: ``dmca``, ``dmca+none``, ``orca`` ...).

Usage: .venv/bin/python scripts/collision_breakdown.py --policy dmca --scenario swap --agents 20,30 \
    --trials 300-305
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter

import numpy as np

from dmca.errors import UserError
from dmca.evaluation.cli import parse_agent_counts, parse_trial_range
from dmca.evaluation.policies import make_policy
from dmca.sim_world.dynamics import GOAL_TOLERANCE
from dmca.sim_world.engine import BatchedEngine
from dmca.sim_world.metrics import STUCK, TIMEOUT, agent_outcomes
from dmca.sim_world.scenarios import SCENARIOS, build
from dmca.training.column_teacher import find_column

KINDS = ("mutual", "parked", "wreck", "obstacle")


def breakdown(policy_spec: str, scenario: str, n: int, trials: range, radius: float | None = None,
              seed: int = 0) -> dict:
    """Collision attribution for ``len(trials)`` episodes of ``scenario`` with ``n`` agents."""
    policy = make_policy(policy_spec)
    policy.reset(seed)
    kw = {"n": n} if radius is None else {"n": n, "radius": radius}
    scenarios = [build(scenario, trial=t, **kw) for t in trials]
    engine = BatchedEngine(scenarios, record=True)
    kinds: Counter = Counter()
    steps, to_goal = [], []
    while not engine.done:
        was_parked, was_wreck = engine.at_goal.copy(), engine.collided.copy()
        engine.step(policy)
        new = engine.collided & ~was_wreck
        for b, i in zip(*np.nonzero(new)):
            gaps = np.hypot(*(engine.pos[b] - engine.pos[b, i]).T) - engine.radius[b] - engine.radius[b, i]
            gaps[i] = np.inf
            gaps[~engine.agent_mask[b]] = np.inf
            og = (np.hypot(*(engine.obstacle_pos[b] - engine.pos[b, i]).T) - engine.obstacle_radius[b]
                  - engine.radius[b, i])
            og = np.where(engine.obstacle_mask[b], og, np.inf)
            if og.size and og.min() < gaps.min():
                kinds["obstacle"] += 1
            else:
                j = int(np.argmin(gaps))
                kinds["parked" if was_parked[b, j] else "wreck" if was_wreck[b, j] else "mutual"] += 1
            steps.append(int(engine.t))
            to_goal.append(float(np.hypot(*(engine.goal[b, i] - engine.pos[b, i]))))
    real = engine.agent_mask
    left: Counter = Counter()
    left_to_goal, walled = [], 0
    for b, rec in enumerate(engine.records()):
        out = agent_outcomes(rec)
        for i in np.nonzero((out == STUCK) | (out == TIMEOUT))[0]:
            left[out[i]] += 1
            p = engine.pos[b, i]
            home = float(np.hypot(*(engine.goal[b, i] - p)))
            left_to_goal.append(home)
            d = np.hypot(*(engine.pos[b] - p).T)
            d[i] = np.inf
            d[~real[b]] = np.inf
            j = int(np.argmin(d))
            walled += bool(engine.at_goal[b, j] and home > d[j])
    roles = {}
    if scenario == "parked_column":  # the column as the teacher of its way round reads it
        columns = [find_column(sc) for sc in scenarios]
        trapped = np.stack([c.trapped for c in columns])
        parked = np.stack([np.linalg.norm(sc.starts - sc.goals, axis=1) <= GOAL_TOLERANCE for sc in scenarios])
        docking = ~parked & ~trapped
        arrived = engine.at_goal[:, :n]
        roles = {"docking": int(docking.sum()), "docking_home": int((arrived & docking).sum()),
                 "trapped": int(trapped.sum()), "trapped_home": int((arrived & trapped).sum())}
    return {
        "policy": policy_spec, "scenario": scenario, "n": n, "trials": [trials.start, trials.stop - 1],
        "agents": int(real.sum()), "success_rate": float((engine.at_goal & real).sum() / real.sum()),
        "collided": int((engine.collided & real).sum()), **{k: kinds[k] for k in KINDS},
        "median_step": float(np.median(steps)) if steps else None,
        "median_to_goal_m": float(np.median(to_goal)) if to_goal else None,
        "stuck": left[STUCK], "timeout": left[TIMEOUT], "walled": walled,
        "left_median_to_goal_m": float(np.median(left_to_goal)) if left_to_goal else None, **roles,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="dmca", help="a dmca eval policy spec (default dmca)")
    ap.add_argument("--scenario", default="swap", help=f"one of {', '.join(sorted(SCENARIOS))}")
    ap.add_argument("--agents", default="20,30", help="comma-separated agent counts")
    ap.add_argument("--radius", type=float, default=None, help="agent radius, m, where the scenario takes one")
    ap.add_argument("--trials", default="300-305", help="FIRST-LAST (keep clear of the reported 0-19)")
    ap.add_argument("--json", action="store_true", help="print JSON lines instead of a table")
    args = ap.parse_args(argv)
    try:
        if args.scenario not in SCENARIOS:
            raise UserError(f"unknown scenario {args.scenario!r}; choose one of {', '.join(sorted(SCENARIOS))}")
        counts = parse_agent_counts(args.agents)
        trials = parse_trial_range(args.trials)
        rows = [breakdown(args.policy, args.scenario, n, trials, args.radius) for n in counts]
    except UserError as exc:
        print(f"collision_breakdown: {exc}", file=sys.stderr)
        return 2
    if args.json:
        for r in rows:
            print(json.dumps(r))
        return 0
    print("| policy | scenario | N | SR | collided | " + " | ".join(KINDS) + " | median step | median to goal (m) "
          "| stuck | timeout | walled | their median to goal (m) |")
    print("|---|---|---:|---:|---:|" + "---:|" * len(KINDS) + "---:|---:|---:|---:|---:|---:|")
    for r in rows:
        med = "-" if r["median_step"] is None else f"{r['median_step']:.0f}"
        tg = "-" if r["median_to_goal_m"] is None else f"{r['median_to_goal_m']:.1f}"
        lg = "-" if r["left_median_to_goal_m"] is None else f"{r['left_median_to_goal_m']:.1f}"
        print(f"| {r['policy']} | {r['scenario']} | {r['n']} | {r['success_rate']:.2f} | {r['collided']} | "
              + " | ".join(str(r[k]) for k in KINDS) + f" | {med} | {tg} | {r['stuck']} | {r['timeout']} | "
              f"{r['walled']} | {lg} |")
        if "docking_home" in r:
            print(f"\n{r['policy']}, parked_column N = {r['n']}: docking robots home {r['docking_home']} of "
                  f"{r['docking']}, trapped robots home {r['trapped_home']} of {r['trapped']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
