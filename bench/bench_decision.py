"""Benchmark: one DMCA decision with onnxruntime on ONE intra-op thread (DESIGN §7, notes/onnx.md).

A decision = features (``build_features``) + link selection (the links graph, learned rule) + the in-process
intent lookup + comm states + the policy graph + action -> command, i.e. ``OnnxDmcaPolicy.act``.

The state: a 30-agent circle of radius 6 m (agents 1.26 m apart, radius 0.3 m), stepped a few times, so each
agent sees its 10 nearest neighbours and has 3 candidates. Measured:

* ``one_agent``: batch 1 (row 0), p50 / p99 / mean over ``--calls`` calls, with a breakdown (features alone,
  links graph alone, policy graph alone on prepared inputs, and the two-stage ``select_links`` + lookup +
  ``decide`` on prepared features);
* ``batch_30``: all 30 agents in one call (one ORT run per graph), total and per agent.

    .venv/bin/python bench/bench_decision.py [--model untrained] [--calls 3000] [--against OTHER]

``--against OTHER`` adds ``interleaved``: the whole decision of ``--model`` and of ``OTHER`` (a name or a card
path, e.g. an older export of the same weights) timed call by call in turn, so both see the same machine
state; on a shared host the ratio of the two is worth more than either figure alone. ``--features-against
FILE`` does the same for the feature builder: FILE is a Python file with a ``build_features`` (e.g. an older
revision: ``git show REV:dmca/agent/features.py > /tmp/features_old.py``); its outputs are checked equal first.

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import sys
import time

import numpy as np
import onnxruntime as ort

from dmca.agent.features import comm_states
from dmca.agent.onnx_policy import OnnxDmcaPolicy
from dmca.sim_world.engine import BatchedEngine
from dmca.sim_world.scenario import Scenario


def _stats(ns: list[int]) -> dict[str, float]:
    a = np.asarray(ns, dtype=np.float64) / 1e3  # microseconds
    return {
        "p50_us": round(float(np.percentile(a, 50)), 1),
        "p99_us": round(float(np.percentile(a, 99)), 1),
        "mean_us": round(float(a.mean()), 1),
        "min_us": round(float(a.min()), 1),
        "calls": int(a.size),
    }


def _time(fn, calls: int, warmup: int = 50) -> list[int]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(calls):
        t0 = time.perf_counter_ns()
        fn()
        out.append(time.perf_counter_ns() - t0)
    return out


def _interleaved(f, g, calls: int) -> tuple[dict[str, float], dict[str, float]]:
    """Time ``f`` and ``g`` call by call in turn, so both see the same machine state."""
    times: tuple[list[int], list[int]] = ([], [])
    for fn in (f, g):
        for _ in range(50):
            fn()
    for _ in range(calls):
        for fn, out in zip((f, g), times):
            t0 = time.perf_counter_ns()
            fn()
            out.append(time.perf_counter_ns() - t0)
    return _stats(times[0]), _stats(times[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="untrained", help="model name in models/ or a card path")
    ap.add_argument("--calls", type=int, default=3000, help="timed calls per measurement (>= 2000)")
    ap.add_argument("--against", default=None, help="a second model timed call by call against --model")
    ap.add_argument("--features-against", default=None, metavar="FILE",
                    help="a Python file with another build_features, timed call by call against this one")
    args = ap.parse_args()

    n = 30
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    starts = 6.0 * np.stack([np.cos(a), np.sin(a)], axis=1)
    engine = BatchedEngine([Scenario.make("circle30", starts, -starts, 0.3)], record=False)
    pol = OnnxDmcaPolicy(args.model, link_rule="learned")
    for _ in range(5):
        engine.step(pol)
    obs_all = engine.observation
    obs1 = obs_all.take(np.array([0]))
    lookup = engine.lookup

    feat1 = pol.features(obs1)
    feat_all = pol.features(obs_all)
    info = {
        "neighbours_seen": int(feat1.obs_mask[0, 1:].sum()),
        "candidates": int(feat1.cand_mask[0].sum()),
    }

    # Policy-graph inputs prepared once (all candidates linked) to time the graph alone.
    asked1 = feat1.cand_mask.copy()
    comm, made = comm_states(obs1, feat1, lookup(feat1.cand_ids, asked1), asked1, pol.spec.comm_goal)
    arrays = {"ego": feat1.ego, "obs": feat1.obs, "obs_mask": feat1.obs_mask, "comm": comm, "comm_mask": made}
    feed = {name: np.ascontiguousarray(arrays[name], dtype=t) for name, t in pol._policy_in}
    cand = np.ascontiguousarray(feat1.cand, dtype=np.float32)

    res: dict[str, object] = {
        "model": pol.model_name,
        "onnxruntime": ort.__version__,
        "intra_op_threads": 1,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        "state": info,
    }
    def two_stage() -> None:
        asked = pol.select_links(feat1)
        pol.decide(obs1, feat1, lookup(feat1.cand_ids, asked), asked)

    one = {
        "decision": _stats(_time(lambda: pol.act(obs1, lookup), args.calls)),
        "features_only": _stats(_time(lambda: pol.features(obs1), args.calls)),
        "links_graph_only": _stats(_time(lambda: pol._links.run(None, {pol._links_in: cand}), args.calls)),
        "policy_graph_only": _stats(_time(lambda: pol._policy.run(None, feed), args.calls)),
        "decision_without_features": _stats(_time(two_stage, args.calls)),
    }
    res["one_agent"] = one
    calls30 = max(500, args.calls // 4)
    t30 = _stats(_time(lambda: pol.act(obs_all, lookup), calls30))
    res["batch_30"] = {
        "decision_total": t30,
        "per_agent_p50_us": round(t30["p50_us"] / n, 1),
        "per_agent_mean_us": round(t30["mean_us"] / n, 1),
        "features_only_total": _stats(_time(lambda: pol.features(obs_all), calls30)),
        "agents": n,
        "links_selected": int(pol.select_links(feat_all).sum()),
    }
    if args.against:
        other = OnnxDmcaPolicy(args.against, link_rule="learned", verify_sha256=False)
        a, b = _interleaved(lambda: pol.act(obs1, lookup), lambda: other.act(obs1, lookup), args.calls)
        res["interleaved"] = {
            "model": a, "against": {"name": str(args.against), **b},
            "p50_ratio_model_over_against": round(a["p50_us"] / b["p50_us"], 3),
        }
    if args.features_against:
        spec = importlib.util.spec_from_file_location("features_against", args.features_against)
        mod = importlib.util.module_from_spec(spec)
        sys.modules["features_against"] = mod  # its dataclasses look their module up
        spec.loader.exec_module(mod)
        theirs_spec = mod.FeatureSpec(**pol.spec.to_dict())
        ours, theirs = pol.features(obs1), mod.build_features(obs1, theirs_spec)
        same = all(np.array_equal(getattr(ours, f), getattr(theirs, f)) for f in ours.__dataclass_fields__)
        a, b = _interleaved(lambda: pol.features(obs1), lambda: mod.build_features(obs1, theirs_spec), args.calls)
        res["features_interleaved"] = {
            "ours": a, "against": {"file": str(args.features_against), **b}, "outputs_equal": same,
            "p50_ratio_ours_over_against": round(a["p50_us"] / b["p50_us"], 3),
        }
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
