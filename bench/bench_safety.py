"""Benchmark: the safety layer's cost per robot decision, one thread, K = 10 neighbours.

The same congested ring as ``bench_orca.py`` (neighbours about one diameter apart, velocities towards the
antipodal goals plus noise, 10 % of the neighbours static obstacles), each robot proposing a random one of
the 11 actions: most proposals are unsafe there, so the numbers include the ORCA hand-over and the ranked
search of the 11 actions, not just the check. A second state spreads the same robots out (a 4x larger ring)
so that most proposals pass: the cost of the layer when it only checks. Prints one JSON object:
microseconds per robot for ``SafetyLayer.apply`` at batch 1 (one robot process) and batch 30 / 1000 (the
engine), the same at batch 1 for the robots of each kind of choice (kept, ORCA hand-over, nearest action,
nothing safe), and the share of robots overridden in each state.

    .venv/bin/python bench/bench_safety.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from bench_orca import dense_state  # noqa: E402

from dmca.agent.observation import Observation  # noqa: E402
from dmca.agent.policy import PolicyOutput  # noqa: E402
from dmca.agent.safety import KEPT, NONE_SAFE, ORCA, SafetyLayer  # noqa: E402
from dmca.sim_world.dynamics import ACTIONS  # noqa: E402


def spread(obs: Observation, factor: float) -> Observation:
    """The same state with every position scaled about the origin (neighbours farther apart)."""
    return Observation(**{**obs.__dict__, "pos": obs.pos * factor, "nb_pos": obs.nb_pos * factor,
                          "goal": obs.goal * factor})


def proposals(obs: Observation, seed: int = 0) -> PolicyOutput:
    a = np.random.default_rng(seed).integers(0, len(ACTIONS), obs.n)
    return PolicyOutput(speed=ACTIONS[a, 0] * obs.v_pref, dpsi=ACTIONS[a, 1], action=a)


def per_robot_us(layer: SafetyLayer, obs: Observation, out: PolicyOutput, batch: int, repeats: int,
                 min_time: float = 0.2, rows: np.ndarray | None = None) -> float:
    """Best-of-``repeats`` microseconds per robot, calling the layer on consecutive batches of ``batch``
    (of the given rows only, if any)."""
    rows = np.arange(obs.n) if rows is None else rows
    subs = [(obs.take(rows[i:i + batch]),
             PolicyOutput(speed=out.speed[rows[i:i + batch]], dpsi=out.dpsi[rows[i:i + batch]],
                          action=out.action[rows[i:i + batch]]))
            for i in range(0, len(rows) - batch + 1, batch)]  # fmt: skip
    for o, p in subs[:3]:
        layer.apply(o, p)  # compile / warm up
    best = np.inf
    for _ in range(repeats):
        calls = 0
        t0 = time.perf_counter()
        while True:
            o, p = subs[calls % len(subs)]
            layer.apply(o, p)
            calls += 1
            el = time.perf_counter() - t0
            if el >= min_time:
                break
        best = min(best, el / (calls * batch))
    return best * 1e6


def main(repeats: int = 5) -> dict:
    layer = SafetyLayer()
    dense = dense_state(1000)
    states = {"dense": dense, "spread": spread(dense, 4.0)}
    result: dict = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(), "states": {}}
    for name, obs in states.items():
        out = proposals(obs)
        applied = layer.apply(obs, out)
        row = {"overridden": float(np.mean(applied.overridden)), "orca": float(np.mean(applied.fallback))}
        for batch in (1, 30, 1000):
            row[f"us_per_robot_batch_{batch}"] = round(per_robot_us(layer, obs, out, batch, repeats), 2)
        how = layer.choose(obs, out.speed, out.dpsi)[2]
        for label, mask in (("kept", how == KEPT), ("orca", how == ORCA), ("action", how >= 0),
                            ("none_safe", how == NONE_SAFE)):
            if mask.sum() >= 10:
                us = per_robot_us(layer, obs, out, 1, repeats, rows=np.flatnonzero(mask))
                row[f"us_batch_1_{label}"] = round(us, 2)
        result["states"][name] = row
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    print(json.dumps(main(ap.parse_args().repeats), indent=2))
