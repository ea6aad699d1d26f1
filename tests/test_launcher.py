"""The local launcher checks before it spawns, reports a world that dies, never passes an old run's results
off as new, and reports an interrupted run as interrupted (real processes, real Zenoh on loopback)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dmca.deploy.launch import AGENT_RSS_MB, CHILD_ENV, WORLD_RSS_MB, check_capacity
from dmca.errors import UserError

pytestmark = [pytest.mark.timeout(240)]


def test_capacity_is_checked_against_available_memory() -> None:
    check_capacity(10, available_mb=10 * AGENT_RSS_MB + WORLD_RSS_MB + 1)
    with pytest.raises(UserError, match=r"use at most 9 agents, or --force"):
        check_capacity(10, available_mb=10 * AGENT_RSS_MB + WORLD_RSS_MB - 1)
    check_capacity(10, force=True, available_mb=100.0)


def _cli(*argv: str) -> list[str]:
    return [sys.executable, "-m", "dmca.deploy.cli", *argv]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--scenario", "GRID1000"], "robot processes need about"),
        (["--scenario", "swap", "--agents", "7"], "swap: 7 agents is not valid"),
        (["--scenario", "circle", "--agents", "4", "--radius", "-1"], "agent radius must be a positive"),
    ],
)
def test_refused_before_anything_is_spawned(tmp_path: Path, argv: list[str], message: str) -> None:
    out = tmp_path / "run"
    if "GRID1000" in argv:  # 1000 robots on a 2 m grid, each going 1 m east: a valid scene, too big a fleet
        agents = [{"start": [2.0 * (k % 40), 2.0 * (k // 40)], "goal": [2.0 * (k % 40) + 1.0, 2.0 * (k // 40)],
                   "radius": 0.3} for k in range(1000)]
        (tmp_path / "grid.json").write_text(json.dumps({"name": "grid1000", "agents": agents}))
        argv = [str(tmp_path / "grid.json") if a == "GRID1000" else a for a in argv]
    t0 = time.monotonic()
    r = subprocess.run(_cli("launch", *argv, "--out", str(out)), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], r.stderr
    assert not (out / "logs").exists(), "a process was started before the refusal"
    assert time.monotonic() - t0 < 60


def _world_pids(fleet: str) -> list[int]:
    r = subprocess.run(["pgrep", "-f", f"dmca.deploy.cli world --fleet {fleet} "], capture_output=True, text=True)
    return [int(x) for x in r.stdout.split()]


def _start(out: Path, fleet: str, extra: list[str] = ()) -> subprocess.Popen[str]:
    argv = _cli("launch", "--scenario", "circle", "--agents", "3", "--policy", "orca", "--max-steps", "400",
                "--out", str(out), "--fleet", fleet, "--progress-every", "1", "--mode", "realtime", "--rate", "10",
                *extra)
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **CHILD_ENV})


def _wait_ticking(p: subprocess.Popen[str], lines: list[str], ticks: int = 5) -> None:
    assert p.stdout is not None
    t0 = time.monotonic()
    for line in p.stdout:
        lines.append(line)
        if line.startswith("[world] tick ") and int(line.split()[2].split("/")[0]) >= ticks:
            return
        assert time.monotonic() - t0 < 150, "".join(lines[-20:])
    raise AssertionError("launcher ended before ticking: " + "".join(lines[-20:]))


@pytest.mark.slow
def test_a_killed_world_is_reported_and_an_old_summary_is_not(tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    old = {"success_rate": 1.0, "collision_rate": 0.0, "agents_lost": 0, "time_to_goal": 1, "ticks": 1}
    (out / "summary.json").write_text(json.dumps(old))
    os.utime(out / "summary.json", (time.time() - 3600, time.time() - 3600))
    p = _start(out, "launch-killworld")
    lines: list[str] = []
    try:
        _wait_ticking(p, lines)
        pids = _world_pids("launch-killworld")
        assert len(pids) == 1, pids
        os.kill(pids[0], signal.SIGKILL)
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 1, (stdout, stderr)
    assert "[launch] outcome" not in stdout  # the old summary.json is not this run's
    err = [x for x in stderr.splitlines() if x.strip()]
    assert len(err) == 1 and "the world exited with signal SIGKILL" in err[0] and "world.log" in err[0], stderr
    assert json.loads((out / "summary.json").read_text()) == old  # nothing lost either


@pytest.mark.slow
def test_sigint_reports_an_interrupted_run_with_the_robots_real_state(tmp_path: Path) -> None:
    out = tmp_path / "run"
    p = _start(out, "launch-sigint")
    lines: list[str] = []
    try:
        _wait_ticking(p, lines, ticks=10)
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, (stdout, stderr)
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True
    assert s["agents_lost"] == 0 and "lost" not in s["outcomes"], s["outcomes"]
    assert 10 <= s["ticks"] < 400
    assert "interrupted" in stdout
    assert not _world_pids("launch-sigint")
