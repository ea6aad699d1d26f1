"""Benchmark: what recording ``run.mcap`` costs a lockstep run (issue 35; target <= 5 % of its wall time).

A world and N agent processes (default N = 30, the circle, the DMCA policy, ``--comm learned`` as
``dmca launch`` runs it), lockstep, ``--ticks`` ticks, alternately with the recording on (the default) and
off (``--no-record``), ``--repeats`` times each. Per run: the world's ticking wall time (``wall_s`` of
summary.json) and, for recorded runs, the recording's own CPU time (the world's threads copying what they
hand over, plus the writer thread's CPU, plus the final flush and close; ``recording_cpu_s`` in the
recording's ``final`` metadata). Reports

* ``cpu_share``: recording CPU / ticking wall time of the same run (the cost, measured directly);
* ``wall_ratio``: median wall time recorded / not recorded (the A/B; on a shared 2-core machine its noise is
  larger than the cost, so read it as a bound on what a user could notice);
* the file's size and message count, and that it reads back (one pose per robot per tick).

Prints one JSON document. Usage::

    .venv/bin/python bench/bench_recording.py [--agents 30] [--ticks 100] [--repeats 2]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from dmca.deploy.launch import Fleet, agent_args, default_model


def one_run(n: int, ticks: int, comm: str, model: str, record: bool, timeout: float, tag: str) -> dict[str, Any]:
    tmp = Path(tempfile.mkdtemp(prefix=f"bench-rec-{n}-"))
    fleet = Fleet(tmp, fleet=f"bench-rec-{tag}", echo_world=False)
    try:
        fleet.start_world(
            ["--scenario", "circle", "--agents", str(n), "--out", str(tmp), "--mode", "lockstep",
             "--max-steps", str(ticks), "--progress-every", "0", "--startup-timeout", str(timeout),
             "--deadline-ms", "10000", *([] if record else ["--no-record"])],
        )  # fmt: skip
        for i in range(n):
            fleet.start_agent(i, agent_args("dmca", comm, model, 50.0))
        rc = fleet.wait_world(timeout=timeout)
        if rc != 0:
            raise RuntimeError(f"world rc {rc}: " + "\n".join(fleet.world_lines[-10:]))
    finally:
        fleet.stop_all()
    s = json.loads((tmp / "summary.json").read_text())
    out: dict[str, Any] = {"record": record, "ticks": s["ticks"], "wall_s": s["wall_s"],
                           "ticks_per_s": s["ticks_per_s"], "links": s["messages"]["links"]}  # fmt: skip
    mcap = tmp / "run.mcap"
    if record:
        from dmca.sim_world.recording import read_recording

        r = read_recording(mcap)
        final = r.metadata["final"]
        poses = {len(r.topics[f"/robot/{i}/pose"]) for i in range(n)}
        out.update({
            "recording_cpu_s": final["recording_cpu_s"], "cpu_share": final["recording_cpu_s"] / s["wall_s"],
            "mcap_bytes": mcap.stat().st_size, "messages": final["recording_messages"],
            "pose_messages_per_robot": sorted(poses), "reads_back": poses == {s["ticks"] + 1},
        })  # fmt: skip
    else:
        out["mcap_written"] = mcap.exists()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int, default=30)
    ap.add_argument("--ticks", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--comm", default="learned")
    ap.add_argument("--model", default=None)
    ap.add_argument("--timeout", type=float, default=600.0)
    a = ap.parse_args(argv)
    model = a.model or default_model()
    runs = []
    for k in range(a.repeats):
        for record in (True, False) if k % 2 == 0 else (False, True):  # alternate the order against drift
            r = one_run(a.agents, a.ticks, a.comm, model, record, a.timeout, f"{k}-{int(record)}-{os.getpid()}")
            print(json.dumps(r), file=sys.stderr, flush=True)
            runs.append(r)
            time.sleep(1.0)
    on = [r for r in runs if r["record"]]
    off = [r for r in runs if not r["record"]]
    doc = {
        "bench": "recording",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "n_agents": a.agents, "ticks": a.ticks, "comm": a.comm, "model": model,
        "cpu_share": {"max": max(r["cpu_share"] for r in on), "median": statistics.median(r["cpu_share"] for r in on)},
        "recording_cpu_ms_per_tick": statistics.median(1e3 * r["recording_cpu_s"] / r["ticks"] for r in on),
        "wall_s": {"recorded": [r["wall_s"] for r in on], "not_recorded": [r["wall_s"] for r in off]},
        "wall_ratio": statistics.median(r["wall_s"] for r in on) / statistics.median(r["wall_s"] for r in off),
        "mcap_bytes": statistics.median(r["mcap_bytes"] for r in on),
        "messages": statistics.median(r["messages"] for r in on),
        "all_read_back": all(r["reads_back"] for r in on),
        "runs": runs,
    }  # fmt: skip
    print(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
