"""Our engine vs gym-collision-avoidance on the same scenario files, for the ``ga3c-cadrl`` policy.

Runs :class:`dmca.agent.ga3c_cadrl.Ga3cCadrlPolicy` in :func:`dmca.sim_world.engine.run_episodes` on each scenario
JSON file (trial k: the file's starts jittered by up to 5 cm with seed k, as ``dmca eval`` does), under a
sensing setting, and prints one JSON line per file. The peer side is ``/work/shared/tools/ga3c_peer/ga3c_peer.py``
(run in its own virtual environment); ``docs/results/ga3c_cadrl.md`` puts the two side by side.

    .venv/bin/python scripts/ga3c_cadrl_compare.py --trials 10 --sensing default FILE.json ...
    .venv/bin/python scripts/ga3c_cadrl_compare.py --trials 10 --sensing ga3c FILE.json ...

``--sensing default``: our sensors (DESIGN §3: 10 m to the neighbour's edge, the 10 nearest), what every policy
gets in ``dmca eval``. ``--sensing ga3c``: the package's evaluation sensors (every agent, at most 19).
``--jitter peer``: trial k's starts drawn exactly as ``ga3c_peer.py`` draws them (``RandomState(k)``, uniform
±5 cm per coordinate, agent by agent; the file's headings kept), so both simulators start from the same states;
default ``ours``: ``jitter_starts`` (up to 5 cm, seed k, headings re-pointed at the goals), as ``dmca eval``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from dmca.agent.ga3c_cadrl import MAX_OTHERS, Ga3cCadrlPolicy
from dmca.sim_world.engine import run_episodes
from dmca.sim_world.metrics import agent_outcomes
from dmca.sim_world.scenario import Scenario
from dmca.sim_world.scenario_io import load_scenario
from dmca.sim_world.scenarios import jitter_starts
from dmca.sim_world.sensing import SensingSpec

SENSING = {
    "default": SensingSpec(),
    # gym-collision-avoidance: SENSING_HORIZON = inf; 1 km stands for it on these scenes (all within 30 m)
    "ga3c": SensingSpec(radius=1000.0, max_neighbors=MAX_OTHERS),
}


def peer_jitter(base: Scenario, trial: int, amount: float = 0.05) -> Scenario:
    """ga3c_peer.py's trial ``trial``: ``np.random.RandomState(trial).uniform(-amount, amount, 2)`` per agent in
    order, headings as in the file."""
    from dataclasses import replace

    rng = np.random.RandomState(trial)
    off = np.array([rng.uniform(-amount, amount, 2) for _ in range(base.n_agents)])
    return replace(base, starts=base.starts + off)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("files", nargs="+")
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--sensing", choices=sorted(SENSING), default="default")
    p.add_argument("--jitter", choices=("ours", "peer"), default="ours")
    a = p.parse_args()
    policy = Ga3cCadrlPolicy()
    for f in a.files:
        base = load_scenario(f)
        draw = peer_jitter if a.jitter == "peer" else jitter_starts
        scens = [draw(base, k) for k in range(a.trials)]
        t0 = time.perf_counter()
        recs = run_episodes(scens, policy, seed=0, sensing=SENSING[a.sensing])
        wall = time.perf_counter() - t0
        outcomes = np.concatenate([agent_outcomes(r) for r in recs])
        steps = np.concatenate([r.goal_step[r.goal_step >= 0] for r in recs])
        n = outcomes.size
        counts = {str(o): int(np.sum(outcomes == o)) for o in np.unique(outcomes)}
        print(json.dumps({
            "file": f.rsplit("/", 1)[-1].removesuffix(".json"), "sensing": a.sensing, "jitter": a.jitter,
            "trials": a.trials,
            "success_rate": counts.get("goal", 0) / n, "collision_rate": counts.get("collision", 0) / n,
            "outcomes": counts, "mean_steps_to_goal": float(steps.mean()) if steps.size else None,
            "wall_s": round(wall, 2),
        }), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
