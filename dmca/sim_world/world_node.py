"""``dmca world``: the world process of a distributed fleet (DESIGN §7).

Physics, sensing, collisions and metrics are the in-process :class:`~dmca.sim_world.engine.BatchedEngine`
(one episode, B = 1): this process only moves its inputs and outputs over Zenoh.

1. Wait until every robot's liveliness token ``alive/<id>`` is up, send each its ``mission``, and wait until
   every robot reports (``stats``) that it has the mission and sees every other robot (so the peer mesh is
   complete before tick 0: queries in tick 0 reach their peers).
2. Tick. Lockstep: publish ``sense`` for tick k to every live robot, wait for the ``cmd`` of tick k of every
   live active robot up to ``--deadline-ms``, integrate (a robot whose command missed the deadline stands
   still this tick; counted). Realtime: tick at ``--rate`` Hz and use each robot's latest command (a robot
   whose command for this tick has not arrived is counted as a deadline miss and keeps its last command, for
   at most ``--cmd-timeout-ticks`` ticks: a robot whose commands stopped is stopped, counted as a watchdog stop).
3. A robot whose token vanishes stands still, is still sensed by the others (as a robot that no longer
   answers) and, unless its token is back within ``--lost-grace-s`` (then it gets its mission again and
   goes on; counted as a reconnect), is recorded ``lost`` from the tick it vanished. Lockstep holds the tick
   during the grace.
4. At the end: query every robot's ``stats`` (served counts), cross-check the accounting, write
   ``summary.json``, ``comm_cost.md``, ``trajectories.npz`` and, if matplotlib is importable, plots.

Unless ``--no-record``, the run is recorded to ``OUT/run.mcap`` (:mod:`dmca.sim_world.recording`; every
command, state, link, query count and event the world sees); ``dmca replay`` rebuilds ``summary.json`` from
it. ``--view`` serves the same messages live to Foxglove (:mod:`dmca.sim_world.live_view`).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import secrets
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from dmca.errors import UserError

log = logging.getLogger("dmca.world")

RECORD_LINKS = 8
"""Link slots kept per robot and tick in the trajectory record."""


def load_scenario_arg(name_or_file: str, n: int | None, radius: float | None, trial: int) -> Any:
    """A built-in scenario by name, or a scenario JSON file (its own agent count must match ``n``)."""
    p = Path(name_or_file)
    if name_or_file.endswith(".json") or p.is_file():
        from dmca.sim_world.scenario_io import load_scenario

        s = load_scenario(p)
        if n is not None and s.n_agents != n:
            raise UserError(f"scenario file {p} has {s.n_agents} agents, --agents says {n}")
        return s
    from dmca.sim_world.scenarios import build

    return build(name_or_file, n=n, radius=radius, trial=trial)


class WorldNode:
    """The world of one distributed episode."""

    def __init__(self, args: argparse.Namespace) -> None:
        from dmca.protocol.keys import FleetKeys
        from dmca.sim_world.accounting import Accounting
        from dmca.sim_world.engine import BatchedEngine
        from dmca.sim_world.sensing import SensingSpec

        self.args = args
        try:
            self.keys = FleetKeys(args.fleet)
        except ValueError as e:
            raise UserError(str(e)) from None
        if args.mode not in ("lockstep", "realtime"):
            raise UserError(f"--mode must be lockstep or realtime, got {args.mode!r}")
        if not args.rate > 0:
            raise UserError("--rate must be > 0")
        if args.max_steps is not None and args.max_steps < 1:
            raise UserError(f"--max-steps must be >= 1, got {args.max_steps}")
        if args.mode == "lockstep" and not args.deadline_ms > 0:
            raise UserError(f"--deadline-ms must be > 0 ms, got {args.deadline_ms:g}")
        if not (math.isfinite(getattr(args, "lost_grace_s", 2.0)) and getattr(args, "lost_grace_s", 2.0) >= 0):
            raise UserError(f"--lost-grace-s must be >= 0 s, got {args.lost_grace_s:g}")
        if getattr(args, "episode", None) is not None and not 0 <= args.episode < 2**53:
            raise UserError(f"--episode must be in [0, 2^53), got {args.episode}")
        if getattr(args, "cmd_timeout_ticks", 2) < 1:
            raise UserError(f"--cmd-timeout-ticks must be >= 1, got {args.cmd_timeout_ticks}")
        self.scenario = load_scenario_arg(args.scenario, args.agents, args.radius, args.trial)
        if args.max_steps is not None:
            self.scenario.max_steps = int(args.max_steps)
        self.n = self.scenario.n_agents
        self.engine = BatchedEngine(
            [self.scenario], SensingSpec(radius=args.sense_radius, max_neighbors=args.max_neighbors)
        )
        self.acc = Accounting(self.n)
        self.conf = session_config(args)
        self.out_dir = Path(args.out)
        self._cond = threading.Condition()
        self._cmds: dict[int, dict[int, Any]] = {}
        self._latest_cmd: dict[int, Any] = {}
        self.alive = np.zeros(self.n, dtype=bool)
        self.ever_alive = np.zeros(self.n, dtype=bool)
        self.lost = np.zeros(self.n, dtype=bool)
        self.lost_step = np.full(self.n, -1, dtype=np.int64)
        # A robot whose liveliness token vanished is out of touch for up to --lost-grace-s (a router restart,
        # a reconnecting link, a restarted process) before it is declared lost.
        self.gone_since = np.full(self.n, np.nan)
        self.gone_tick = np.full(self.n, -1, dtype=np.int64)
        self.reconnects = np.zeros(self.n, dtype=np.int64)
        self.lost_grace_s = float(getattr(args, "lost_grace_s", 2.0))
        self.started = False
        self.stop = threading.Event()
        # Set by SIGINT/SIGTERM: a run whose agents die of the same signal still reports itself interrupted.
        self.signalled = False
        self.tick = 0
        self.misses: list[np.ndarray] = []
        self.late_cmds = 0
        self.world_overruns = 0
        self.watchdog_stops = np.zeros(self.n, dtype=np.int64)
        self.cmd_timeout_ticks = int(getattr(args, "cmd_timeout_ticks", 2))
        given = getattr(args, "episode", None)
        # A fresh id per run: agents that still follow an earlier run (or a replayed message of one) are told
        # apart from this one, whatever their ticks say.
        self.episode = int(given) if given is not None else secrets.randbits(48)
        self._sense_sent_at: dict[int, float] = {}  # tick -> monotonic time its senses went out
        self.cmd_age_ms: list[float] = []  # sense sent -> command received, commands of the current tick
        self._stats_lock = threading.Lock()
        self.recorder: Any = None  # a WorldRecorder, from run()
        self._frozen = False  # set when the summary is taken: later commands count nowhere

    # -- callbacks ---------------------------------------------------------------------------------------
    def _on_cmd(self, sample: Any) -> None:
        from dmca.protocol import decode_cmd

        cmd = self.drops.decode("cmd", decode_cmd, sample.payload)
        if cmd is None:
            return
        try:
            kid = self.keys.parse(sample.key_expr, kind="cmd")
        except ValueError as e:
            self.drops.drop("cmd", e)
            return
        if kid != cmd.id or not 0 <= cmd.id < self.n:
            self.drops.drop("cmd", f"cmd of robot {cmd.id} on the key of robot {kid} (fleet of {self.n})")
            return
        if cmd.episode != self.episode:
            self.drops.drop("cmd", f"cmd of episode {cmd.episode} (this run is episode {self.episode})")
            return
        with self._cond:
            if self._frozen:
                return
            if cmd.tick > self.tick:
                self.drops.drop("cmd", f"cmd for future tick {cmd.tick} (world at {self.tick})")
                return
            if not self.acc.add_cmd(cmd):
                return  # a duplicate
            age: float | None = None
            if cmd.tick < self.tick:
                self.late_cmds += 1
            elif cmd.tick in self._sense_sent_at:
                age = (time.monotonic() - self._sense_sent_at[cmd.tick]) * 1e3
                self.cmd_age_ms.append(age)
            if self.recorder is not None:
                self.recorder.cmd(cmd, self.tick, cmd.tick < self.tick, age)
            self._cmds.setdefault(cmd.tick, {})[cmd.id] = cmd
            prev = self._latest_cmd.get(cmd.id)
            if prev is None or cmd.tick >= prev.tick:
                self._latest_cmd[cmd.id] = cmd
            self._cond.notify_all()

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        try:
            rid = self.keys.parse(sample.key_expr, kind="alive")
        except ValueError:
            return
        if not 0 <= rid < self.n:
            return
        resend = False
        with self._cond:
            if sample.kind == zenoh.SampleKind.DELETE:
                if self.alive[rid]:
                    self.alive[rid] = False
                    if self.started and not self.lost[rid]:
                        self.gone_since[rid] = time.monotonic()
                        self.gone_tick[rid] = self.tick
                        if self.recorder is not None:
                            self.recorder.event("out_of_touch", rid, self.tick, f"robot {rid} out of touch at tick "
                                                f"{self.tick}")  # fmt: skip
                        _say(f"[world] robot {rid} out of touch at tick {self.tick} (lost if not back within "
                             f"{self.lost_grace_s:g} s)", flush=True)
            elif not self.lost[rid]:
                if self.started and not np.isnan(self.gone_since[rid]):
                    self.gone_since[rid] = np.nan
                    self.reconnects[rid] += 1
                    if self.recorder is not None:
                        self.recorder.event("reconnect", rid, self.tick, f"robot {rid} back at tick {self.tick}")
                    resend = True
                    _say(f"[world] robot {rid} back at tick {self.tick}", flush=True)
                self.alive[rid] = True
                self.ever_alive[rid] = True
            self._cond.notify_all()
        if resend:  # a restarted robot process has no mission yet
            try:
                from dmca.protocol import encode

                self.pubs_mission[rid].put(encode(self._mission(rid)))
            except Exception as e:
                log.debug("mission resend failed: %s", e)

    def _expire_gone(self) -> None:
        """Declare lost the robots out of touch for longer than the grace period."""
        now = time.monotonic()
        with self._cond:
            for rid in np.flatnonzero(~np.isnan(self.gone_since)):
                if now - self.gone_since[rid] >= self.lost_grace_s and not self.lost[rid]:
                    self.lost[rid] = True
                    self.lost_step[rid] = self.gone_tick[rid]
                    if self.recorder is not None:
                        self.recorder.lost(int(rid), int(self.gone_tick[rid]))
                    self.gone_since[rid] = np.nan
                    _say(f"[world] robot {rid} lost at tick {self.gone_tick[rid]}", flush=True)

    def _wait_for_gone(self) -> None:
        """Lockstep: hold the tick while a robot is out of touch (it is back, or lost, within the grace)."""
        while not self.stop.is_set():
            self._expire_gone()
            with self._cond:
                waiting = ~np.isnan(self.gone_since)
                if not waiting.any():
                    return
                self._cond.wait(0.05)

    # -- stats -------------------------------------------------------------------------------------------
    def query_stats(self, ids: list[int], timeout_s: float = 1.0) -> dict[int, Any]:
        """Concurrent gets on the robots' stats queryables."""
        from dmca.protocol import decode_stats

        handlers = []
        for i in ids:
            try:
                handlers.append((i, self.session.get(self.keys.stats(i), timeout=timeout_s)))
            except Exception as e:
                log.debug("stats get failed: %s", e)
        out: dict[int, Any] = {}
        for i, h in handlers:
            try:
                for reply in h:
                    if reply.ok is None:
                        continue
                    st = self.drops.decode("stats", decode_stats, reply.ok.payload)
                    if st is not None and st.id == i:
                        out[i] = st
                        break
            except Exception as e:
                log.debug("stats collect failed: %s", e)
        with self._stats_lock:
            for st in out.values():
                if self._frozen:
                    break
                self.acc.set_stats(st)
                if self.recorder is not None:
                    self.recorder.stats(st, self.tick)
        return out

    def _stats_poller(self) -> None:
        while not self.stop.wait(1.0):
            if not self.started:
                continue
            ids = [int(i) for i in np.flatnonzero(self.alive)]
            if ids:
                self.query_stats(ids, timeout_s=0.5)

    # -- startup -----------------------------------------------------------------------------------------
    def _mission(self, i: int) -> Any:
        from dmca.protocol import Mission

        s = self.scenario
        return Mission(
            goal=s.goals[i],
            v_pref=float(s.v_pref[i]),
            radius=float(s.radii[i]),
            heading=float(s.headings[i]),
            scenario_id=str(s.name)[:200],
            episode=self.episode,
        )

    def wait_ready(self) -> None:
        from dmca.protocol import encode

        deadline = time.monotonic() + self.args.startup_timeout
        everyone = set(range(self.n))
        last_note = 0.0
        _say(f"[world] waiting for {self.n} robots (fleet {self.args.fleet})", flush=True)
        while True:
            if self.stop.is_set():
                raise KeyboardInterrupt
            now = time.monotonic()
            with self._cond:
                alive = {int(i) for i in np.flatnonzero(self.alive)}
            missing = everyone - alive
            ready: set[int] = set()
            if not missing:
                stats = self.query_stats(sorted(everyone), timeout_s=0.5)
                for i in everyone:
                    st = stats.get(i)
                    if st is None or not st.has_mission or st.episode != self.episode:
                        self.pubs_mission[i].put(encode(self._mission(i)))
                    elif everyone - {i} <= set(st.peers):
                        ready.add(i)
                if ready == everyone:
                    return
            if now > deadline:
                if missing:
                    raise UserError(
                        f"robots {sorted(missing)} did not come up within {self.args.startup_timeout:g} s"
                        f" (are `dmca agent` processes running for fleet {self.args.fleet!r}?)"
                    )
                raise UserError(
                    f"robots {sorted(everyone - ready)} not ready within "
                    f"{self.args.startup_timeout:g} s (mission not received or peers not all seen)"
                )
            if now - last_note > 5.0 and now > deadline - self.args.startup_timeout + 5.0:
                _say(f"[world] still waiting: {len(alive)}/{self.n} up, {len(ready)} ready", flush=True)
                last_note = now
            time.sleep(0.05)

    # -- ticking -----------------------------------------------------------------------------------------
    def _publish_senses(self) -> None:
        from dmca.protocol import Sense, encode

        e = self.engine
        obs = e.observation
        active = e.active_agents()[0]
        t = e.t
        heading = e.heading[0]
        for i in range(self.n):
            if not self.alive[i]:
                continue
            m = obs.nb_mask[i]
            ids = obs.nb_id[i][m]
            is_agent = obs.nb_is_agent[i][m]
            n_heading = np.where(is_agent, heading[np.where(is_agent, ids, 0)], 0.0)
            msg = Sense(
                id=i,
                tick=int(t),
                time=float(t) * self.dt,
                pos=obs.pos[i],
                vel=obs.vel[i],
                heading=float(obs.heading[i]),
                radius=float(obs.radius[i]),
                n_id=ids,
                n_kind=["agent" if a else "obstacle" for a in is_agent],
                n_pos=obs.nb_pos[i][m],
                n_vel=obs.nb_vel[i][m],
                n_heading=n_heading,
                n_radius=obs.nb_radius[i][m],
                active=bool(active[i]),
                episode=self.episode,
            )
            self.pubs_sense[i].put(encode(msg))

    def _deciding(self) -> np.ndarray:
        with self._cond:
            return self.engine.active_agents()[0] & self.alive & ~self.lost

    def _collect_lockstep(self, k: int, deciding: np.ndarray) -> dict[int, Any]:
        deadline = time.monotonic() + self.args.deadline_ms / 1e3
        with self._cond:
            while True:
                got = self._cmds.get(k, {})
                need = [i for i in np.flatnonzero(deciding) if self.alive[i] and i not in got]
                if not need or self.stop.is_set():
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, 0.1))
            return dict(self._cmds.get(k, {}))

    def _collect_realtime(
        self, k: int, deciding: np.ndarray, until: float
    ) -> tuple[dict[int, Any], set[int]]:
        while not self.stop.is_set():
            left = until - time.monotonic()
            if left <= 0:
                break
            time.sleep(min(left, 0.05))
        with self._cond:
            fresh = dict(self._cmds.get(k, {}))
            use = {}
            for i in np.flatnonzero(deciding):
                c = fresh.get(int(i)) or self._latest_cmd.get(int(i))
                if c is None:
                    continue
                if k - c.tick > self.cmd_timeout_ticks:
                    # The robot's commands stopped (a frozen or cut-off process): stop it, as a ROS base
                    # stops on its cmd_vel timeout, rather than drive its last command on blind.
                    self.watchdog_stops[i] += 1
                    if self.recorder is not None:
                        self.recorder.event("watchdog_stop", int(i), k, f"robot {i} stopped at tick {k}: its last "
                                            f"command is {k - c.tick} ticks old")  # fmt: skip
                    continue
                use[int(i)] = c
            return use, set(fresh)

    def _step(self, k: int, deciding: np.ndarray, cmds: dict[int, Any], fresh: set[int]) -> None:
        from dmca.agent.policy import PolicyOutput

        e = self.engine
        rows = np.array(sorted(i for i in cmds if deciding[i]), dtype=np.int64)
        speed = np.array([min(cmds[i].speed, float(e.v_pref[0, i])) for i in rows], dtype=np.float64)
        dpsi = np.array([cmds[i].dpsi for i in rows], dtype=np.float64)
        miss = deciding.copy()
        miss[list(fresh)] = False
        self.misses.append(miss)
        self.acc.deadline_misses += miss.astype(np.int64)
        C = RECORD_LINKS
        links = np.zeros((len(rows), C), dtype=bool)
        link_ids = np.full((len(rows), C), -1, dtype=np.int64)
        n_asked = np.zeros((len(rows), 1), dtype=np.int64)
        made = 0
        pairs: list[tuple[int, int]] = []
        for r, i in enumerate(rows):
            c = cmds[i]
            if c.tick != k:
                continue  # a stale command (realtime) made no links this tick
            ids = [p for p in c.links if 0 <= p < self.n][:C]
            links[r, : len(ids)] = True
            link_ids[r, : len(ids)] = ids
            n_asked[r, 0] = c.queries_sent
            made += len(c.links)
            pairs += [(int(i), int(p)) for p in c.links if 0 <= p < self.n]
        asked = np.arange(max(int(n_asked.max()) if len(rows) else 0, 1))[None, :] < n_asked
        out = PolicyOutput(speed=speed, dpsi=dpsi, links=links, link_ids=link_ids, asked=asked)
        self.acc.add_tick(k, e.pos[0], e.goal[0], e.v_pref[0], e.heading[0], deciding, made)
        if self.recorder is not None:
            self.recorder.tick(k, e, self.alive.copy(), deciding, miss, pairs, made)
        e.apply(rows, speed, dpsi, out)
        if self.recorder is not None:
            self.recorder.stepped(k, e)

    def _done(self) -> bool:
        e = self.engine
        if e.t >= int(e.max_steps[0]):
            return True
        with self._cond:
            return not bool((e.active_agents()[0] & ~self.lost).any())

    def loop(self) -> None:
        args = self.args
        period = 1.0 / args.rate
        t_next = time.monotonic()
        self.t_start = time.perf_counter()
        every = max(int(args.progress_every), 0)
        while not self._done() and not self.stop.is_set():
            if args.mode == "lockstep":
                self._wait_for_gone()
            else:
                self._expire_gone()
            k = self.engine.t
            with self._cond:
                self.tick = k
            deciding = self._deciding()
            with self._cond:
                self._sense_sent_at = {k: time.monotonic()}
            self._publish_senses()
            if self.recorder is not None:
                self.recorder.run_pending()  # the robots are deciding: write the recording meanwhile
            if args.mode == "lockstep":
                cmds = self._collect_lockstep(k, deciding)
                fresh = set(cmds)
            else:
                t_next += period
                if t_next < time.monotonic():
                    self.world_overruns += 1
                    t_next = time.monotonic()
                cmds, fresh = self._collect_realtime(k, deciding, t_next)
            if self.stop.is_set():
                break
            deciding &= ~self.lost  # robots that died during the tick stand still
            self._step(k, deciding, cmds, fresh)
            with self._cond:
                for old in [t for t in self._cmds if t < k - 2]:
                    del self._cmds[old]
            if every and self.engine.t % every == 0:
                el = time.perf_counter() - self.t_start
                act = int(self.engine.active_agents()[0].sum())
                _say(
                    f"[world] tick {self.engine.t}/{int(self.engine.max_steps[0])} active {act}/{self.n} "
                    f"lost {int(self.lost.sum())} misses {int(self.acc.deadline_misses.sum())} "
                    f"({self.engine.t / max(el, 1e-9):.1f} ticks/s)",
                    flush=True,
                )
        self.wall_s = time.perf_counter() - self.t_start

    # -- outputs -----------------------------------------------------------------------------------------
    def run_meta(self) -> dict[str, Any]:
        """The options a summary reports (also the recording's ``run`` metadata)."""
        a = self.args
        return {
            "scenario_source": str(a.scenario), "policy": a.policy, "comm": a.comm, "model": a.model,
            "mode": a.mode, "rate_hz": a.rate if a.mode == "realtime" else None, "fleet": a.fleet,
            "trial": a.trial, "max_steps": int(self.engine.max_steps[0]), "cmd_timeout_ticks": self.cmd_timeout_ticks,
            "episode": self.episode,
        }  # fmt: skip

    def summary(self, interrupted: bool) -> dict[str, Any]:
        return build_summary(
            rec=self.engine.records()[0], scenario_name=str(self.scenario.name), meta=self.run_meta(),
            acc=self.acc, lost=self.lost, lost_step=self.lost_step, late_cmds=self.late_cmds,
            world_overruns=self.world_overruns, cmd_age_ms=self.cmd_age_ms, world_drops=self.drops.counts,
            watchdog_stops=self.watchdog_stops, reconnects=self.reconnects,
            wall_s=getattr(self, "wall_s", None), interrupted=interrupted,
        )  # fmt: skip

    def write_outputs(self, interrupted: bool) -> dict[str, Any]:
        from dmca.evaluation.comm_report import write_comm_report

        out = self.out_dir
        out.mkdir(parents=True, exist_ok=True)
        with self._cond, self._stats_lock:
            self._frozen = True  # what the summary counts is exactly what the recording holds
        summary = self.summary(interrupted)
        if self.recorder is not None:
            self._finish_recording(summary, interrupted)
        (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2) + "\n")
        write_comm_report(summary, out / "comm_cost.md")
        rec = self.engine.records()[0]
        s = self.scenario
        T = rec.steps
        links = rec.links if rec.links is not None else np.full((T, self.n, RECORD_LINKS), -1, np.int32)
        misses = np.stack(self.misses)[:T] if self.misses else np.zeros((0, self.n), dtype=bool)
        np.savez_compressed(
            out / "trajectories.npz",
            positions=rec.positions,
            headings=rec.headings,
            goals=s.goals,
            starts=s.starts,
            radii=s.radii,
            obstacle_centers=s.obstacle_centers,
            obstacle_radii=s.obstacle_radii,
            goal_step=rec.goal_step,
            collision_step=rec.collision_step,
            links=links,
            n_links=rec.n_links,
            lost_step=self.lost_step,
            deadline_miss=misses,
            links_per_tick=np.asarray(self.acc.links_per_tick[:T], dtype=np.int64),
        )
        try:
            _plots(out, rec, s, self.acc.links_per_tick[:T], summary)
        except ImportError:
            pass
        except Exception as e:  # a plot must never lose the run's results
            log.warning("plots failed: %s", e)
        return summary

    # -- recording ---------------------------------------------------------------------------------------
    def _open_recorder(self) -> None:
        from dmca.sim_world.recording import WorldRecorder

        a = self.args
        if a.no_record and a.record:
            raise UserError("--record and --no-record contradict each other")
        live = None
        if a.view:
            from dmca.sim_world.live_view import FoxgloveLive

            live = FoxgloveLive(host=a.view_host, port=a.view_port, name=f"dmca {a.fleet}")
            _say(f"[world] live view: open {live.url} in Foxglove (3D panel on /scene)", flush=True)
        path = None if a.no_record else Path(a.record) if a.record else self.out_dir / "run.mcap"
        if path is None and live is None:
            return
        try:
            self.recorder = WorldRecorder(path, self.scenario, {"scenario_name": str(self.scenario.name),
                                          **self.run_meta()}, self.dt, a.mode == "realtime", live=live)  # fmt: skip
        except OSError as e:
            if live is not None:
                live.close()
            raise UserError(f"cannot write the recording {path}: {e.strerror or e}") from None

    def _finish_recording(self, summary: dict[str, Any], interrupted: bool) -> None:
        rec = self.recorder
        final = {
            "interrupted": interrupted, "wall_s": getattr(self, "wall_s", None), "ticks": summary["ticks"],
            # the summary's own snapshot: bad messages keep arriving (and being counted) while this is written
            "engine_t": int(self.engine.t), "world_drops": dict(summary["dropped"]["world"]),
            "world_overruns": self.world_overruns,
            "lost_step": [int(x) for x in self.lost_step],
        }  # fmt: skip
        try:
            rec.finish(self.engine, self.alive.copy(), summary["outcomes"], final)
        except Exception as e:  # a recording must never lose the run's results
            log.warning("recording failed: %s", e)
        if rec.log.error is not None:
            _say(f"[world] warning: the recording lost messages: {type(rec.log.error).__name__}: {rec.log.error}",
                 flush=True)  # fmt: skip
        self.recording_cpu_s = rec.cpu_s
        if rec.log.path is not None:
            _say(f"[world] recorded {rec.log.path} ({rec.log.messages} messages; recording CPU {rec.cpu_s:.3f} s "
                 f"in {summary['wall_s'] or 0:.3f} s of ticking)", flush=True)  # fmt: skip

    # -- run ---------------------------------------------------------------------------------------------
    def run(self) -> int:
        import zenoh

        from dmca.protocol import DropCounter
        from dmca.protocol.messages import MSGPACK_ENCODING
        from dmca.sim_world.dynamics import DT

        self.dt = DT
        args = self.args
        self.drops = DropCounter(logger=log, node="world")
        try:
            self.session = zenoh.open(self.conf)
        except Exception as e:  # zenoh.ZError: no router answered, TLS refused, address in use, ...
            from dmca.protocol.zenoh_config import listen_in_use

            taken = listen_in_use(e)
            if taken is not None:
                _say(f"dmca world: error: --listen {taken}: the port is in use by another process; choose a free "
                     "one", file=sys.stderr)
                return 2
            first = (str(e).splitlines() or [type(e).__name__])[0][:300]
            _say(f"dmca world: cannot open the zenoh session: {first}", file=sys.stderr)
            return 1
        ents: list[Any] = []
        interrupted = False
        poller = threading.Thread(target=self._stats_poller, name="stats-poller", daemon=True)
        try:
            self._open_recorder()
            enc = zenoh.Encoding(MSGPACK_ENCODING)
            self.pubs_sense = [
                self.session.declare_publisher(self.keys.sense(i), encoding=enc) for i in range(self.n)
            ]
            self.pubs_mission = [
                self.session.declare_publisher(self.keys.mission(i), encoding=enc) for i in range(self.n)
            ]
            ents += self.pubs_sense + self.pubs_mission
            ents.append(self.session.declare_subscriber(self.keys.all_cmd, self._on_cmd))
            ents.append(
                self.session.liveliness().declare_subscriber(
                    self.keys.all_alive, self._on_alive, history=True
                )
            )
            try:
                self.wait_ready()
            except KeyboardInterrupt:
                _say("[world] interrupted before the start", flush=True)
                return 130
            with self._cond:
                self.started = True
                for i in np.flatnonzero(~self.alive):  # died while we were checking readiness
                    self.lost[i] = True
                    self.lost_step[i] = 0
                    if self.recorder is not None:
                        self.recorder.lost(int(i), 0)
            _say(f"[world] {self.n} robots ready; {args.mode} run of {self.scenario.name}", flush=True)
            poller.start()
            self.loop()
            interrupted = self.stop.is_set() or self.signalled
            time.sleep(args.final_wait_ms / 1e3)
            self.stop.set()
            poller.join(timeout=2.0)
            alive = [int(i) for i in np.flatnonzero(self.alive)]
            self.query_stats(alive, timeout_s=1.0)
            summary = self.write_outputs(interrupted)
            _say(_outcome_line(summary), flush=True)
            _say(f"[world] wrote {self.out_dir / 'summary.json'}", flush=True)
            return 130 if interrupted else 0
        finally:
            self.stop.set()
            for ent in ents:
                try:
                    ent.undeclare()
                except Exception:
                    pass
            self.session.close()
            if self.recorder is not None:
                self.recorder.close()  # a run that ended early still leaves a readable file


def build_summary(
    *,
    rec: Any,
    scenario_name: str,
    meta: dict[str, Any],
    acc: Any,
    lost: np.ndarray,
    lost_step: np.ndarray,
    late_cmds: int,
    watchdog_stops: np.ndarray,
    reconnects: np.ndarray,
    world_overruns: int,
    cmd_age_ms: list[float],
    world_drops: dict[str, int],
    wall_s: float | None,
    interrupted: bool,
) -> dict[str, Any]:
    """``summary.json`` of a run, from the world's record and accounting (the world and ``dmca replay``)."""
    from dmca.sim_world.accounting import latency_summary
    from dmca.sim_world.metrics import trial_metrics

    tm = trial_metrics(rec)
    outcomes = [str(o) for o in tm.outcomes]
    for i in np.flatnonzero(lost):
        if outcomes[i] not in ("goal", "collision"):
            outcomes[i] = "lost"
    n = rec.n_agents
    first = next(iter(acc.stats.values()), None)
    lost_ids = {int(i) for i in np.flatnonzero(lost)}
    dec = acc.decision_summary()
    rate_of = lambda o: float(np.mean([x == o for x in outcomes])) if n else 0.0  # noqa: E731
    per_agent = acc.per_agent()
    for row in per_agent:
        i = row["id"]
        row["outcome"] = outcomes[i]
        row["goal_step"] = int(rec.goal_step[i])
        row["collision_step"] = int(rec.collision_step[i])
        row["lost_step"] = int(lost_step[i])
        row["path_length"] = float(tm.path_length[i])
        row["watchdog_stops"] = int(watchdog_stops[i])
        row["reconnects"] = int(reconnects[i])
    dropped_agents: dict[str, int] = {}
    for st in acc.stats.values():
        for kind, c in st.dropped.items():
            dropped_agents[kind] = dropped_agents.get(kind, 0) + c
    ticks = int(rec.steps)
    return {
        "scenario": scenario_name,
        "scenario_source": meta["scenario_source"],
        "policy": first.policy if first else meta["policy"],
        "comm": first.comm if first else meta["comm"],
        "model": first.model if first else meta["model"],
        "safety": {"mode": first.safety if first else "", **acc.safety_summary()},
        "mode": meta["mode"],
        "rate_hz": meta["rate_hz"],
        "fleet": meta["fleet"],
        "trial": meta["trial"],
        "n_agents": n,
        "ticks": ticks,
        "max_steps": int(meta["max_steps"]),
        "interrupted": interrupted,
        "success_rate": rate_of("goal"),
        "collision_rate": rate_of("collision"),
        "stuck_rate": rate_of("stuck"),
        "timeout_rate": rate_of("timeout"),
        "lost_rate": rate_of("lost"),
        "time_to_goal": tm.time_to_goal,
        "outcomes": outcomes,
        "messages": acc.messages(),
        "broadcast": acc.broadcast(),
        "deadline_misses": int(acc.deadline_misses.sum()),
        "late_cmds": int(late_cmds),
        "world_overruns": int(world_overruns),
        "watchdog_stops": int(np.sum(watchdog_stops)),
        "cmd_timeout_ticks": meta.get("cmd_timeout_ticks") if meta["mode"] == "realtime" else None,
        "episode": meta.get("episode"),
        "agents_lost": len(lost_ids),
        "reconnects": int(np.sum(reconnects)),
        "lost_ids": sorted(lost_ids),
        "decision_ms": dec,
        "cmd_age_ms": latency_summary(cmd_age_ms),
        "compute_ms": acc.compute_summary(),
        "cross_check": acc.cross_check(lost_ids),
        "dropped": {"world": dict(world_drops), "agents": dropped_agents},
        "wall_s": wall_s,
        "ticks_per_s": ticks / wall_s if wall_s else None,
        "per_agent": per_agent,
    }


def session_config(args: argparse.Namespace) -> Any:
    """The world's ``zenoh.Config`` from its options (``--profile``, ``--certs``, ``--as``, endpoints)."""
    from dmca.protocol.zenoh_config import node_config

    try:
        return node_config(
            args.profile, fleet=args.fleet, role="world", member_id=args.as_name, certs_dir=args.certs,
            listen=args.listen, connect=args.connect, lease_ms=args.lease_ms,
        )  # fmt: skip
    except ValueError as e:
        raise UserError(str(e)) from None


def _say(*parts: Any, **kw: Any) -> None:
    """print() that survives a closed stdout (the launcher that read it is gone)."""
    kw.pop("flush", None)
    try:
        print(*parts, flush=True, **kw)
    except (OSError, ValueError):
        pass


def _outcome_line(s: dict[str, Any]) -> str:
    ttg = s["time_to_goal"]
    return (
        f"[world] {s['scenario']} N={s['n_agents']} {s['policy']}/{s['comm']}: "
        f"success {s['success_rate']:.2f} "
        f"collisions {s['collision_rate']:.2f} lost {s['agents_lost']} time to goal "
        f"{'NR' if ttg is None else f'{ttg:g}'} steps, {s['ticks']} ticks, "
        f"{s['deadline_misses']} deadline misses"
    )


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def _plots(out: Path, rec: Any, s: Any, links_per_tick: list[int], summary: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6))
    P = rec.positions
    cmap = plt.get_cmap("tab20")
    for i in range(P.shape[1]):
        c = cmap(i % 20)
        ax.plot(P[:, i, 0], P[:, i, 1], "-", color=c, lw=1)
        ax.add_patch(plt.Circle(tuple(P[-1, i]), float(s.radii[i]), color=c, alpha=0.4))
        ax.plot(*s.goals[i], "x", color=c)
    for c, r in zip(s.obstacle_centers, s.obstacle_radii):
        ax.add_patch(plt.Circle(tuple(c), float(r), color="k", alpha=0.5))
    ax.set_aspect("equal")
    ax.set_title(
        f"{summary['scenario']} {summary['policy']}/{summary['comm']} success {summary['success_rate']:.2f}"
    )
    fig.savefig(out / "trajectories.png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 3))
    ax.plot(np.arange(len(links_per_tick)), links_per_tick, lw=1)
    ax.set_xlabel("tick")
    ax.set_ylabel("links made (all robots)")
    fig.savefig(out / "links_per_tick.png", dpi=100, bbox_inches="tight")
    plt.close(fig)


# --- CLI -------------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", required=True, help="built-in scenario name or a scenario .json file")
    p.add_argument("--agents", type=int, default=None, help="number of robots (default: the scenario's)")
    p.add_argument("--radius", type=float, default=None, help="robot radius, m (default: the scenario's)")
    p.add_argument("--trial", type=int, default=0, help="trial (seed of the start jitter), default 0")
    p.add_argument("--max-steps", type=int, default=None, help="episode limit in steps (default 500)")
    p.add_argument("--fleet", default="demo", help="fleet name, default demo")
    p.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"), help="tick protocol")
    p.add_argument("--rate", type=float, default=10.0, help="realtime tick rate, Hz (default 10)")
    p.add_argument(
        "--deadline-ms",
        type=float,
        default=2000.0,
        help="lockstep: how long to wait for a tick's commands (default 2000)",
    )
    p.add_argument(
        "--episode", type=int, default=None, metavar="ID",
        help="this run's episode id (default: a random one); agents follow the episode of the latest world",
    )  # fmt: skip
    p.add_argument(
        "--lost-grace-s", type=float, default=2.0, metavar="S",
        help="a robot whose liveliness token vanished is declared lost only if it is not back within S "
        "seconds (a router restart, a reconnecting link, a restarted process; default 2)",
    )  # fmt: skip
    p.add_argument(
        "--cmd-timeout-ticks", type=int, default=2, metavar="K",
        help="realtime: a robot whose latest command is more than K ticks old is stopped (the cmd_vel "
        "timeout of a ROS base; default 2); counted as watchdog_stops",
    )  # fmt: skip
    p.add_argument("--out", required=True, help="output folder (summary.json, comm_cost.md, ...)")
    p.add_argument("--listen", action="append", default=[], metavar="EP", help="zenoh endpoint to listen on")
    p.add_argument(
        "--connect", action="append", default=[], metavar="EP", help="zenoh endpoint to connect to"
    )
    p.add_argument(
        "--profile", "--zenoh", dest="profile", default="local", metavar="PROFILE",
        help="zenoh profile: local (default) | lan | secure, or a json5 config file (--zenoh: old name)",
    )  # fmt: skip
    p.add_argument("--certs", default=None, metavar="DIR", help="certificates folder (--profile secure)")
    p.add_argument(
        "--as", dest="as_name", default="0", metavar="NAME",
        help="secure: the world's id in its certificate name <fleet>-world-<NAME> (default 0)",
    )  # fmt: skip
    p.add_argument("--lease-ms", type=int, default=None, help="zenoh lease, ms")
    p.add_argument("--startup-timeout", type=float, default=120.0, help="seconds to wait for the robots")
    p.add_argument("--sense-radius", type=float, default=10.0, help="sensing range, m (default 10)")
    p.add_argument("--max-neighbors", type=int, default=10, help="neighbours sensed (default 10)")
    p.add_argument("--progress-every", type=int, default=50, help="print progress every K ticks (0: never)")
    p.add_argument(
        "--final-wait-ms",
        type=float,
        default=100.0,
        help="after the last tick, wait this long for late replies before the final stats",
    )
    p.add_argument("--policy", default="", help="label for the summary if no robot reports it")
    p.add_argument("--comm", default="", help="label for the summary if no robot reports it")
    p.add_argument("--model", default="", help="label for the summary if no robot reports it")
    p.add_argument("--log-level", default="WARNING", help="logging level")
    add_recording_arguments(p)


def add_recording_arguments(p: argparse.ArgumentParser) -> None:
    """``--record``, ``--no-record``, ``--view``, ``--view-host``, ``--view-port`` (world and launch)."""
    g = p.add_argument_group("recording and live view")
    g.add_argument("--record", default=None, metavar="FILE", help="MCAP recording of the run (default OUT/run.mcap)")
    g.add_argument("--no-record", action="store_true", help="write no recording")
    g.add_argument("--view", action="store_true",
                   help="serve the run live to Foxglove (ws://HOST:PORT; needs pip install 'dmca[view]')")
    g.add_argument("--view-host", default="127.0.0.1", metavar="HOST", help="live view address (127.0.0.1)")
    g.add_argument("--view-port", type=int, default=8765, metavar="PORT", help="live view port (8765)")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
        stream=sys.stderr,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    node = WorldNode(args)

    def _handler(signum: int, frame: Any) -> None:
        node.signalled = True
        node.stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _handler)
    return node.run()


__all__ = ["WorldNode", "add_arguments", "run", "load_scenario_arg"]
