"""Robot-side sensing (``dmca agent --sensing peers``): no world process.

Units (fast): the peer table (range by edge distance, order, expiry, bad states), the simulated odometry,
the option checks. Processes (real Zenoh on loopback, multicast off): three simulated robots
(``--odom sim``) that get missions from ``dmca mission``, move toward their goals, hold still without one,
serve their goals only through the intent endpoint, and forget a robot whose states stop (SIGKILL). And a
ROS 2 round trip: a fake robot driver publishes CDR ``nav_msgs/Odometry`` on ``<ns>/odom`` and drives its
own unicycle with the ``geometry_msgs/Twist`` the agent publishes on ``<ns>/cmd_vel``.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from dmca.agent.node import NodeConfig, _check_sensing, add_arguments, config_from_args  # noqa: E402
from dmca.agent.peers import PeerTable, Pose, SimOdometry  # noqa: E402
from dmca.deploy import cdr  # noqa: E402
from dmca.deploy.cli import main  # noqa: E402
from dmca.deploy.launch import Fleet  # noqa: E402
from dmca.errors import UserError  # noqa: E402
from dmca.protocol import (  # noqa: E402
    DropCounter,
    IntentQuery,
    State,
    decode_cmd,
    decode_intent_reply,
    decode_state,
    decode_stats,
    encode,
)
from dmca.protocol.keys import FleetKeys  # noqa: E402
from dmca.protocol.zenoh_config import local_config  # noqa: E402
from dmca.sim_world.dynamics import DT, unicycle_step  # noqa: E402

K = FleetKeys("peers")


# --- units ----------------------------------------------------------------------------------------------


def _state(i: int, x: float, y: float, tick: int = 1, r: float = 0.5) -> State:
    return State(id=i, tick=tick, time=1.0, pos=(x, y), vel=(0.1 * i, 0.0), heading=0.2 * i, radius=r)


def test_peer_table_sense_range_order_expiry():
    t = PeerTable(K, 0, stale_s=0.5, drops=DropCounter())
    t.add(_state(1, 3.0, 0.0), now=10.0)
    t.add(_state(2, 0.0, 2.0), now=10.0)
    t.add(_state(3, 10.4, 0.0), now=10.0)  # centre 10.4 m, edge 9.9 m: in range
    t.add(_state(4, 10.6, 0.0), now=10.0)  # edge 10.1 m: out of range
    t.add(_state(5, 0.0, -3.0, r=1.0), now=10.0)  # edge 2.0 m, ties with robot 2: by id
    me = Pose((0.0, 0.0), (0.0, 0.0), 0.0)
    s = t.sense(7, 123.0, me, 0.3, sense_range=10.0, max_neighbors=10, now=10.2)
    assert s.id == 0 and s.tick == 7 and s.radius == 0.3 and s.time == 123.0
    assert s.n_id.tolist() == [2, 5, 1, 3] and s.n_kind == ("agent",) * 4
    assert s.n_pos[2].tolist() == [3.0, 0.0] and s.n_vel[2].tolist() == [0.1, 0.0] and s.n_heading[2] == 0.2
    assert t.sense(7, 1.0, me, 0.3, 10.0, max_neighbors=2, now=10.2).n_id.tolist() == [2, 5]
    t.add(_state(1, 3.0, 1.0, tick=2), now=10.4)  # a newer state of robot 1
    t.add(_state(1, 9.0, 9.0, tick=1), now=10.45)  # an older one arriving late: ignored
    s = t.sense(8, 1.0, me, 0.3, 10.0, 10, now=10.6)  # the others are 0.6 s old: expired
    assert s.n_id.tolist() == [1] and s.n_pos[0].tolist() == [3.0, 1.0]
    assert t.expired == 4 and t.received == 6
    assert t.sense(9, 1.0, me, 0.3, 10.0, 10, now=11.0).k == 0 and t.expired == 5


def test_peer_table_drops_bad_states():
    drops = DropCounter()
    t = PeerTable(K, 0, stale_s=0.5, drops=drops)
    sample = lambda key, payload: SimpleNamespace(key_expr=key, payload=payload)  # noqa: E731
    t.on_sample(sample(K.state(1), encode(_state(1, 1.0, 0.0))))
    t.on_sample(sample(K.state(2), encode(_state(3, 1.0, 0.0))))  # wrong key
    t.on_sample(sample(K.state(2), b"\xc1"))  # garbage
    t.on_sample(sample(K.state(0), encode(_state(0, 1.0, 0.0))))  # its own state: ignored
    assert list(t.fresh()) == [1] and drops["state"] == 2


def test_sim_odometry_is_the_engine_unicycle():
    o = SimOdometry((1.0, 2.0), 0.5)
    o.command(0.8, 0.2, DT)
    p, h, v = unicycle_step(np.array([1.0, 2.0]), np.float64(0.5), np.float64(0.8), np.float64(0.2))
    r = o.read()
    assert r.pos == (p[0], p[1]) and r.heading == float(h) and r.vel == (v[0], v[1])
    o.command(1.0, 0.1, 2 * DT)  # a 5 Hz tick: twice the distance, the same yaw rate
    assert abs(o.read().heading - (float(h) + 0.2)) < 1e-12
    o.hold()
    assert o.read().vel == (0.0, 0.0)


def _args(*argv: str) -> Any:
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(["--id", "0", *argv])


def test_option_checks():
    cfg = config_from_args(
        _args("--sensing", "peers", "--odom", "sim", "--start", "1,-2", "--state-rate", "5")
    )
    assert cfg.start == (1.0, -2.0) and cfg.state_rate == 5.0 and cfg.stale_ms == 500.0
    cfg = config_from_args(_args("--sensing", "peers", "--odom", "ros2", "--namespace", "/r1"))
    assert cfg.namespace == "/r1" and cfg.odom == "ros2"
    for argv, needle in [
        (("--odom", "sim"), "--odom is for --sensing peers"),
        (("--stale-ms", "100"), "--stale-ms is for --sensing peers"),
        (("--sensing", "peers", "--odom", "sim", "--namespace", "r"), "--namespace is for --odom ros2"),
        (("--sensing", "peers", "--odom", "ros2", "--start", "1,1"), "--start is for --odom sim"),
        (("--sensing", "peers", "--odom", "sim", "--start", "1"), "--start"),
    ]:
        with pytest.raises(UserError, match=needle):
            config_from_args(_args(*argv))
    for cfg, needle in [
        (NodeConfig(id=0, sensing="peers"), "--odom"),
        (NodeConfig(id=0, sensing="peers", odom="sim", state_rate=0.0), "--state-rate"),
        (NodeConfig(id=0, sensing="peers", odom="sim", stale_ms=-1.0), "--stale-ms"),
        (NodeConfig(id=0, sensing="peers", odom="sim", radius=0.0), "--radius"),
        (NodeConfig(id=0, sensing="peers", odom="ros2", profile="secure"), "--ros-connect"),
    ]:
        with pytest.raises(UserError, match=needle):
            _check_sensing(cfg)


# --- processes ------------------------------------------------------------------------------------------


class Watch:
    """An observer session: latest states and all commands per robot, stats and intent queries on demand."""

    def __init__(self, session: Any, keys: FleetKeys) -> None:
        self.s = session
        self.keys = keys
        self.lock = threading.Lock()
        self.states: dict[int, list[State]] = {}
        self.cmds: dict[int, list[Any]] = {}
        self.subs = [
            session.declare_subscriber(keys.all_state, self._on_state),
            session.declare_subscriber(keys.all_cmd, self._on_cmd),
        ]

    def _on_state(self, sample: Any) -> None:
        st = decode_state(sample.payload)
        with self.lock:
            self.states.setdefault(st.id, []).append(st)

    def _on_cmd(self, sample: Any) -> None:
        c = decode_cmd(sample.payload)
        with self.lock:
            self.cmds.setdefault(c.id, []).append(c)

    def last(self, i: int) -> State | None:
        with self.lock:
            return self.states[i][-1] if self.states.get(i) else None

    def cmds_of(self, i: int) -> list[Any]:
        with self.lock:
            return list(self.cmds.get(i, []))

    def stats(self, i: int) -> Any:
        for r in self.s.get(self.keys.stats(i), timeout=1.0):
            if r.ok is not None:
                return decode_stats(r.ok.payload)
        return None

    def intent(self, i: int, tick: int) -> Any:
        q = encode(IntentQuery(tick=tick, asker=99))
        for r in self.s.get(self.keys.intent(i), payload=q, timeout=1.0):
            if r.ok is not None:
                return decode_intent_reply(r.ok.payload)
        return None

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def wait_for(pred: Any, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def dist(st: State, goal: tuple[float, float]) -> float:
    return math.hypot(st.pos[0] - goal[0], st.pos[1] - goal[1])


@pytest.mark.timeout(180)
@pytest.mark.slow
def test_three_sim_robots_without_a_world(tmp_path: Path, capsys):
    fleet = Fleet(tmp_path, fleet="peers", echo_world=False)
    eps = [fleet.free_endpoint() for _ in range(3)]
    peers = ["--sensing", "peers", "--odom", "sim", "--stale-ms", "500", "--state-rate", "10"]
    robots = {  # id: (start, heading, policy args)
        0: ("0,0", 0.0, ["--policy", "orca"]),
        1: ("6,0", math.pi, ["--policy", "orca"]),
        2: ("3,3", -math.pi / 2, ["--policy", "dmca", "--model", "untrained", "--comm", "distance:6",
                                  "--record", str(tmp_path / "robot2.mcap")]),
    }
    t_start = time.time_ns()
    goals = {0: (6.0, 0.5), 1: (0.0, -0.5), 2: (3.0, -3.0)}
    procs: dict[int, Any] = {}
    try:
        for i, (start, heading, pol) in robots.items():
            argv = fleet.cli(
                "agent", "--id", str(i), "--fleet", "peers", "--listen", eps[i], *peers, "--start", start,
                "--start-heading", f"{heading!r}", "--query-timeout-ms", "200", "--log-level", "INFO", *pol,
                *(["--connect", eps[0]] if i else []),
            )  # fmt: skip
            procs[i] = fleet.start_other(argv, f"agent_{i}.log")
        with zenoh.open(local_config(listen=[], connect=[eps[0]])) as session:
            w = Watch(session, FleetKeys("peers"))
            try:
                # everyone publishes its state and senses the others (within 10 m) before any mission
                def all_sensed() -> bool:
                    st = [w.stats(i) for i in range(3)]
                    return all(s is not None and len(s.sensed) == 2 for s in st)

                wait_for(all_sensed, 60, "three robots sensing each other")
                wait_for(
                    lambda: all(w.last(i) is not None for i in range(3)), 10, "the states at the observer"
                )
                s0 = w.stats(0)
                assert (
                    s0.sensing == "peers" and not s0.has_mission and s0.states_sent > 0 and s0.decisions == 0
                )
                before = {i: w.last(i) for i in range(3)}
                assert all(not any(c.speed for c in w.cmds_of(i)) for i in range(3))  # holding still

                for i in (0, 1):
                    g = goals[i]
                    assert main(["mission", "--fleet", "peers", "--id", str(i), "--goal", f"{g[0]},{g[1]}",
                                 "--connect", eps[i]]) == 0  # fmt: skip
                t_mission = time.monotonic()

                def approached() -> bool:
                    return all(dist(w.last(i), goals[i]) < dist(before[i], goals[i]) - 1.5 for i in (0, 1))

                wait_for(approached, 20, "robots 0 and 1 to approach their goals")
                print(
                    f"robots 0 and 1 moved 1.5 m toward their goals in {time.monotonic() - t_mission:.1f} s"
                )
                # robot 2 has no mission: it has not moved, commanded nothing, decided nothing
                last2 = w.last(2)
                assert last2.pos == before[2].pos and last2.vel == (0.0, 0.0)
                assert w.cmds_of(2) and not any(c.speed or c.dpsi for c in w.cmds_of(2))
                assert w.stats(2).decisions == 0
                # goals travel only through the intent endpoint, for the tick asked for
                st0 = w.last(0)
                rep = w.intent(0, st0.tick)
                assert rep is not None and rep.goal == goals[0] and rep.tick == st0.tick
                assert rep.heading == st0.heading
                # robot 2 (dmca, distance:6) gets a mission: it decides and queries its neighbours
                assert (
                    main(["mission", "--fleet", "peers", "--id", "2", "--goal", "3,-3", "--connect", eps[2]])
                    == 0
                )

                def queried() -> bool:
                    return sum(c.replies_received for c in w.cmds_of(2)) >= 5

                wait_for(queried, 20, "robot 2 to query its neighbours")
                c2 = [c for c in w.cmds_of(2) if c.queries_sent]
                assert all(c.queries_sent == c.replies_received + c.queries_failed for c in c2)
                assert {p for c in c2 for p in c.links} <= {0, 1}

                # SIGKILL robot 1: its last state expires after --stale-ms at the others
                procs[1].send_signal(signal.SIGKILL)
                procs[1].wait(timeout=10)
                t_kill = time.monotonic()
                wait_for(lambda: 1 not in w.stats(0).sensed and 1 not in w.stats(2).sensed, 10,
                         "robot 1's state to expire")  # fmt: skip
                print(f"robot 1 no longer sensed {time.monotonic() - t_kill:.2f} s after the kill")
                s0 = w.stats(0)
                assert s0.states_expired >= 1 and s0.sensed == (2,) and 1 not in s0.peers
                assert s0.dropped == {}
            finally:
                w.close()
    finally:
        fleet.stop_all(grace=5.0)
    for i in (0, 2):  # SIGTERM: a clean exit
        assert procs[i].returncode == 0, (tmp_path / f"logs/agent_{i}.log").read_text()[-2000:]
    # robot 2 recorded its own decisions (dmca agent --record), on the wall clock (peer sensing)
    from dmca.sim_world.recording import read_recording

    r = read_recording(tmp_path / "robot2.mcap")
    cmds = r.topics["/robot/2/cmd"]
    assert len(cmds) == r.metadata["final"]["decisions"] == len(r.topics["/robot/2/pose"]) >= 5
    assert sum(c["replies_received"] for c in cmds) >= 5 and {p for c in cmds for p in c["links"]} <= {0, 1}
    assert all(t_start < t < time.time_ns() for t in r.log_times["/robot/2/cmd"])
    assert r.topics["/robot/2/mission"][0]["goal"] == [3.0, -3.0] and r.metadata["agent"]["sensing"] == "peers"


def _odom(x: float, y: float, yaw: float, v: float, w: float, stamp: float) -> bytes:
    q = cdr.Quaternion(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    return cdr.encode_odometry(
        cdr.Odometry(
            header=cdr.Header(cdr.Time(int(stamp), int((stamp % 1) * 1e9)), "odom"),
            child_frame_id="base_link",
            pose=cdr.Pose(cdr.Vector3(x, y, 0.0), q),
            twist=cdr.Twist(cdr.Vector3(v, 0.0, 0.0), cdr.Vector3(0.0, 0.0, w)),
        )
    )


class FakeDriver:
    """A ROS 2 robot behind zenoh-bridge-ros2dds: a unicycle driven by cmd_vel, publishing odom at 20 Hz."""

    def __init__(self, session: Any, ns: str) -> None:
        self.x = self.y = self.yaw = 0.0
        self.v = self.w = 0.0
        self.twists: list[
            tuple[float, cdr.Twist, tuple[float, float, float]]
        ] = []  # (time, twist, pose then)
        self.lock = threading.Lock()
        self.publishing = threading.Event()
        self.stop = threading.Event()
        self.pub = session.declare_publisher(f"{ns}/odom")
        self.sub = session.declare_subscriber(f"{ns}/cmd_vel", self._on_twist)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _on_twist(self, sample: Any) -> None:
        t = cdr.decode_twist(sample.payload)
        with self.lock:
            self.v, self.w = t.linear.x, t.angular.z
            self.twists.append((time.monotonic(), t, (self.x, self.y, self.yaw)))

    def _run(self) -> None:
        dt = 0.05
        while not self.stop.wait(dt):
            if not self.publishing.is_set():
                continue
            with self.lock:
                self.yaw += self.w * dt
                self.x += self.v * math.cos(self.yaw) * dt
                self.y += self.v * math.sin(self.yaw) * dt
                data = _odom(self.x, self.y, self.yaw, self.v, self.w, time.time())
            self.pub.put(data)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2)
        self.sub.undeclare()
        self.pub.undeclare()


@pytest.mark.timeout(120)
@pytest.mark.slow
def test_ros2_round_trip(tmp_path: Path):
    fleet = Fleet(tmp_path, fleet="ros", echo_world=False)
    fleet_ep, bridge_ep = fleet.free_endpoint(), fleet.free_endpoint()
    goal = (3.0, 3.0)  # 45 degrees to the left of the robot's heading
    with zenoh.open(local_config(listen=[bridge_ep])) as bridge:  # what zenoh-bridge-ros2dds would be
        drv = FakeDriver(bridge, "robot1")
        try:
            argv = fleet.cli(
                "agent", "--id", "0", "--fleet", "ros", "--listen", fleet_ep, "--policy", "orca",
                "--sensing", "peers", "--odom", "ros2", "--namespace", "/robot1", "--ros-connect", bridge_ep,
                "--log-level", "INFO",
            )  # fmt: skip
            proc = fleet.start_other(argv, "agent_0.log")
            # no odometry yet: the agent holds the robot still
            wait_for(lambda: len(drv.twists) >= 3, 60, "zero twists before any odometry")
            assert all(t.linear.x == 0 and t.angular.z == 0 for _, t, _ in drv.twists)
            drv.publishing.set()
            time.sleep(1.0)  # odometry flowing, no mission: still zero
            n0 = len(drv.twists)
            assert all(t.linear.x == 0 and t.angular.z == 0 for _, t, _ in drv.twists)
            assert main(["mission", "--fleet", "ros", "--id", "0", "--goal", f"{goal[0]},{goal[1]}",
                         "--connect", fleet_ep]) == 0  # fmt: skip
            wait_for(lambda: math.hypot(drv.x - goal[0], drv.y - goal[1]) < 2.0, 30, "the robot to approach")
            with drv.lock:
                moving = [(t, pose) for _, t, pose in drv.twists[n0:] if t.linear.x or t.angular.z]
            assert moving
            first, _ = moving[0]
            assert first.angular.z > 0  # it turns left, toward the goal
            for t, (x, y, yaw) in moving:
                bearing = math.atan2(goal[1] - y, goal[0] - x)
                err = (bearing - yaw + math.pi) % (2 * math.pi) - math.pi
                assert 0.0 <= t.linear.x <= 1.0 + 1e-9  # v_pref of the mission (default 1 m/s)
                assert abs(t.angular.z) <= math.pi / 6 / DT + 1e-9
                if abs(err) > 0.3:  # clearly off course: it turns the right way
                    assert math.copysign(1.0, t.angular.z) == math.copysign(1.0, err), (t, err)
            assert max(t.linear.x for t, _ in moving) > 0.5
        finally:
            fleet.stop_all(grace=5.0)
            time.sleep(0.3)
            with drv.lock:
                last = drv.twists[-1][1]
            drv.close()
    assert proc.returncode == 0, (tmp_path / "logs/agent_0.log").read_text()[-2000:]
    assert last.linear.x == 0 and last.angular.z == 0  # a zero twist on the way out
