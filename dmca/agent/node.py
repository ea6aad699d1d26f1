"""``dmca agent``: one robot's process in a distributed fleet (DESIGN §7).

The node opens a Zenoh session and serves, for robot ``--id``:

* ``agent/<id>/intent``: the goal endpoint (:mod:`dmca.agent.goal_endpoint`);
* ``agent/<id>/stats``: what it served, which peers it sees, what it dropped (:class:`dmca.protocol.Stats`);
* ``alive/<id>``: its liveliness token, declared last, once everything above is up and the policy is warm.

It listens to ``agent/<id>/mission``. A decision: Observation from a sense message (neighbour ids are robot
ids) -> features (the shared builder) -> link selection -> concurrent intent queries to the selected peers
(:mod:`dmca.agent.intent_client`; no reply within the timeout = no link, counted as failed) -> policy ->
``agent/<id>/cmd`` with the telemetry of that decision. Decisions run on the main thread; the endpoint
answers from Zenoh's callback threads meanwhile. Where the sense comes from (``--sensing``):

* ``world`` (default): from a ``dmca world`` process on ``agent/<id>/sense``; one decision per sense message
  of an active robot (lockstep or realtime, as the world ticks).
* ``peers``: no world. The robot runs its own loop at ``--state-rate`` Hz: read its pose from the odometry
  source (``--odom ros2``: ``<namespace>/odom`` in, ``<namespace>/cmd_vel`` out; ``--odom sim``: its own
  simulated unicycle), publish it on ``agent/<id>/state``, build its sense from the other robots' fresh
  states within ``--sense-range`` (:mod:`dmca.agent.peers`), decide, and drive. Without a mission, without
  odometry, or at its goal it holds still (zero twist, a zero ``cmd``), but keeps publishing its state and
  answering intent queries.

``--comm broadcast`` publishes the robot's hidden state on ``agent/<id>/intent/bcast`` every tick and builds
the comm states of all candidates from what the others broadcast (waiting at most the query timeout).

Zenoh: ``--profile local | lan | secure | FILE`` (old name ``--zenoh``); ``secure`` needs ``--certs DIR``
(TLS with this robot's certificate ``<fleet>-agent-<id>``; ``tcp/`` endpoints are dialled over TLS).

SIGINT / SIGTERM stop the node cleanly (the session is always closed, so the process never hangs at exit).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dmca.agent.observation import Observation
from dmca.agent.policy import Policy, PolicyOutput
from dmca.agent.safety import SAFETY_MODES, SafetyLayer, SafetySpec, make_safety
from dmca.errors import UserError
from dmca.protocol.zenoh_config import listen_in_use

log = logging.getLogger("dmca.agent")

POLICIES = ("dmca", "orca", "bvc", "straight", "ga3c-cadrl")
SENSING = ("world", "peers")
DEFAULT_RADIUS = 0.5
MAX_TICK_RATE = 1000.0
"""Ticks per second no world sends faster than (lockstep over Zenoh runs at tens of ticks a second): a sense
whose tick is further ahead of the last one than this rate allows is a forgery or a replay and is dropped."""


@dataclass
class NodeConfig:
    id: int
    fleet: str = "demo"
    policy: str = "dmca"
    model: str = "dmca"
    comm: str = "learned"
    safety: str = "orca"
    """The safety layer under the policy (``orca``, the default on a robot) or ``none``."""
    safety_horizon_s: float = 2.0
    """The layer's horizon, s (static obstacles and moving robots alike; SafetySpec)."""
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    profile: str = "local"
    certs: str | None = None
    query_timeout_s: float = 0.05
    reply_wait_s: float | None = None
    reply_delay_s: float = 0.0
    phase_s: float = 0.0
    lease_ms: int | None = None
    seed: int = 0
    threads: int = 1
    models_dir: str | None = None
    # --sensing peers
    sensing: str = "world"
    state_rate: float = 10.0
    sense_range: float = 10.0
    stale_ms: float = 500.0
    max_neighbors: int = 10
    odom: str | None = None
    namespace: str = ""
    ros_connect: list[str] = field(default_factory=list)
    twist_frame: str = "body"
    start: tuple[float, float] = (0.0, 0.0)
    start_heading: float = 0.0
    radius: float | None = None
    record: str | None = None
    """``--record FILE``: an MCAP recording of this robot's decisions (:mod:`dmca.agent.recording`)."""


# --- policy construction ---------------------------------------------------------------------------------


def make_policy(cfg: NodeConfig) -> tuple[Policy, str]:
    """The policy and the effective comm mode (non-communicating planners always run with ``none``)."""
    name = cfg.policy
    if name == "dmca":
        from dmca.agent.links import parse_link_rule
        from dmca.agent.onnx_policy import OnnxDmcaPolicy

        try:
            rule = parse_link_rule(cfg.comm)
        except ValueError as e:
            raise UserError(str(e)) from None
        policy: Policy = OnnxDmcaPolicy(
            cfg.model, link_rule=rule, seed=cfg.seed, threads=cfg.threads, models_dir=cfg.models_dir
        )
        comm = str(rule) if policy.communicates else "none"
        return policy, comm
    seed = cfg.seed * 100_003 + cfg.id
    if name == "orca":
        from dmca.agent.orca import OrcaPolicy

        policy = OrcaPolicy()
        policy.reset(seed)
    elif name == "bvc":
        from dmca.agent.bvc import BvcPolicy

        policy = BvcPolicy()
    elif name == "straight":
        from dmca.agent.straight import StraightPolicy

        policy = StraightPolicy()
    elif name == "ga3c-cadrl":
        from dmca.agent.ga3c_cadrl import Ga3cCadrlPolicy

        policy = Ga3cCadrlPolicy(threads=cfg.threads)
    else:
        raise UserError(f"unknown policy {name!r}; choose one of: {', '.join(POLICIES)}")
    if cfg.comm not in ("none", "learned"):
        log.warning("policy %s does not communicate; ignoring --comm %s", name, cfg.comm)
    return policy, "none"


def observation_from_sense(s: Any, goal: tuple[float, float], v_pref: float, k_min: int = 0) -> Observation:
    """A one-row :class:`Observation` from a :class:`~dmca.protocol.Sense` message and the mission.

    Neighbour slots are padded to ``max(k_min, K)`` like the in-process sensing (zeros, id -1, unmasked), so
    the feature builder sees exactly what it sees in the engine.
    """
    k = s.k
    K = max(k, int(k_min))
    nb_pos = np.zeros((1, K, 2))
    nb_vel = np.zeros((1, K, 2))
    nb_radius = np.zeros((1, K))
    nb_is_agent = np.zeros((1, K), dtype=bool)
    nb_id = np.full((1, K), -1, dtype=np.int64)
    nb_mask = np.zeros((1, K), dtype=bool)
    if k:
        nb_pos[0, :k] = s.n_pos
        nb_vel[0, :k] = s.n_vel
        nb_radius[0, :k] = s.n_radius
        nb_is_agent[0, :k] = s.n_is_agent
        nb_id[0, :k] = s.n_id
        nb_mask[0, :k] = True
    return Observation(
        pos=np.array([s.pos], dtype=np.float64),
        vel=np.array([s.vel], dtype=np.float64),
        heading=np.array([s.heading], dtype=np.float64),
        radius=np.array([s.radius], dtype=np.float64),
        v_pref=np.array([v_pref], dtype=np.float64),
        goal=np.array([goal], dtype=np.float64),
        nb_pos=nb_pos,
        nb_vel=nb_vel,
        nb_radius=nb_radius,
        nb_is_agent=nb_is_agent,
        nb_id=nb_id,
        nb_mask=nb_mask,
    )


def _warm_up(policy: Policy, k_min: int, safety: SafetyLayer | None = None) -> None:
    """One decision on a made-up observation: JIT compilation and first-run costs happen before the token."""
    from dmca.protocol import Sense

    s = Sense(
        id=0,
        tick=0,
        time=0.0,
        pos=(0.0, 0.0),
        vel=(0.5, 0.0),
        heading=0.0,
        radius=0.3,
        n_id=[1, 0],
        n_kind=["agent", "obstacle"],
        n_pos=[[1.5, 0.5], [0.0, 2.0]],
        n_vel=[[-0.5, 0.0], [0.0, 0.0]],
        n_heading=[3.1, 0.0],
        n_radius=[0.3, 0.5],
    )
    obs = observation_from_sense(s, (5.0, 0.0), 1.0, k_min)
    if hasattr(policy, "select_links") and hasattr(policy, "decide") and hasattr(policy, "features"):
        from dmca.agent.intent_client import replies_array

        feat = policy.features(obs)
        asked = policy.select_links(feat)
        out = policy.decide(obs, feat, replies_array(feat.cand_ids, asked, {}), asked)
    else:
        out = policy.act(obs, None)
    if safety is not None:
        safety.apply(obs, out)
        # and the paths of an override (the ORCA hand-over, the nearest action): a command into the obstacle
        safety.apply(obs, PolicyOutput(speed=np.array([1.0]), dpsi=np.array([np.pi / 6])))


# --- the node --------------------------------------------------------------------------------------------


class AgentNode:
    """One robot: endpoint, client, decision loop. Construct, then :meth:`run` until ``stop`` is set."""

    def __init__(self, cfg: NodeConfig) -> None:
        from dmca.protocol.keys import FleetKeys, validate_id

        try:
            validate_id(cfg.id)
            self.keys = FleetKeys(cfg.fleet)
        except ValueError as e:
            raise UserError(str(e)) from None
        if not cfg.query_timeout_s > 0:
            raise UserError("--query-timeout-ms must be > 0")
        _check_sensing(cfg)
        self.conf = session_config(cfg)
        self.cfg = cfg
        self.id = int(cfg.id)
        self.policy, self.comm = make_policy(cfg)
        try:
            h = cfg.safety_horizon_s
            self.safety = make_safety(cfg.safety, SafetySpec(horizon=h, agent_horizon=h))
        except ValueError as e:
            raise UserError(str(e)) from None
        self.safety_overrides = 0
        self.safety_fallbacks = 0
        self.policy_name = cfg.policy
        self.model_name = str(getattr(self.policy, "model_name", "")) if cfg.policy == "dmca" else ""
        spec = getattr(self.policy, "spec", None)
        self.k_min = int(spec.k_obs) if spec is not None else 0
        self.two_stage = all(hasattr(self.policy, a) for a in ("features", "select_links", "decide"))
        self.broadcast = self.comm == "broadcast"
        _warm_up(self.policy, self.k_min, self.safety)
        self.policy.reset(cfg.seed if cfg.policy == "dmca" else cfg.seed * 100_003 + cfg.id)
        self._cond = threading.Condition()
        self._latest: Any = None
        self._latest_at = 0.0  # monotonic arrival time of self._latest
        self._started_at = time.monotonic()
        self.episode = 0  # the run followed: set by the missions of the latest world
        self.episodes = 0
        self._mission: Any = None
        self._peers: set[int] = set()
        self._last_tick = -1
        self.decisions = 0
        self._bcast_bytes: dict[int, int] = {}
        self.peer_table: Any = None
        self.states_sent = 0
        self.overruns = 0
        self.recorder: Any = None
        if cfg.record:
            from dmca.agent.recording import AgentRecorder

            self.recorder = AgentRecorder(cfg.record, self.id, {
                "fleet": cfg.fleet, "policy": cfg.policy, "comm": self.comm, "model": self.model_name,
                "sensing": cfg.sensing,
            })  # fmt: skip

    # -- callbacks ---------------------------------------------------------------------------------------
    def _on_mission(self, sample: Any) -> None:
        from dmca.protocol import decode_mission

        m = self.drops.decode("mission", decode_mission, sample.payload)
        if m is None:
            return
        with self._cond:
            first = self._mission is None
            self._mission = m
            new = m.episode is not None and m.episode != self.episode
            if new:
                # a world starts a run: ticks begin again at 0, whatever the last run's were
                self.episode = int(m.episode)
                self._latest = None
                self._last_tick = -1
                self._started_at = time.monotonic()
                self.episodes += 1
        if new:
            self.endpoint.new_episode(m)
            log.info("agent %d: episode %d", self.id, self.episode)
        else:
            self.endpoint.set_mission(m)
        if first:
            log.info(
                "agent %d: mission goal (%.2f, %.2f) v_pref %.2f", self.id, m.goal[0], m.goal[1], m.v_pref
            )

    def _on_sense(self, sample: Any) -> None:
        from dmca.protocol import decode_sense

        s = self.drops.decode("sense", decode_sense, sample.payload)
        if s is None:
            return
        if s.id != self.id:
            self.drops.drop("sense", f"sense for robot {s.id} on robot {self.id}'s key")
            return
        if s.episode != self.episode:
            self.drops.drop("sense", f"sense of episode {s.episode} (robot {self.id} follows {self.episode})")
            return
        with self._cond:
            last_tick, last_at = (self._latest.tick, self._latest_at) if self._latest else (0, self._started_at)
        limit = last_tick + 1 + int((time.monotonic() - last_at) * MAX_TICK_RATE)
        if s.tick > limit:
            self.drops.drop("sense", f"tick {s.tick} jumps ahead of what the world can have sent (last tick "
                                     f"{last_tick}, at most {limit} now)")
            return
        self._tick_update(s.tick, s.heading)
        with self._cond:
            if self._latest is None or s.tick > self._latest.tick:
                self._latest = s
                self._latest_at = time.monotonic()
                self._cond.notify_all()

    def _tick_update(self, tick: int, heading: float) -> None:
        """This robot's heading at ``tick`` is known: the endpoint may answer for it, broadcast it."""
        self.endpoint.update(tick, heading)
        m = self._mission
        if self.board is not None and m is not None:
            try:
                size = self.board.publish(tick, m.goal, m.v_pref, heading)
                with self._cond:
                    self._bcast_bytes[tick] = size
            except Exception as e:
                log.debug("broadcast failed: %s", e)

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        try:
            pid = self.keys.parse(sample.key_expr, kind="alive")
        except ValueError:
            return
        if pid == self.id:
            return
        with self._cond:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._peers.discard(pid)
            else:
                self._peers.add(pid)

    def stats(self) -> Any:
        from dmca.protocol import Stats

        b = self.board
        pt = self.peer_table
        with self._cond:
            peers = sorted(self._peers)
            latest = self._latest
        tick = max(latest.tick, 0) if latest is not None else 0
        sensed = sorted(int(i) for i in latest.n_id[latest.n_is_agent]) if latest is not None else []
        return Stats(
            id=self.id,
            has_mission=self._mission is not None,
            peers=peers,
            tick=tick,
            decisions=self.decisions,
            served=self.endpoint.served,
            served_bytes=self.endpoint.served_bytes,
            refused=self.endpoint.refused,
            bcast_sent=b.sent if b else 0,
            bcast_received=b.received if b else 0,
            bcast_bytes_sent=b.bytes_sent if b else 0,
            bcast_bytes_received=b.bytes_received if b else 0,
            bcast_missing=b.missing if b else 0,
            sensing=self.cfg.sensing,
            sensed=sensed,
            states_sent=self.states_sent,
            states_received=pt.received if pt else 0,
            states_expired=pt.expired if pt else 0,
            dropped=self.drops.counts,
            policy=self.policy_name,
            comm=self.comm,
            model=self.model_name,
            safety=self.cfg.safety,
            episode=self.episode,
        )

    def _on_stats(self, query: Any) -> None:
        from dmca.protocol import encode

        try:
            query.reply(self.keys.stats(self.id), encode(self.stats()))
        except Exception as e:
            log.debug("stats reply failed: %s", e)
        finally:
            try:
                query.drop()
            except Exception:
                pass

    # -- deciding ----------------------------------------------------------------------------------------
    def decide(self, s: Any) -> Any:
        """The :class:`~dmca.protocol.Cmd` for sense message ``s``."""
        from dmca.agent.intent_client import RoundLookup, replies_array
        from dmca.protocol import Cmd

        m = self._mission
        t0 = time.perf_counter()
        obs = observation_from_sense(s, m.goal, m.v_pref, self.k_min)
        sent = answered = failed = bytes_sent = bytes_received = 0
        t_q = 0.0
        out: PolicyOutput
        if self.two_stage:
            policy: Any = self.policy
            feat = policy.features(obs)
            asked = policy.select_links(feat)
            peers = [int(p) for p in feat.cand_ids[0][asked[0]]]
            t1 = time.perf_counter()
            if self.board is not None:
                got: dict[int, Any] = self.board.collect(peers, s.tick)
                with self._cond:  # this tick's own broadcast (older ones were already reported or skipped)
                    bytes_sent = sum(b for t, b in self._bcast_bytes.items() if t <= s.tick)
                    self._bcast_bytes = {t: b for t, b in self._bcast_bytes.items() if t > s.tick}
                bytes_received = self.board.take_bytes_received()
            elif peers:
                r = self.client.query(peers, s.tick)
                got = r.replies
                sent, answered, failed = r.sent, r.answered, r.failed
                bytes_sent, bytes_received = r.bytes_sent, r.bytes_received
            else:
                got = {}
            t2 = time.perf_counter()
            t_q = t2 - t1
            out = policy.decide(obs, feat, replies_array(feat.cand_ids, asked, got), asked)
        elif self.policy.communicates:
            lookup = RoundLookup(self.client, s.tick)
            out = self.policy.act(obs, lookup)
            for r in lookup.rounds:
                sent += r.sent
                answered += r.answered
                failed += r.failed
                bytes_sent += r.bytes_sent
                bytes_received += r.bytes_received
                t_q += r.wait_ms / 1e3
        else:
            out = self.policy.act(obs, None)
        overridden = fallback = False
        if self.safety is not None:
            out = self.safety.apply(obs, out)
            overridden = bool(out.overridden[0])  # type: ignore[index]
            fallback = bool(out.fallback[0])  # type: ignore[index]
            self.safety_overrides += overridden
            self.safety_fallbacks += fallback
        t3 = time.perf_counter()
        links: list[int] = []
        if out.links is not None and out.link_ids is not None:
            links = [int(p) for p in np.asarray(out.link_ids)[0][np.asarray(out.links)[0]] if p >= 0]
        action = int(out.action[0]) if out.action is not None else -1
        return Cmd(
            id=self.id,
            tick=s.tick,
            action=action,
            speed=max(float(out.speed[0]), 0.0),
            dpsi=float(out.dpsi[0]),
            links=links,
            queries_sent=sent,
            replies_received=answered,
            queries_failed=failed,
            bytes_sent=bytes_sent,
            bytes_received=bytes_received,
            compute_ms=max((t3 - t0 - t_q) * 1e3, 0.0),
            decision_ms=(t3 - t0) * 1e3,
            safety_override=overridden,
            safety_fallback=fallback,
            episode=s.episode,
        )

    # -- main loop ---------------------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> int:
        import zenoh

        from dmca.agent.goal_endpoint import GoalEndpoint
        from dmca.agent.intent_client import BroadcastBoard, IntentClient
        from dmca.protocol import DropCounter
        from dmca.protocol.messages import MSGPACK_ENCODING

        cfg = self.cfg
        self.drops = DropCounter(logger=log, node=f"agent {self.id}")
        try:
            session = zenoh.open(self.conf)
        except Exception as e:  # zenoh.ZError: no router answered, TLS refused, address in use, ...
            if self.recorder is not None:
                self.recorder.close()
            taken = listen_in_use(e)
            if taken is not None:  # bad configuration: systemd must not retry it
                _say_error(f"error: --listen {taken}: the port is in use by another process; choose a free one")
                return 2
            _say_error(f"cannot open the zenoh session: {_first_line(e)}")
            return 1
        entities: list[Any] = []
        self.board = None
        self.endpoint = None  # type: ignore[assignment]
        self.odom: Any = None
        ros_session: Any = None
        token = None
        try:
            wait = cfg.reply_wait_s if cfg.reply_wait_s is not None else cfg.query_timeout_s
            self.endpoint = GoalEndpoint(
                session, self.keys, self.id, wait_s=wait, reply_delay_s=cfg.reply_delay_s, drops=self.drops
            )
            self.client = IntentClient(session, self.keys, self.id, cfg.query_timeout_s, self.drops)
            if self.broadcast:
                self.board = BroadcastBoard(session, self.keys, self.id, cfg.query_timeout_s, self.drops)
            cmd_pub = session.declare_publisher(
                self.keys.cmd(self.id), encoding=zenoh.Encoding(MSGPACK_ENCODING)
            )
            entities += [
                cmd_pub,
                session.declare_subscriber(self.keys.mission(self.id), self._on_mission),
                session.declare_queryable(self.keys.stats(self.id), self._on_stats),
                session.liveliness().declare_subscriber(self.keys.all_alive, self._on_alive, history=True),
            ]
            peers = cfg.sensing == "peers"
            if peers:
                from dmca.agent.peers import PeerTable

                self.peer_table = PeerTable(self.keys, self.id, cfg.stale_ms / 1e3, self.drops)
                state_pub = session.declare_publisher(
                    self.keys.state(self.id), encoding=zenoh.Encoding(MSGPACK_ENCODING)
                )
                entities += [
                    state_pub,
                    session.declare_subscriber(self.keys.all_state, self.peer_table.on_sample),
                ]
                if cfg.odom == "ros2" and cfg.ros_connect:
                    ros_session = self._open_ros_session()
                    if ros_session is None:
                        return 1
                self.odom = make_odometry(cfg, ros_session or session)
            else:
                entities.append(session.declare_subscriber(self.keys.sense(self.id), self._on_sense))
            token = session.liveliness().declare_token(self.keys.alive(self.id))
            log.info(
                "agent %d up: policy %s comm %s safety %s sensing %s%s (fleet %s)", self.id, self.policy_name,
                self.comm, cfg.safety, cfg.sensing, f" odom {cfg.odom}" if peers else "", cfg.fleet,
            )  # fmt: skip
            if peers:
                self._loop_peers(stop, cmd_pub, state_pub)
            else:
                self._loop_world(stop, cmd_pub)
            return 0
        finally:
            if self.odom is not None:
                try:
                    self.odom.close()
                except Exception as e:
                    log.debug("odometry close failed: %s", e)
            if ros_session is not None:
                ros_session.close()
            if token is not None:
                try:
                    token.undeclare()
                except Exception:
                    pass
            if self.endpoint is not None:
                self.endpoint.close()
            if self.board is not None:
                self.board.close()
            for ent in entities:
                try:
                    ent.undeclare()
                except Exception:
                    pass
            session.close()
            if self.recorder is not None:
                self.recorder.close()
            if self.drops.total:
                log.info("agent %d dropped bad messages: %s", self.id, self.drops.counts)

    def _open_ros_session(self) -> Any:
        """A second, local session to the robot's zenoh-bridge-ros2dds (``--ros-connect``), or None."""
        import zenoh

        from dmca.protocol.zenoh_config import local_config

        try:
            return zenoh.open(local_config(listen=[], connect=self.cfg.ros_connect))
        except Exception as e:
            eps = ", ".join(self.cfg.ros_connect)
            _say_error(f"cannot open the ROS 2 bridge session ({eps}): {_first_line(e)}")
            return None

    def _loop_world(self, stop: threading.Event, cmd_pub: Any) -> None:
        """``--sensing world``: one decision per sense message of an active robot with a mission."""
        from dmca.protocol import encode

        while not stop.is_set():
            with self._cond:
                if self._latest is None or self._latest.tick <= self._last_tick:
                    self._cond.wait(0.1)
                    continue
                s, arrived = self._latest, self._latest_at
            if self.cfg.phase_s > 0.0:
                # A fleet whose senses arrive together would otherwise decide all at once and queue for the
                # CPU and for each other's endpoints; this robot starts its decision at its own phase.
                if stop.wait(max(arrived + self.cfg.phase_s - time.monotonic(), 0.0)):
                    break
                with self._cond:
                    s = self._latest  # a newer tick may have come while waiting: decide on the newest
            with self._cond:
                if s is None or s.episode != self.episode:
                    continue  # a new episode began meanwhile: its own senses come next
                self._last_tick = s.tick
            if not s.active or self._mission is None:
                continue
            cmd = self.decide(s)
            self.decisions += 1
            cmd_pub.put(encode(cmd))
            if self.recorder is not None:
                self.recorder.decision(s, cmd, self._mission)

    def own_radius(self) -> float:
        """``--radius`` if given, else the mission's, else 0.5 m."""
        if self.cfg.radius is not None:
            return float(self.cfg.radius)
        m = self._mission
        return float(m.radius) if m is not None else DEFAULT_RADIUS

    def _loop_peers(self, stop: threading.Event, cmd_pub: Any, state_pub: Any) -> None:
        """``--sensing peers``: at every wall-clock tick, odometry -> state -> sense -> decision -> drive."""
        from dmca.protocol import Cmd, State, encode
        from dmca.sim_world.dynamics import GOAL_TOLERANCE

        cfg = self.cfg
        period = 1.0 / cfg.state_rate
        odom = self.odom
        k = math.floor(time.time() / period) + 1
        arrived_for: Any = None
        no_odom_logged = False
        while not stop.is_set():
            delay = k * period - time.time()
            if delay > 0 and stop.wait(delay):
                break
            now = time.time()
            late = math.floor(now / period)
            if late > k:  # the loop fell behind: skip the ticks that went by
                self.overruns += late - k
                k = late
            tick = k
            k += 1
            pose = odom.read()
            if pose is None:
                if not no_odom_logged:
                    log.warning("agent %d: no odometry (from %s): holding still", self.id, odom.name)
                    no_odom_logged = True
                odom.hold()
                cmd_pub.put(encode(Cmd(id=self.id, tick=tick, action=-1, speed=0.0, dpsi=0.0)))
                continue
            if no_odom_logged:
                log.info("agent %d: odometry is back", self.id)
                no_odom_logged = False
            radius = self.own_radius()
            state_pub.put(
                encode(
                    State(id=self.id, tick=tick, time=now, pos=pose.pos, vel=pose.vel, heading=pose.heading,
                          radius=radius)
                )
            )  # fmt: skip
            self.states_sent += 1
            self._tick_update(tick, pose.heading)
            s = self.peer_table.sense(tick, now, pose, radius, cfg.sense_range, cfg.max_neighbors)
            with self._cond:
                self._latest = s
            m = self._mission
            if m is not None and m is not arrived_for:
                if math.hypot(pose.pos[0] - m.goal[0], pose.pos[1] - m.goal[1]) <= GOAL_TOLERANCE:
                    arrived_for = m
                    log.info("agent %d: reached goal (%.2f, %.2f)", self.id, m.goal[0], m.goal[1])
            if m is None or m is arrived_for:
                odom.hold()
                cmd_pub.put(encode(Cmd(id=self.id, tick=tick, action=-1, speed=0.0, dpsi=0.0)))
                continue
            cmd = self.decide(s)
            self.decisions += 1
            odom.command(min(cmd.speed, float(m.v_pref)), cmd.dpsi, period)
            cmd_pub.put(encode(cmd))
            if self.recorder is not None:
                self.recorder.decision(s, cmd, m)


def make_odometry(cfg: NodeConfig, session: Any) -> Any:
    """The odometry source of ``--sensing peers`` (:mod:`dmca.agent.peers`)."""
    from dmca.agent.peers import Ros2Odometry, SimOdometry

    if cfg.odom == "sim":
        return SimOdometry(cfg.start, cfg.start_heading)
    try:
        return Ros2Odometry(session, cfg.namespace, twist_frame=cfg.twist_frame, stale_s=cfg.stale_ms / 1e3)
    except ValueError as e:
        raise UserError(f"--namespace {cfg.namespace!r}: {e}") from None


def session_config(cfg: NodeConfig) -> Any:
    """The robot's ``zenoh.Config`` from ``--profile`` / ``--certs`` / endpoints; bad input -> UserError."""
    from dmca.protocol.zenoh_config import node_config

    try:
        return node_config(
            cfg.profile, fleet=cfg.fleet, role="agent", member_id=cfg.id, certs_dir=cfg.certs,
            listen=cfg.listen, connect=cfg.connect, lease_ms=cfg.lease_ms,
        )  # fmt: skip
    except ValueError as e:
        raise UserError(str(e)) from None


def _check_sensing(cfg: NodeConfig) -> None:
    """One-line errors for options that do not fit ``--sensing``."""
    if cfg.sensing not in SENSING:
        raise UserError(f"--sensing must be one of {', '.join(SENSING)}, got {cfg.sensing!r}")
    if cfg.sensing == "world":
        return
    from dmca.agent.peers import ODOM_SOURCES
    from dmca.deploy.ros2 import TWIST_FRAMES

    if cfg.odom not in ODOM_SOURCES:
        raise UserError("--sensing peers needs --odom ros2 (a ROS 2 robot) or --odom sim (a simulated one)")
    checks = [
        (0 < cfg.state_rate <= 100, "--state-rate must be in (0, 100] Hz"),
        (0 < cfg.sense_range <= 1e3, "--sense-range must be in (0, 1000] m"),
        (cfg.stale_ms > 0, "--stale-ms must be > 0"),
        (cfg.max_neighbors >= 1, "--max-neighbors must be >= 1"),
        (cfg.radius is None or 0 < cfg.radius <= 10, "--radius must be in (0, 10] m"),
        (cfg.twist_frame in TWIST_FRAMES, f"--twist-frame must be one of {', '.join(TWIST_FRAMES)}"),
        (all(math.isfinite(v) for v in (*cfg.start, cfg.start_heading)), "--start / --start-heading: finite"),
    ]
    for ok, text in checks:
        if not ok:
            raise UserError(text)
    if cfg.odom == "ros2" and cfg.profile == "secure" and not cfg.ros_connect:
        raise UserError(
            "--odom ros2 under --profile secure needs --ros-connect EP (the robot's zenoh-bridge-ros2dds): "
            "the router's ACL admits only dmca/<fleet>/** keys, not ROS topics"
        )


def _first_line(e: BaseException) -> str:
    return (str(e).splitlines() or [type(e).__name__])[0][:300]


def _say_error(text: str) -> None:
    try:
        print(f"dmca agent: {text}", file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


# --- CLI -------------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--id", type=int, required=True, help="robot id (its index in the scenario)")
    p.add_argument("--fleet", default="demo", help="fleet name (key prefix dmca/<fleet>), default demo")
    p.add_argument("--policy", default="dmca", choices=POLICIES, help="navigation policy (default dmca)")
    p.add_argument("--model", default="dmca", help="model name in models/ or a card/graph path (policy dmca)")
    p.add_argument(
        "--safety", default="orca", choices=SAFETY_MODES,
        help="safety layer under the policy: orca (default: an unsafe command is replaced, ORCA as the last "
        "resort; dmca/agent/safety.py) or none (the policy's command as it is)",
    )  # fmt: skip
    p.add_argument(
        "--safety-horizon", type=float, default=2.0, metavar="S",
        help="how far ahead the safety layer checks a command, s in (0, 10] (default 2; a policy that keeps "
        "its own distances well, like ga3c-cadrl, is overridden less at 1)",
    )  # fmt: skip
    p.add_argument(
        "--comm",
        default="learned",
        help="link rule: learned | none | broadcast | distance:D (default learned)",
    )
    p.add_argument(
        "--connect", action="append", default=[], metavar="EP", help="zenoh endpoint to connect to"
    )
    p.add_argument("--listen", action="append", default=[], metavar="EP", help="zenoh endpoint to listen on")
    p.add_argument(
        "--profile", "--zenoh", dest="profile", default="local", metavar="PROFILE",
        help="zenoh profile: local (default) | lan | secure, or a json5 config file (--zenoh: old name)",
    )  # fmt: skip
    p.add_argument("--certs", default=None, metavar="DIR", help="certificates folder (--profile secure)")
    p.add_argument("--query-timeout-ms", type=float, default=50.0, help="intent query timeout (default 50)")
    p.add_argument(
        "--reply-wait-ms",
        type=float,
        default=None,
        help="how long the endpoint waits for the tick asked for (default: the query timeout)",
    )
    p.add_argument("--lease-ms", type=int, default=None, help="zenoh lease (how soon a silent peer is gone)")
    p.add_argument("--seed", type=int, default=0, help="policy seed (stochastic policies, ORCA perturbation)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    p.add_argument("--models-dir", default=None, help="folder of model cards (default: the repo's models/)")
    p.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    p.add_argument("--record", default=None, metavar="FILE", help="record this robot's decisions to FILE (MCAP)")
    p.add_argument(
        "--phase-ms", type=float, default=0.0, metavar="MS",
        help="--sensing world: start each decision MS after the tick's sense arrives (staggers a fleet; 0)",
    )  # fmt: skip
    p.add_argument("--debug-reply-delay-ms", type=float, default=0.0, help=argparse.SUPPRESS)
    g = p.add_argument_group("robot-side sensing (--sensing peers: no world process)")
    g.add_argument(
        "--sensing", choices=SENSING, default="world",
        help="world (default): sense from a dmca world; peers: publish own state, sense the other robots'",
    )  # fmt: skip
    g.add_argument("--state-rate", type=float, default=None, metavar="HZ", help="decision/state rate (10)")
    g.add_argument("--sense-range", type=float, default=None, metavar="M", help="sensing range, m (10)")
    g.add_argument("--stale-ms", type=float, default=None, metavar="MS", help="peer states expire, ms (500)")
    g.add_argument("--max-neighbors", type=int, default=None, metavar="K", help="neighbours sensed (10)")
    g.add_argument("--odom", choices=("ros2", "sim"), default=None, help="own pose: ros2 odometry or sim")
    g.add_argument("--namespace", default=None, metavar="NS", help="ros2: topics <NS>/odom, <NS>/cmd_vel")
    g.add_argument(
        "--ros-connect", action="append", default=[], metavar="EP",
        help="ros2: endpoint of the robot's zenoh-bridge-ros2dds (a second, local session; default: the "
        "fleet session carries the ROS topics)",
    )  # fmt: skip
    g.add_argument("--twist-frame", default=None, choices=("body", "world"), help="ros2: odom twist frame")
    g.add_argument("--start", default=None, metavar="X,Y", help="sim: start position, m (0,0; --start=-1,2)")
    g.add_argument("--start-heading", type=float, default=None, metavar="RAD", help="sim: start heading (0)")
    g.add_argument(
        "--radius", type=float, default=None, metavar="M",
        help="robot radius published in its state (default: the mission's, 0.5 before one)",
    )  # fmt: skip


_PEER_ONLY = {
    "state_rate": "--state-rate", "sense_range": "--sense-range", "stale_ms": "--stale-ms",
    "max_neighbors": "--max-neighbors", "odom": "--odom", "namespace": "--namespace",
    "ros_connect": "--ros-connect", "twist_frame": "--twist-frame", "start": "--start",
    "start_heading": "--start-heading", "radius": "--radius",
}  # fmt: skip
_ROS_ONLY = ("namespace", "ros_connect", "twist_frame")
_SIM_ONLY = ("start", "start_heading")


def _parse_xy(text: str, flag: str) -> tuple[float, float]:
    parts = str(text).split(",")
    try:
        x, y = (float(p) for p in parts)
    except ValueError:
        raise UserError(f"invalid {flag} {text!r}: expected X,Y in metres, e.g. {flag} 1.5,-2") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise UserError(f"invalid {flag} {text!r}: coordinates must be finite")
    return x, y


def config_from_args(args: argparse.Namespace) -> NodeConfig:
    if not 0.0 <= args.phase_ms < 10_000.0:
        raise UserError(f"--phase-ms must be in [0, 10000), got {args.phase_ms:g}")
    given = [k for k in _PEER_ONLY if getattr(args, k, None) not in (None, [])]
    if args.sensing != "world" and args.phase_ms > 0.0:
        raise UserError("--phase-ms is for --sensing world (peers mode decides on its own clock)")
    if args.sensing == "world" and given:
        raise UserError(f"{_PEER_ONLY[given[0]]} is for --sensing peers")
    for k in given:
        if (k in _ROS_ONLY and args.odom != "ros2") or (k in _SIM_ONLY and args.odom != "sim"):
            raise UserError(f"{_PEER_ONLY[k]} is for --odom {'ros2' if k in _ROS_ONLY else 'sim'}")

    def opt(name: str, default: Any) -> Any:
        v = getattr(args, name, None)
        return default if v is None else v

    return NodeConfig(
        id=args.id,
        fleet=args.fleet,
        policy=args.policy,
        model=args.model,
        comm=args.comm,
        safety=args.safety,
        safety_horizon_s=args.safety_horizon,
        connect=list(args.connect),
        listen=list(args.listen),
        profile=args.profile,
        certs=args.certs,
        query_timeout_s=args.query_timeout_ms / 1e3,
        reply_wait_s=None if args.reply_wait_ms is None else args.reply_wait_ms / 1e3,
        reply_delay_s=max(args.debug_reply_delay_ms, 0.0) / 1e3,
        phase_s=args.phase_ms / 1e3,
        lease_ms=args.lease_ms,
        seed=args.seed,
        threads=args.threads,
        models_dir=args.models_dir,
        sensing=args.sensing,
        state_rate=float(opt("state_rate", 10.0)),
        sense_range=float(opt("sense_range", 10.0)),
        stale_ms=float(opt("stale_ms", 500.0)),
        max_neighbors=int(opt("max_neighbors", 10)),
        odom=args.odom,
        namespace=opt("namespace", ""),
        ros_connect=list(args.ros_connect),
        twist_frame=opt("twist_frame", "body"),
        start=_parse_xy(args.start, "--start") if args.start is not None else (0.0, 0.0),
        start_heading=float(opt("start_heading", 0.0)),
        radius=args.radius,
        record=args.record,
    )


def install_stop_handlers(stop: threading.Event) -> None:
    def _handler(signum: int, frame: Any) -> None:
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _handler)


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    # The endpoint answers from Zenoh callback threads while the main thread decides: a short GIL switch
    # interval keeps a query from waiting up to 5 ms (the default) for the busy main thread.
    sys.setswitchinterval(float(os.environ.get("DMCA_SWITCH_INTERVAL", "0.001")))
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
        stream=sys.stderr,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    stop = threading.Event()
    install_stop_handlers(stop)
    node = AgentNode(config_from_args(args))
    return node.run(stop)


__all__ = [
    "AgentNode",
    "NodeConfig",
    "SENSING",
    "add_arguments",
    "config_from_args",
    "make_odometry",
    "make_policy",
    "observation_from_sense",
    "run",
    "session_config",
]
