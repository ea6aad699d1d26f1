"""Realtime mode with staggered decisions (real processes, real Zenoh on loopback): every robot starts its
decision at its own phase after its sense arrives, and the world measures each command's age."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dmca.deploy.launch import Fleet, agent_args, default_model, stagger_phases
from tests.test_runtime_faults import QUERY_TIMEOUT_MS, finish

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]


def test_stagger_phases_spread_evenly():
    assert stagger_phases(4, 50.0) == [0.0, 12.5, 25.0, 37.5]
    assert stagger_phases(3, 0.0) == [0.0, 0.0, 0.0]


def test_phase_delays_the_command_and_the_world_measures_its_age(tmp_path: Path):
    n, phase_ms, period_ms = 4, 120.0, 250.0
    fleet = Fleet(tmp_path, fleet="rt-phase", echo_world=False)
    fleet.start_world(
        ["--scenario", "circle", "--agents", str(n), "--out", str(tmp_path), "--mode", "realtime", "--rate",
         f"{1e3 / period_ms:g}", "--max-steps", "12", "--progress-every", "0", "--startup-timeout", "120"],
    )  # fmt: skip
    for i in range(n):  # robot 3 decides 120 ms after its sense; the others at once
        extra = ["--phase-ms", f"{phase_ms:g}"] if i == 3 else []
        fleet.start_agent(i, agent_args("dmca", "distance:6", default_model(), QUERY_TIMEOUT_MS, extra))
    s = finish(fleet)
    age = s["cmd_age_ms"]
    assert age["n"] > 0
    assert age["max"] >= phase_ms  # robot 3's commands are at least its phase old
    assert age["p50"] < phase_ms  # three robots of four answer at once
    assert s["rate_hz"] == pytest.approx(4.0)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["agent", "--id", "0", "--phase-ms", "-5"], "--phase-ms must be in [0, 10000)"),
        (["agent", "--id", "0", "--sensing", "peers", "--odom", "sim", "--phase-ms", "10"],
         "--phase-ms is for --sensing world"),
        (["launch", "--scenario", "circle", "--agents", "2", "--out", "OUT", "--stagger-ms", "-1"],
         "--stagger-ms must be in [0, 10000)"),
        (["launch", "--scenario", "circle", "--agents", "2", "--out", "OUT", "--rate", "0"], "--rate must be > 0"),
        (["launch", "--scenario", "circle", "--agents", "2", "--out", "OUT", "--max-steps", "0"],
         "--max-steps must be >= 1"),
        (["launch", "--scenario", "circle", "--agents", "2", "--out", "OUT", "--deadline-ms", "-1"],
         "--deadline-ms must be > 0"),
        (["launch", "--scenario", "circle", "--agents", "2", "--out", "OUT", "--query-timeout-ms", "0"],
         "--query-timeout-ms must be > 0"),
        (["launch", "--scenario", "circle", "--agents", "2", "--out", "OUT", "--cmd-timeout-ticks", "0"],
         "--cmd-timeout-ticks must be >= 1"),
        (["world", "--scenario", "circle", "--agents", "2", "--out", "OUT", "--max-steps", "0"],
         "--max-steps must be >= 1"),
        (["launch", "--scenario", "circle", "--agents", "2", "--out", "OUT", "--safety", "on"], "invalid choice"),
    ],
)
def test_bad_phase_or_stagger_is_one_line_exit_2(tmp_path: Path, argv: list[str], message: str):
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv]
    r = subprocess.run([sys.executable, "-m", "dmca.deploy.cli", *argv], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], r.stderr


def test_watchdog_stops_a_robot_whose_commands_stop(tmp_path: Path):
    """A robot process frozen with SIGSTOP sends no commands: after --cmd-timeout-ticks the world stops the
    robot (it does not drive on blind on its last command) and counts the watchdog stops."""
    rate, frozen_s = 10.0, 1.5
    scen = tmp_path / "parallel.json"  # two robots on parallel lanes, 12 m to go: neither meets nor arrives
    scen.write_text(json.dumps({"name": "parallel", "agents": [{"start": [0, 0], "goal": [12, 0], "radius": 0.3},
                                                             {"start": [0, 5], "goal": [12, 5], "radius": 0.3}]}))
    fleet = Fleet(tmp_path, fleet="rt-watchdog", echo_world=False)
    fleet.start_world(
        ["--scenario", str(scen), "--out", str(tmp_path), "--mode", "realtime", "--rate", f"{rate:g}",
         "--max-steps", "70", "--progress-every", "1", "--startup-timeout", "120", "--cmd-timeout-ticks", "2"],
    )  # fmt: skip
    for i in range(2):
        fleet.start_agent(i, agent_args("straight", "none", None, QUERY_TIMEOUT_MS, safety="none"))
    try:
        t0 = time.monotonic()
        while fleet.last_tick < 5:
            assert time.monotonic() - t0 < 150, "run did not start: " + "\n".join(fleet.world_lines[-10:])
            time.sleep(0.02)
        pid = fleet.agents[0].pid
        os.kill(pid, signal.SIGSTOP)
        time.sleep(frozen_s)
        os.kill(pid, signal.SIGCONT)
    except BaseException:
        fleet.stop_all()
        raise
    s = finish(fleet)
    pa = {a["id"]: a for a in s["per_agent"]}
    stops = pa[0]["watchdog_stops"]
    assert stops >= frozen_s * rate - 2 - 4, s  # about 13 ticks (a few lost to scheduling on a busy machine)
    assert pa[1]["watchdog_stops"] == 0 and s["watchdog_stops"] == stops
    # while it was frozen, robot 0 stood still: a run of at least `stops - 1` ticks without motion
    P = np.load(tmp_path / "trajectories.npz")["positions"][:, 0]
    still = np.hypot(*np.diff(P, axis=0).T) < 1e-12
    longest = max(len(r) for r in "".join("1" if x else "0" for x in still).split("0"))
    assert longest >= stops - 1, (longest, stops)
