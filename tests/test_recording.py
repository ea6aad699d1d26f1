"""MCAP recordings (issue 35): real fleets (world and agent processes, real Zenoh on loopback), read back with
the ``mcap`` reader; ``dmca replay`` against ``summary.json``; ``dmca agent --record``; the Foxglove live view
as a WebSocket client sees it; ``dmca eval --record``."""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

pytest.importorskip("zenoh")
mcap_reader = pytest.importorskip("mcap.reader")

from dmca.deploy.launch import CHILD_ENV, Fleet, agent_args, default_model  # noqa: E402
from dmca.protocol import Cmd  # noqa: E402
from dmca.sim_world.recording import WorldRecorder, read_recording, world_topics  # noqa: E402

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]

DT_NS = 100_000_000
ENV = {**os.environ, **CHILD_ENV}


def cli(*args: str, timeout: float = 200) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dmca.deploy.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=ENV)  # fmt: skip


def raw_messages(path: Path) -> tuple[dict[str, str], list[tuple[str, int, dict]]]:
    """(topic -> schema name, [(topic, log_time, message)]) straight from the mcap reader."""
    with open(path, "rb") as f:
        r = mcap_reader.make_reader(f)
        summary = r.get_summary()
        assert summary is not None
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        msgs = [(c.topic, m.log_time, json.loads(m.data)) for _, c, m in r.iter_messages(log_time_order=False)]
    return schemas, msgs


def assert_messages_match_their_schemas(path: Path) -> int:
    """Every message of the file validates against its channel's JSON schema; returns how many."""
    jsonschema = pytest.importorskip("jsonschema")
    n = 0
    validators: dict[int, object] = {}
    with open(path, "rb") as f:
        for schema, channel, message in mcap_reader.make_reader(f).iter_messages(log_time_order=False):
            assert schema is not None and schema.encoding == "jsonschema" and channel.message_encoding == "json"
            v = validators.get(schema.id)
            if v is None:
                d = json.loads(schema.data)
                jsonschema.Draft202012Validator.check_schema(d)
                v = validators[schema.id] = jsonschema.Draft202012Validator(d)
            v.validate(json.loads(message.data))
            n += 1
    return n


def assert_replay_equals_summary(out: Path, rec: Path) -> dict:
    s = json.loads((out / "summary.json").read_text())
    p = cli("replay", str(rec), "--json")
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout) == s
    return s


def test_launch_recording_reads_back(tmp_path: Path):
    n, steps = 4, 30
    p = cli("launch", "--scenario", "circle", "--agents", str(n), "--policy", "dmca", "--model", default_model(),
            "--comm", "learned", "--max-steps", str(steps), "--fleet", "rec-launch", "--out", str(tmp_path),
            "--progress-every", "0", "--query-timeout-ms", "500", "--deadline-ms", "10000")  # fmt: skip
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    rec = tmp_path / "run.mcap"
    assert f"[launch] recording: {rec}" in p.stdout
    s = json.loads((tmp_path / "summary.json").read_text())
    T = s["ticks"]
    assert T == steps and s["deadline_misses"] == 0
    schemas, msgs = raw_messages(rec)
    # every channel present, with the standard schemas where a viewer needs them
    assert set(schemas) == set(world_topics(n))
    assert schemas["/scene"] == "foxglove.SceneUpdate" and schemas["/world/events"] == "foxglove.Log"
    assert all(schemas[f"/robot/{i}/pose"] == "foxglove.PoseInFrame" for i in range(n))
    by_topic: dict[str, list[tuple[int, dict]]] = {}
    for topic, t, m in msgs:
        by_topic.setdefault(topic, []).append((t, m))
    # one pose per robot per tick (0..T: the state of every tick and the final one), on simulation time
    fleet_states = sorted((m["tick"], t, m) for t, m in by_topic["/world/state"])
    assert [k for k, _, _ in fleet_states] == list(range(T + 1))
    assert all(t == k * DT_NS for k, t, _ in fleet_states)
    for i in range(n):
        poses = sorted(by_topic[f"/robot/{i}/pose"], key=lambda x: x[0])
        assert [t for t, _ in poses] == [k * DT_NS for k in range(T + 1)]
        for (t, pose), (_, _, fs) in zip(poses, fleet_states):
            st = fs["robots"][i]
            assert st["id"] == i and pose["pose"]["position"]["x"] == st["position"][0]
            assert pose["timestamp"]["sec"] == t // 10**9
    # commands: every decision, with every Cmd field; links and queries equal summary.json's
    pa = {a["id"]: a for a in s["per_agent"]}
    fields = {f.name for f in dataclasses.fields(Cmd)}
    total_links = 0
    batches = [m for _, m in by_topic["/world/cmds"]]
    for i in range(n):
        cmds = [c for b in batches for c in b["cmds"] if c["id"] == i]
        assert len(cmds) == pa[i]["decisions"] == T
        assert fields <= set(cmds[0]) and "received" in cmds[0]
        links = sum(len(c["links"]) for c in cmds)
        assert links == pa[i]["links"]
        for k in ("queries_sent", "replies_received", "queries_failed", "bytes_sent", "bytes_received"):
            assert sum(c[k] for c in cmds) == pa[i][k], k
        total_links += links
    assert total_links == s["messages"]["links"] > 0
    ticks = [m for _, m in by_topic["/world/tick"]]
    assert [m["tick"] for m in ticks] == list(range(T))
    assert sum(m["links_made"] for m in ticks) == total_links == sum(len(m["links"]) for m in ticks)
    # the scene: one update per tick and a final one; every robot a disk; the links drawn as line segments
    scenes = sorted(by_topic["/scene"], key=lambda x: x[0])
    assert len(scenes) == T + 1
    for (_, sc), tk in zip(scenes, ticks):
        ents = {e["id"]: e for e in sc["entities"]}
        assert all(f"robot/{i}" in ents and ents[f"robot/{i}"]["cylinders"] for i in range(n))
        assert len(ents["links"]["lines"][0]["points"]) == 2 * tk["links_made"]
    final = {e["id"]: e for e in scenes[-1][1]["entities"]}
    assert [final[f"robot/{i}"]["metadata"][0]["value"] for i in range(n)] == s["outcomes"]
    assert assert_messages_match_their_schemas(rec) == len(msgs)
    # dmca replay: the same numbers as summary.json, from the recording alone
    assert_replay_equals_summary(tmp_path, rec)
    p = cli("replay", str(rec))
    assert p.returncode == 0, p.stderr
    assert f"success {s['success_rate']:.2f}" in p.stdout and f"{s['messages']['links']} links" in p.stdout
    npz = tmp_path / "replayed.npz"
    assert cli("replay", str(rec), "--npz", str(npz)).returncode == 0
    import numpy as np

    a, b = np.load(tmp_path / "trajectories.npz"), np.load(npz)
    for k in ("positions", "headings", "goal_step", "collision_step", "links_per_tick", "lost_step"):
        assert np.array_equal(a[k], b[k]), k


def _scenario(path: Path) -> Path:
    """0 and 1 meet head-on (straight, no safety layer: a collision); 2 arrives quickly; 3 has far to go."""
    path.write_text(json.dumps({"name": "events", "max_steps": 80, "obstacles": [], "agents": [
        {"start": [-4.0, 0.0], "goal": [5.0, 0.0], "radius": 0.3},
        {"start": [4.0, 0.0], "goal": [-5.0, 0.0], "radius": 0.3},
        {"start": [0.0, 3.0], "goal": [0.8, 3.0], "radius": 0.3},
        {"start": [-8.0, -4.0], "goal": [8.0, -4.0], "radius": 0.3},
    ]}))  # fmt: skip
    return path


def test_events_lost_robot_and_agent_record(tmp_path: Path):
    scen = _scenario(tmp_path / "events.json")
    out = tmp_path / "run"
    own = tmp_path / "agent2.mcap"
    fleet = Fleet(out, fleet="rec-events", echo_world=False)
    try:
        fleet.start_world(["--scenario", str(scen), "--out", str(out), "--progress-every", "5",
                           "--startup-timeout", "120", "--deadline-ms", "10000"])  # fmt: skip
        for i in range(4):
            extra = ["--record", str(own)] if i == 2 else []
            fleet.start_agent(i, agent_args("straight", "none", None, 300.0, extra, safety="none"))
        t0 = time.monotonic()
        while fleet.last_tick < 10:
            assert time.monotonic() - t0 < 150, "\n".join(fleet.world_lines[-10:])
            assert fleet.world is not None and fleet.world.poll() is None, "\n".join(fleet.world_lines[-20:])
            time.sleep(0.02)
        os.kill(fleet.agents[3].pid, signal.SIGKILL)
        assert fleet.wait_world(timeout=180) == 0, "\n".join(fleet.world_lines[-30:])
    finally:
        fleet.stop_all(grace=5.0)
    s = json.loads((out / "summary.json").read_text())
    assert s["outcomes"] == ["collision", "collision", "goal", "lost"]
    pa = {a["id"]: a for a in s["per_agent"]}
    r = read_recording(out / "run.mcap")
    ev = r.topics["/world/events"]
    kinds = Counter((e["kind"], e["robot"]) for e in ev if e["kind"] != "deadline_miss")
    assert kinds == {("collision", 0): 1, ("collision", 1): 1, ("goal", 2): 1, ("out_of_touch", 3): 1, ("lost", 3): 1}
    misses = Counter(e["robot"] for e in ev if e["kind"] == "deadline_miss")  # robot 3, if killed mid-tick
    assert all(misses[i] == pa[i]["deadline_misses"] for i in range(4)) and sum(misses.values()) <= 1
    for e in ev:
        if e["kind"] == "goal":
            assert e["step"] == pa[2]["goal_step"] and e["level"] == 2
        if e["kind"] == "collision":
            assert e["step"] == pa[e["robot"]]["collision_step"] and e["level"] == 4
        if e["kind"] == "lost":
            assert e["tick"] == pa[3]["lost_step"] >= 10
    # the lost robot is recorded as not alive from then on
    st3 = [m["robots"][3] | {"tick": m["tick"]} for m in r.topics["/world/state"]]
    assert all(m["alive"] == (m["tick"] < pa[3]["lost_step"]) for m in st3 if m["tick"] != pa[3]["lost_step"])
    assert_replay_equals_summary(out, out / "run.mcap")
    # robot 2's own recording: one cmd and one pose per decision it made, as the world counted them
    assert_messages_match_their_schemas(out / "run.mcap")
    assert_messages_match_their_schemas(own)
    a = read_recording(own)
    assert a.metadata["agent"]["id"] == 2 and a.metadata["final"]["decisions"] == pa[2]["decisions"]
    assert a.schemas["/robot/2/pose"] == "foxglove.PoseInFrame"
    assert a.schemas["/robot/2/scene"] == "foxglove.SceneUpdate"
    cmds = a.topics["/robot/2/cmd"]
    assert len(cmds) == len(a.topics["/robot/2/pose"]) == len(a.topics["/robot/2/sense"]) == pa[2]["decisions"]
    world_cmds = [c for b in r.topics["/world/cmds"] for c in b["cmds"] if c["id"] == 2]
    assert [c["tick"] for c in cmds] == [c["tick"] for c in world_cmds]
    assert [c["links"] for c in cmds] == [c["links"] for c in world_cmds]
    assert a.log_times["/robot/2/cmd"] == [c["tick"] * DT_NS for c in cmds]  # simulation time
    assert a.topics["/robot/2/mission"][0]["goal"] == [0.8, 3.0]


def test_safety_fields_of_a_cmd_flow_into_the_recording(tmp_path: Path):
    """Every Cmd field is recorded (the safety layer's included) and its overrides become events."""
    from dmca.sim_world.scenarios import build

    scen = build("circle", n=2, radius=None, trial=0)
    rec = WorldRecorder(tmp_path / "x.mcap", scen, {}, 0.1, realtime=False)
    rec.cmd(Cmd(id=0, tick=0, action=2, speed=1.0, dpsi=0.0, safety_override=True, safety_fallback=True), 0, False,
            1.5)  # fmt: skip
    rec.cmd(Cmd(id=1, tick=0, action=2, speed=1.0, dpsi=0.0), 0, False, 1.0)
    rec.close()
    r = read_recording(tmp_path / "x.mcap")
    c0, c1 = r.topics["/world/cmds"][0]["cmds"]
    assert set(c0) == {f.name for f in dataclasses.fields(Cmd)} | {"received"}
    assert c0["safety_override"] is True and c1["safety_override"] is False and c0["received"]["age_ms"] == 1.5
    assert [(e["kind"], e["robot"]) for e in r.topics["/world/events"]] == [("safety_override", 0),
                                                                             ("safety_fallback", 0)]


def test_replay_bad_input_is_one_line(tmp_path: Path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all" * 10)
    for arg in (str(tmp_path / "missing.mcap"), str(junk)):
        p = cli("replay", arg, timeout=60)
        assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1 and p.stderr.startswith("dmca replay: error:")
    # an MCAP that is not a world recording
    from dmca.sim_world.recording import LOG, McapLog

    other = McapLog(tmp_path / "other.mcap")
    other.log("/x", LOG, {"message": "hi"}, 0)
    other.close()
    p = cli("replay", str(tmp_path / "other.mcap"), timeout=60)
    assert p.returncode == 2 and "not a dmca world recording" in p.stderr and "Traceback" not in p.stderr


def test_a_recording_cut_short_still_replays_up_to_the_cut(tmp_path: Path):
    """The world killed mid-run leaves a file without its end: replay reads what is complete."""
    import numpy as np

    from dmca.sim_world.engine import BatchedEngine
    from dmca.sim_world.scenarios import build

    scen = build("circle", n=3, radius=None, trial=0)
    e = BatchedEngine([scen])
    path = tmp_path / "run.mcap"
    rec = WorldRecorder(path, scen, {"scenario_source": "circle", "policy": "straight", "comm": "none", "model": "",
                                     "mode": "lockstep", "rate_hz": None, "fleet": "x", "trial": 0,
                                     "max_steps": 500, "scenario_name": scen.name}, 0.1, False,
                        chunk_size=2048)  # fmt: skip
    alive = np.ones(3, dtype=bool)
    for k in range(40):
        for i in range(3):
            rec.cmd(Cmd(id=i, tick=k, action=2, speed=1.0, dpsi=0.0), k, False, 1.0)
        rec.tick(k, e, alive, alive, ~alive, [], 0)
        e.apply(np.arange(3), np.ones(3), np.zeros(3))
        rec.stepped(k, e)
        rec.run_pending()
    rec.close()
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    r = read_recording(cut)
    assert r.truncated and 5 < len(r.topics["/world/tick"]) < 40
    assert [m["tick"] for m in r.topics["/world/tick"]] == list(range(len(r.topics["/world/tick"])))
    p = cli("replay", str(cut), "--json", timeout=60)
    assert p.returncode == 0 and "is cut short" in p.stderr, p.stderr
    s = json.loads(p.stdout)
    assert s["interrupted"] is True and s["n_agents"] == 3 and s["per_agent"][0]["decisions"] >= 5


def _ws_connect(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
               "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n").encode())  # fmt: skip
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert b" 101 " in head.split(b"\r\n")[0], head
    return s


def _ws_recv(s: socket.socket) -> tuple[int, bytes]:
    def exact(k: int) -> bytes:
        b = b""
        while len(b) < k:
            chunk = s.recv(k - len(b))
            if not chunk:
                raise ConnectionError("closed")
            b += chunk
        return b

    h = exact(2)
    op, ln = h[0] & 0x0F, h[1] & 0x7F
    if ln == 126:
        ln = struct.unpack(">H", exact(2))[0]
    elif ln == 127:
        ln = struct.unpack(">Q", exact(8))[0]
    return op, exact(ln)


def _ws_send_text(s: socket.socket, text: str) -> None:
    data = text.encode()
    mask = os.urandom(4)
    hdr = bytes([0x81]) + (bytes([0x80 | len(data)]) if len(data) < 126 else bytes([0x80 | 126]) +
                           struct.pack(">H", len(data)))  # fmt: skip
    s.sendall(hdr + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))


def test_live_view_serves_the_scene_to_a_foxglove_client(tmp_path: Path):
    pytest.importorskip("foxglove")
    from dmca.protocol.zenoh_config import free_tcp_port

    port = free_tcp_port()
    scen = _scenario(tmp_path / "events.json")
    fleet = Fleet(tmp_path, fleet="rec-view", echo_world=False)
    try:
        fleet.start_world(["--scenario", str(scen), "--out", str(tmp_path), "--progress-every", "0",
                           "--view", "--view-port", str(port), "--no-record", "--startup-timeout", "120"])  # fmt: skip
        t0 = time.monotonic()
        while not any("live view: open ws://127.0.0.1:" in x for x in fleet.world_lines):
            assert time.monotonic() - t0 < 60 and fleet.world.poll() is None, "\n".join(fleet.world_lines)
            time.sleep(0.05)
        ws = _ws_connect(port)  # connect before the robots come up, so it sees the run from its start
        channels: dict[str, int] = {}
        while "/scene" not in channels:
            op, data = _ws_recv(ws)
            if op == 1:
                msg = json.loads(data)
                if msg["op"] == "advertise":
                    channels.update({c["topic"]: c["id"] for c in msg["channels"]})
        assert {"/scene", "/world/events", "/robot/0/pose"} <= set(channels)
        sub = {"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channels["/scene"]}]}
        _ws_send_text(ws, json.dumps(sub))
        for i in range(4):
            fleet.start_agent(i, agent_args("straight", "none", None, 300.0))
        scene = None
        while scene is None:
            op, data = _ws_recv(ws)
            if op == 2 and data[0] == 1:  # binary MessageData: opcode, subscription id, log time, payload
                sub, = struct.unpack("<I", data[1:5])
                assert sub == 7
                scene = json.loads(data[13:])
        ids = {e["id"] for e in scene["entities"]}
        assert {f"robot/{i}" for i in range(4)} <= ids and "links" in ids
        ws.close()
        assert fleet.wait_world(timeout=180) == 0, "\n".join(fleet.world_lines[-30:])
    finally:
        fleet.stop_all(grace=5.0)
    assert not (tmp_path / "run.mcap").exists()  # --no-record with --view: the view only


def test_eval_record_writes_one_mcap_per_trial(tmp_path: Path):
    scen = _scenario(tmp_path / "events.json")
    p = cli("eval", "--scenario", str(scen), "--policies", "straight", "--trials", "2", "--out", str(tmp_path / "e"),
            "--record", str(tmp_path / "rec"), "--quiet", "--no-plots", "--jitter", "0")  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    files = sorted((tmp_path / "rec").rglob("*.mcap"))
    assert [f.name for f in files] == ["trial_0.mcap", "trial_1.mcap"]
    assert assert_messages_match_their_schemas(files[0]) > 0
    r = read_recording(files[0])
    T = len(r.topics["/world/tick"])
    assert all(len(r.topics[f"/robot/{i}/pose"]) == T + 1 for i in range(4))
    assert r.schemas["/scene"] == "foxglove.SceneUpdate"
    assert Counter(e["kind"] for e in r.topics["/world/events"]) == {"collision": 2, "goal": 1}
    assert r.metadata["run"]["outcomes"][:3] == ["collision", "collision", "goal"]
    p = cli("replay", str(files[0]), timeout=60)  # not a world recording: one line, exit 2
    assert p.returncode == 2 and "a dmca eval trial" in p.stderr and "Traceback" not in p.stderr


def test_realtime_recording_is_on_wall_time(tmp_path: Path):
    scen = _scenario(tmp_path / "events.json")
    out = tmp_path / "rt"
    fleet = Fleet(out, fleet="rec-realtime", echo_world=False)
    t_start = time.time_ns()
    try:
        fleet.start_world(["--scenario", str(scen), "--out", str(out), "--progress-every", "0", "--mode", "realtime",
                           "--rate", "10", "--max-steps", "15", "--startup-timeout", "120"])  # fmt: skip
        for i in range(4):
            fleet.start_agent(i, agent_args("straight", "none", None, 300.0, safety="none"))
        assert fleet.wait_world(timeout=180) == 0, "\n".join(fleet.world_lines[-30:])
    finally:
        fleet.stop_all(grace=5.0)
    s = assert_replay_equals_summary(out, out / "run.mcap")
    r = read_recording(out / "run.mcap")
    assert r.metadata["run"]["clock"] == "wall" and s["mode"] == "realtime"
    ticks = r.log_times["/world/tick"]
    assert len(ticks) == s["ticks"] == 15
    assert t_start < ticks[0] < ticks[-1] < time.time_ns()
    gaps = [b - a for a, b in zip(ticks, ticks[1:])]
    assert 0.05e9 < sorted(gaps)[len(gaps) // 2] < 0.2e9  # 10 Hz on the wall clock


def test_an_interrupted_launch_replays_to_its_summary(tmp_path: Path):
    argv = [sys.executable, "-m", "dmca.deploy.cli", "launch", "--scenario", "circle", "--agents", "2", "--policy",
            "straight", "--comm", "none", "--max-steps", "100000", "--fleet", "rec-interrupt", "--out", str(tmp_path),
            "--progress-every", "3", "--mode", "realtime", "--rate", "10"]  # fmt: skip
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)
    try:
        assert p.stdout is not None
        t0 = time.monotonic()
        for line in p.stdout:
            if "[world] tick 6/" in line:
                break
            assert time.monotonic() - t0 < 120, "launch did not start"
        p.send_signal(signal.SIGINT)
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130
    s = assert_replay_equals_summary(tmp_path, tmp_path / "run.mcap")
    assert s["interrupted"] is True and s["ticks"] >= 6
