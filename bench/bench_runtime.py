"""Benchmark of the distributed runtime: N agent processes + a world process on this machine over Zenoh.

For each N (default 10, 30, 50; circle scenario, the DMCA policy):

* lockstep: per-decision latency (features + link selection + intent queries + policy) p50 / p99 as the
  agents report it, the policy-only part, and lockstep ticks per second (the world's loop wall time);
* realtime at ``--rate`` Hz (default 10): deadline misses (a robot's command for a tick not in by the next
  tick) and the same latencies, with the robots' decisions staggered over the first half of the tick as
  ``dmca launch`` does (``--stagger-ms``; 0 makes every robot decide the moment its sense arrives), and the
  age of each command when the world receives it (sense sent -> command in);
* memory: RSS and PSS of every agent process and of the world (``/proc/PID/smaps_rollup``), sampled mid-run.

Prints one JSON document. Usage::

    .venv/bin/python bench/bench_runtime.py [--agents 10 30 50] [--ticks 100] [--comm distance:6]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from dmca.deploy.launch import STAGGER_FRACTION, Fleet, agent_args, default_model, phase_args


def smaps(pid: int) -> dict[str, float] | None:
    """RSS and PSS in MiB from /proc/PID/smaps_rollup."""
    try:
        text = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return None
    out = {}
    for line in text.splitlines():
        parts = line.split()
        if parts and parts[0] in ("Rss:", "Pss:"):
            out[parts[0][:-1].lower() + "_mib"] = int(parts[1]) / 1024.0
    return out


def one_run(
    n: int, mode: str, ticks: int, comm: str, model: str, rate: float, timeout: float,
    stagger_ms: float | None = None,
) -> dict[str, Any]:
    if stagger_ms is None:  # the same default as dmca launch
        stagger_ms = STAGGER_FRACTION * 1e3 / rate if mode == "realtime" else 0.0
    tmp = Path(tempfile.mkdtemp(prefix=f"bench-rt-{n}-{mode}-"))
    fleet = Fleet(tmp, fleet=f"bench-{n}-{mode}", echo_world=False)
    t0 = time.monotonic()
    mem: dict[str, Any] = {}
    try:
        fleet.start_world(
            ["--scenario", "circle", "--agents", str(n), "--out", str(tmp), "--mode", mode,
             "--rate", f"{rate:g}", "--max-steps", str(ticks), "--progress-every", "5",
             "--startup-timeout", str(timeout), "--deadline-ms", "5000"],
        )  # fmt: skip
        for i, extra in enumerate(phase_args(n, stagger_ms)):
            fleet.start_agent(i, agent_args("dmca", comm, model, 50.0, extra))
        while not fleet.ready.is_set():
            if fleet.world is not None and fleet.world.poll() is not None:
                raise RuntimeError("world exited: " + "\n".join(fleet.world_lines[-10:]))
            if time.monotonic() - t0 > timeout:
                raise RuntimeError("fleet did not come up")
            time.sleep(0.1)
        startup_s = time.monotonic() - t0
        while (
            fleet.last_tick < min(20, ticks // 2) and fleet.world is not None and fleet.world.poll() is None
        ):
            time.sleep(0.05)
        agents = [smaps(p.pid) for p in fleet.agents.values()]
        agents = [a for a in agents if a]
        if agents:
            rss = np.array([a["rss_mib"] for a in agents])
            pss = np.array([a["pss_mib"] for a in agents])
            mem = {
                "agent_rss_mib": {"mean": float(rss.mean()), "max": float(rss.max())},
                "agent_pss_mib": {"mean": float(pss.mean()), "max": float(pss.max())},
                "agents_pss_total_mib": float(pss.sum()),
                "world": smaps(fleet.world.pid) if fleet.world else None,
            }
        rc = fleet.wait_world(timeout=timeout)
        if rc != 0:
            raise RuntimeError(f"world rc {rc}: " + "\n".join(fleet.world_lines[-10:]))
    finally:
        fleet.stop_all()
    s = json.loads((tmp / "summary.json").read_text())
    m = s["messages"]
    return {
        "n_agents": n,
        "mode": mode,
        "rate_hz": rate if mode == "realtime" else None,
        "comm": s["comm"],
        "ticks": s["ticks"],
        "startup_s": round(startup_s, 1),
        "stagger_ms": stagger_ms,
        "decision_ms": {k: s["decision_ms"][k] for k in ("p50", "p99", "max")},
        "cmd_age_ms": s.get("cmd_age_ms"),
        "policy_ms": s["compute_ms"],
        "ticks_per_s": s["ticks_per_s"],
        "deadline_misses": s["deadline_misses"],
        "deadline_miss_rate": s["deadline_misses"] / max(n * s["ticks"], 1),
        "queries_sent": m["queries_sent"],
        "queries_failed": m["queries_failed"],
        "links": m["links"],
        **mem,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[10, 30, 50])
    ap.add_argument("--ticks", type=int, default=100)
    ap.add_argument(
        "--comm", default="distance:6", help="link rule (distance:6 makes every candidate a query)"
    )
    ap.add_argument("--model", default=None)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--modes", nargs="+", default=["lockstep", "realtime"])
    ap.add_argument("--timeout", type=float, default=600.0, help="per run, seconds")
    ap.add_argument("--stagger-ms", type=float, nargs="+", default=[None],
                    help="realtime decision stagger(s), ms (default: dmca launch's, half the period)")
    a = ap.parse_args(argv)
    model = a.model or default_model()
    results = []
    for n in a.agents:
        for mode in a.modes:
            for stagger in a.stagger_ms if mode == "realtime" else [None]:
                try:
                    r = one_run(n, mode, a.ticks, a.comm, model, a.rate, a.timeout, stagger)
                except Exception as e:  # report what could not be run, keep going
                    r = {"n_agents": n, "mode": mode, "stagger_ms": stagger, "error": str(e)[-500:]}
                print(json.dumps(r), file=sys.stderr, flush=True)
                results.append(r)
    doc = {
        "bench": "runtime",
        "machine": {"cpus": __import__("os").cpu_count(), "python": platform.python_version(),
                    "platform": platform.platform()},
        "model": model,
        "results": results,
    }  # fmt: skip
    print(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
