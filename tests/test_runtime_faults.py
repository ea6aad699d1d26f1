"""Faults in a distributed run (real processes, real Zenoh on loopback, multicast off): a robot process
SIGKILLed mid-run, a robot that answers after the query timeout, and a rogue process that publishes malformed
``cmd`` (and ``sense``) messages and answers every intent query with garbage. Every run must complete, count
what happened, and leave no process behind."""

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

from dmca.deploy.launch import Fleet, agent_args, default_model
from dmca.sim_world.scenarios import build

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]

QUERY_TIMEOUT_MS = 300.0  # healthy replies must not time out even on a loaded 2-core machine
SLACK_MS = 450.0  # scheduling noise on a loaded 2-core machine


def start_fleet(
    tmp: Path,
    name: str,
    n: int,
    comm: str,
    max_steps: int,
    extra: dict[int, list[str]] | None = None,
    connect: tuple[str, ...] = (),
    scenario: str = "circle",
    model: str | None = None,
) -> Fleet:
    fleet = Fleet(tmp, fleet=name, echo_world=False)
    fleet.start_world(
        ["--scenario", scenario, "--agents", str(n), "--out", str(tmp), "--mode", "lockstep", "--max-steps",
         str(max_steps), "--progress-every", "10", "--startup-timeout", "120", "--deadline-ms", "10000"],
        connect=connect,
    )  # fmt: skip
    for i in range(n):
        a = agent_args("dmca", comm, model or default_model(), QUERY_TIMEOUT_MS, (extra or {}).get(i, []))
        fleet.start_agent(i, a, connect=connect)
    return fleet


def finish(fleet: Fleet, timeout: float = 180.0, killed: tuple[int, ...] = ()) -> dict:
    try:
        rc = fleet.wait_world(timeout=timeout)
        assert rc == 0, "\n".join(fleet.world_lines[-30:])
    finally:
        fleet.stop_all(grace=5.0)
    for p in fleet.children():
        assert p.poll() is not None, f"process {p.pid} not reaped"
    for i, p in fleet.agents.items():  # SIGTERM: a clean exit (session closed), not a SIGKILL after the grace
        if i not in killed:
            assert p.returncode == 0, (i, p.returncode, (fleet.logs / f"agent_{i}.log").read_text()[-2000:])
    s = json.loads((fleet.out / "summary.json").read_text())
    # the run's recording holds everything summary.json says, whatever went wrong during it
    from dmca.sim_world.replay import ReplayedRun

    assert ReplayedRun(fleet.out / "run.mcap").summary() == s
    return s


def test_sigkill_one_agent_mid_run(tmp_path: Path):
    n, victim = 6, 3
    # The untrained model barely moves, so the victim stays every neighbour's candidate to the end.
    fleet = start_fleet(tmp_path, "fault-kill", n, "distance:6", max_steps=120, model="untrained")
    try:
        t0 = time.monotonic()
        while fleet.last_tick < 20:
            assert time.monotonic() - t0 < 150, "run did not start: " + "\n".join(fleet.world_lines[-10:])
            assert fleet.world is not None and fleet.world.poll() is None, "\n".join(fleet.world_lines[-20:])
            time.sleep(0.05)
        os.kill(fleet.agents[victim].pid, signal.SIGKILL)
    except BaseException:
        fleet.stop_all()
        raise
    s = finish(fleet, killed=(victim,))
    assert s["agents_lost"] == 1 and s["lost_ids"] == [victim]
    assert s["outcomes"][victim] == "lost"
    assert s["ticks"] == 120  # the run went on to its end
    pa = {a["id"]: a for a in s["per_agent"]}
    lost_step = pa[victim]["lost_step"]
    assert 20 <= lost_step < 120
    # its circle neighbours kept asking it (distance:6) and failed every tick after the kill
    for j in ((victim - 1) % n, (victim + 1) % n):
        assert pa[j]["queries_failed"] >= 120 - lost_step - 2, pa[j]
    assert pa[0]["queries_failed"] == 0
    assert s["cross_check"]["sent_equals_received_plus_failed"]
    assert s["deadline_misses"] <= 1
    assert s["decision_ms"]["max"] < QUERY_TIMEOUT_MS + SLACK_MS
    d = np.load(tmp_path / "trajectories.npz")
    P = d["positions"]
    assert np.array_equal(
        P[lost_step + 1 :, victim],
        np.broadcast_to(P[lost_step + 1, victim], P[lost_step + 1 :, victim].shape),
    )


def test_a_restarted_robot_rejoins_within_the_grace(tmp_path: Path):
    """A robot process killed and started again (a reboot, a router that came back) is out of touch, not lost:
    the lockstep world holds the tick, gives the new process its mission, and the run goes on to the end."""
    n, victim = 3, 1
    fleet = Fleet(tmp_path, fleet="fault-rejoin", echo_world=False)
    fleet.start_world(
        ["--scenario", "circle", "--agents", str(n), "--out", str(tmp_path), "--mode", "lockstep", "--max-steps",
         "200", "--progress-every", "1", "--startup-timeout", "120", "--deadline-ms", "10000",
         "--lost-grace-s", "60"],
    )  # fmt: skip
    args = agent_args("orca", "none", None, QUERY_TIMEOUT_MS)
    for i in range(n):
        fleet.start_agent(i, args)
    try:
        t0 = time.monotonic()
        while fleet.last_tick < 20:
            assert time.monotonic() - t0 < 150, "run did not start: " + "\n".join(fleet.world_lines[-10:])
            time.sleep(0.05)
        os.kill(fleet.agents[victim].pid, signal.SIGKILL)
        fleet.agents[victim].wait(timeout=10)
        t0 = time.monotonic()
        while not any(f"robot {victim} out of touch" in x for x in fleet.world_lines):
            assert time.monotonic() - t0 < 30, "\n".join(fleet.world_lines[-10:])
            time.sleep(0.05)
        held = fleet.last_tick
        time.sleep(1.0)
        assert fleet.last_tick <= held + 1, "lockstep went on without the robot"
        fleet.start_agent(victim, args)  # the same robot again, a new process
    except BaseException:
        fleet.stop_all()
        raise
    s = finish(fleet, killed=(victim,))
    assert s["agents_lost"] == 0 and s["outcomes"][victim] != "lost", s["outcomes"]
    assert s["reconnects"] == 1 and {a["id"]: a for a in s["per_agent"]}[victim]["reconnects"] == 1
    assert s["success_rate"] == 1.0, s["outcomes"]  # it got its mission again and arrived


def test_a_second_episode_against_standing_agents(tmp_path: Path):
    """Agents that ran one episode follow the next world's episode from its tick 0 (not from where the last
    run ended): the second run equals the in-process engine, and the first world's leftovers are dropped."""
    from test_runtime_parity import compare, reference

    n, steps = 4, 40
    fleet = Fleet(tmp_path, fleet="fault-episode", echo_world=False)
    world_args = ["--scenario", "circle", "--agents", str(n), "--mode", "lockstep", "--progress-every", "10",
                  "--startup-timeout", "120", "--deadline-ms", "10000"]
    try:
        fleet.start_world([*world_args, "--out", str(tmp_path / "one"), "--max-steps", "80", "--episode", "7"])
        for i in range(n):
            fleet.start_agent(i, agent_args("dmca", "learned", default_model(), QUERY_TIMEOUT_MS))
        assert fleet.wait_world(timeout=180) == 0, "\n".join(fleet.world_lines[-20:])
        fleet.world_lines.clear()
        fleet.start_world([*world_args, "--out", str(tmp_path / "two"), "--max-steps", str(steps)])
        assert fleet.wait_world(timeout=180) == 0, "\n".join(fleet.world_lines[-20:])
    finally:
        fleet.stop_all(grace=5.0)
    one = json.loads((tmp_path / "one" / "summary.json").read_text())
    two = json.loads((tmp_path / "two" / "summary.json").read_text())
    assert one["episode"] == 7 and two["episode"] not in (None, 7)
    assert two["ticks"] == steps and two["deadline_misses"] == 0 and two["agents_lost"] == 0
    ref = reference(build("circle", n=n), default_model(), "learned", per_agent=True, max_steps=steps)
    diff, same_links = compare(ref, tmp_path / "two")
    assert diff < 1e-9 and same_links


def test_reply_after_the_timeout_is_a_failure(tmp_path: Path):
    n, slow = 6, 0
    fleet = start_fleet(tmp_path, "fault-late", n, "distance:6", max_steps=15,
                        extra={slow: ["--debug-reply-delay-ms", "700"]})  # fmt: skip
    s = finish(fleet)
    pa = {a["id"]: a for a in s["per_agent"]}
    ticks = s["ticks"]
    for j in (1, n - 1):  # they ask robot 0 every tick; it always answers 400 ms too late
        assert pa[j]["queries_failed"] == pa[j]["decisions"] == ticks
    for j in (2, 3, 4):
        assert pa[j]["queries_failed"] == 0
    d = np.load(tmp_path / "trajectories.npz")
    assert not (d["links"] == slow).any()  # nobody ever linked to robot 0
    assert pa[slow]["queries_served"] >= 2 * (ticks - 4)  # it did answer, late
    cc = s["cross_check"]
    assert cc["sent_equals_received_plus_failed"] and cc["served_ge_received"]
    assert cc["late_or_lost_replies"] >= 2 * (ticks - 4)
    assert s["decision_ms"]["max"] < QUERY_TIMEOUT_MS + SLACK_MS
    assert s["deadline_misses"] == 0


def test_missed_lockstep_deadline_stops_the_robot_that_tick(tmp_path: Path):
    n = 6
    fleet = Fleet(tmp_path, fleet="fault-deadline", echo_world=False)
    fleet.start_world(
        ["--scenario", "circle", "--agents", str(n), "--out", str(tmp_path), "--max-steps", "15",
         "--progress-every", "5", "--deadline-ms", "100"],
    )  # fmt: skip
    for i in range(n):  # robots 1 and 5 wait 300 ms for robot 0 every tick: past the world's 100 ms deadline
        extra = ["--debug-reply-delay-ms", "700"] if i == 0 else []
        fleet.start_agent(i, agent_args("dmca", "distance:6", default_model(), QUERY_TIMEOUT_MS, extra))
    s = finish(fleet)
    pa = {a["id"]: a for a in s["per_agent"]}
    ticks = s["ticks"]
    assert pa[1]["deadline_misses"] == pa[5]["deadline_misses"] == ticks
    assert s["deadline_misses"] >= 2 * ticks and s["late_cmds"] > 0
    d = np.load(tmp_path / "trajectories.npz")
    miss, P = d["deadline_miss"], d["positions"]
    assert miss[:, 1].all() and miss[:, 5].all()
    for j in (1, 5):  # a robot whose command missed the deadline stands still
        assert np.array_equal(P[:, j], np.broadcast_to(P[0, j], P[:, j].shape))
    assert not np.array_equal(P[-1, 3], P[0, 3])  # the others move


ROGUE = r"""
import signal, sys, threading, time
import msgpack, zenoh
from dmca.protocol import Cmd, Sense, encode
from dmca.protocol.zenoh_config import local_config

fleet, listen, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: stop.set())
signal.signal(signal.SIGINT, lambda *a: stop.set())
garbage = [
    b"\xff\xfe\x00garbage",
    msgpack.packb([1, 2, 3]),
    msgpack.packb({"v": 1, "t": "cmd"}),
    msgpack.packb({"v": 2, "t": "cmd", "id": 0}),
    msgpack.packb({"v": 1, "t": "intent_reply", "id": 0, "tick": 0, "goal": [1e300 * 1e300, 0.0],
                   "v_pref": 1.0, "heading": 0.0}),
    msgpack.packb({"v": 1, "t": "sense", "id": "x"}),
]
s = zenoh.open(local_config(listen=[listen]))
answered = [0]
def on_query(q):
    for g in garbage:
        q.reply(q.key_expr, g)
    answered[0] += 1
qa = s.declare_queryable(f"dmca/{fleet}/agent/*/intent", on_query)
print("rogue up", flush=True)
try:
    while not stop.is_set():
        for i in range(n):
            for g in garbage:
                s.put(f"dmca/{fleet}/agent/{i}/cmd", g)
                s.put(f"dmca/{fleet}/agent/{i}/sense", g)
            # a well-formed cmd on another robot's key
            other = Cmd(id=(i + 1) % n, tick=0, action=0, speed=1.0, dpsi=0.0)
            s.put(f"dmca/{fleet}/agent/{i}/cmd", encode(other))
            # a well-formed sense from the far future: accepted, it would latch the robot on that tick
            forged = Sense(id=i, tick=10**6, time=1e5, pos=(0.0, 0.0), vel=(0.0, 0.0), heading=0.0, radius=0.5)
            s.put(f"dmca/{fleet}/agent/{i}/sense", encode(forged))
        time.sleep(0.02)
finally:
    print("rogue answered", answered[0], flush=True)
    qa.undeclare()
    s.close()
"""


def test_rogue_process_is_counted_and_ignored(tmp_path: Path):
    from test_runtime_parity import compare, reference

    n = 6
    fleet = Fleet(tmp_path, fleet="fault-rogue", echo_world=False)
    rogue_ep = fleet.free_endpoint()
    script = tmp_path / "rogue.py"
    script.write_text(ROGUE)
    rogue = fleet.start_other([sys.executable, str(script), "fault-rogue", rogue_ep, str(n)], "rogue.log")
    try:
        t0 = time.monotonic()
        while "rogue up" not in (fleet.logs / "rogue.log").read_text():
            assert rogue.poll() is None and time.monotonic() - t0 < 60, (fleet.logs / "rogue.log").read_text()
            time.sleep(0.05)
    except BaseException:
        fleet.stop_all()
        raise
    fleet.start_world(
        ["--scenario", "circle", "--agents", str(n), "--out", str(tmp_path), "--max-steps", "60",
         "--progress-every", "10"],
        connect=[rogue_ep],
    )  # fmt: skip
    for i in range(n):
        fleet.start_agent(
            i, agent_args("dmca", "distance:6", default_model(), QUERY_TIMEOUT_MS), connect=[rogue_ep]
        )
    s = finish(fleet)
    assert s["dropped"]["world"].get("cmd", 0) > 0
    assert s["dropped"]["agents"].get("intent_reply", 0) > 0
    assert s["dropped"]["agents"].get("sense", 0) > 0
    assert s["messages"]["queries_failed"] == 0 and s["deadline_misses"] == 0
    # the garbage changed nothing: the run equals the in-process engine
    ref = reference(build("circle", n=n), default_model(), "distance:6", per_agent=True, max_steps=60)
    diff, same_links = compare(ref, tmp_path)
    assert diff < 1e-9 and same_links
    assert "rogue answered" in (fleet.logs / "rogue.log").read_text()


def _procs_with(text: str) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd and int(d.name) != os.getpid():
            pids.append(int(d.name))
    return pids


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_launcher_leaves_no_orphans(tmp_path: Path, sig: int):
    name = f"orphans-{int(sig)}-{os.getpid()}"
    argv = [sys.executable, "-m", "dmca.deploy.cli", "launch", "--scenario", "circle", "--agents", "3",
            "--policy", "dmca", "--model", default_model(), "--comm", "none", "--max-steps", "100000",
            "--fleet", name, "--out", str(tmp_path), "--progress-every", "5",
            # realtime at 5 Hz: the 3-robot circle needs over 20 s, so the signal lands mid-run on any machine
            "--mode", "realtime", "--rate", "5"]  # fmt: skip
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        t0 = time.monotonic()
        assert p.stdout is not None
        for line in p.stdout:
            if "[world] tick" in line:
                break
            assert time.monotonic() - t0 < 120, "launch did not start"
        children = [q for q in _procs_with(f"--fleet {name}") if q != p.pid]
        assert len(children) == 4  # world + 3 agents
        p.send_signal(sig)
        p.wait(timeout=30)
        if sig == signal.SIGINT:
            assert p.returncode == 130
            assert json.loads((tmp_path / "summary.json").read_text())["interrupted"] is True
        t0 = time.monotonic()
        while _procs_with(f"--fleet {name}"):
            assert time.monotonic() - t0 < 20, f"orphans left: {_procs_with(f'--fleet {name}')}"
            time.sleep(0.1)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        for pid in _procs_with(f"--fleet {name}"):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_agent_exits_cleanly_on_signal_with_a_query_parked(tmp_path: Path, sig: int):
    import zenoh

    from dmca.protocol import IntentQuery, Mission, encode
    from dmca.protocol.keys import FleetKeys
    from dmca.protocol.zenoh_config import free_tcp_port, local_config, loopback_endpoint

    keys = FleetKeys("sig")
    ep = loopback_endpoint(free_tcp_port())
    session = zenoh.open(local_config(listen=[ep]))
    seen = []
    sub = session.liveliness().declare_subscriber(keys.all_alive, lambda s: seen.append(s.kind), history=True)
    argv = [sys.executable, "-m", "dmca.deploy.cli", "agent", "--id", "0", "--fleet", "sig", "--connect", ep,
            "--model", default_model(), "--reply-wait-ms", "60000", "--query-timeout-ms", "50"]  # fmt: skip
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        t0 = time.monotonic()
        while not seen:
            assert p.poll() is None and time.monotonic() - t0 < 60, p.stdout.read() if p.stdout else ""
            time.sleep(0.05)
        session.put(keys.mission(0), encode(Mission(goal=(1.0, 0.0), v_pref=1.0, radius=0.3)))
        # a query for a tick that never comes stays parked in the endpoint (reply wait 60 s)
        h = session.get(keys.intent(0), payload=encode(IntentQuery(tick=5, asker=1)), timeout=30.0)
        time.sleep(0.3)
        t0 = time.monotonic()
        p.send_signal(sig)
        assert p.wait(timeout=10) == 0
        assert time.monotonic() - t0 < 5.0
        replies = list(h)  # the parked query ends with the agent (not after its 30 s timeout), unanswered
        assert all(r.ok is None for r in replies) and time.monotonic() - t0 < 10.0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        sub.undeclare()
        session.close()
