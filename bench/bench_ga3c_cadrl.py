"""Benchmark: one GA3C-CADRL decision (``ga3c-cadrl``) with onnxruntime on ONE intra-op thread.

A decision = GA3C-CADRL's observation (``ga3c_observation``: ego frame, sort, the 138-vector) + the ONNX graph
(LSTM over the other agents, three 256-unit layers) + arg-max -> command, i.e. ``Ga3cCadrlPolicy.act``.

The state: a 30-agent circle (R = 10 m, radius 0.5 m) stepped 60 times by the policy itself. Sensing: ours
(10 nearest within 10 m, what ``dmca eval`` gives every policy) and the package's (all agents, at most 19: the
LSTM's longest sequence). Measured for one agent (batch 1, row 0): p50 / p99 / mean over ``--calls`` calls of the
whole decision, the observation alone and the graph alone; and all 30 agents in one call.

    .venv/bin/python bench/bench_ga3c_cadrl.py [--calls 5000]

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import onnxruntime as ort
from bench_decision import _stats  # noqa: E402  (bench/ is on the path when a benchmark runs)
from bench_decision import _time as _time_calls  # noqa: E402

from dmca.agent.ga3c_cadrl import MAX_OTHERS, Ga3cCadrlPolicy, ga3c_observation
from dmca.sim_world.engine import BatchedEngine
from dmca.sim_world.scenarios import build
from dmca.sim_world.sensing import SensingSpec


def _time(fn, calls: int, warmup: int = 200) -> dict[str, float]:
    """Per-call latency statistics of ``fn`` (the timing loop of bench_decision.py)."""
    return _stats(_time_calls(fn, calls, warmup))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--calls", type=int, default=5000)
    a = p.parse_args()
    policy = Ga3cCadrlPolicy(threads=1)
    res: dict[str, object] = {"bench": "ga3c_cadrl_decision", "date_utc": time.strftime("%Y-%m-%d %H:%M UTC",
                                                                                        time.gmtime()),
                              "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.processor()}",
                              "onnxruntime": ort.__version__, "ort_threads": 1}
    for label, spec in (("our_sensing_k10", SensingSpec()),
                        ("ga3c_sensing_k19", SensingSpec(radius=1000.0, max_neighbors=MAX_OTHERS))):
        eng = BatchedEngine([build("circle", n=30, radius=0.5, trial=0)], spec)
        for _ in range(60):
            eng.step(policy)
        obs = eng.observation
        one = obs.take(np.array([0]))
        x1 = ga3c_observation(one).astype(np.float32)
        res[label] = {
            "neighbours_seen": int(ga3c_observation(one)[0, 0]),
            "one_agent_decision": _time(lambda one=one: policy.act(one), a.calls),
            "one_agent_observation": _time(lambda one=one: ga3c_observation(one), a.calls),
            "one_agent_graph": _time(lambda x1=x1: policy.session.run(["logits"], {"x": x1}), a.calls),
            "batch_30_decision": _time(lambda obs=obs: policy.act(obs), max(a.calls // 10, 100), warmup=20),
        }
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
