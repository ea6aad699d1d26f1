"""``dmca replay run.mcap``: a run's summary rebuilt from its recording alone.

The recording (:mod:`dmca.sim_world.recording`) holds every state, command, stats reply, tick record and
event the world saw; this module feeds them, in the order they were written, through the same
:class:`~dmca.sim_world.accounting.Accounting`, metrics and :func:`~dmca.sim_world.world_node.build_summary`
as the world did, so ``dmca replay run.mcap --json`` prints what the world wrote to ``summary.json``.
``--npz FILE`` writes the run's trajectories (the arrays of ``trajectories.npz`` that the recording holds).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from dmca.errors import UserError


class ReplayedRun:
    """A world recording read back: the episode's arrays and the world's accounting, rebuilt."""

    def __init__(self, path: str | Path) -> None:
        from dmca.sim_world.recording import read_recording

        r = read_recording(path)
        run = r.metadata.get("run")
        if not isinstance(run, dict) or "scenario" not in run:
            raise UserError(f"{path}: not a dmca world recording (no 'run' metadata)")
        if run.get("source") == "in-process engine":
            raise UserError(f"{path}: a dmca eval trial (in-process engine, no commands or accounting); dmca replay "
                            "summarises the recordings of dmca world / dmca launch")  # fmt: skip
        try:
            self._load(path, r, run)
        except (KeyError, TypeError, IndexError, ValueError) as e:
            raise UserError(f"{path}: a malformed dmca world recording ({type(e).__name__}: {str(e)[:200]})") from None

    def _load(self, path: str | Path, r: Any, run: dict[str, Any]) -> None:
        from dmca.protocol import Cmd, Stats
        from dmca.sim_world.accounting import Accounting
        from dmca.sim_world.engine import EpisodeRecord
        from dmca.sim_world.scenario_io import scenario_from_dict

        self.path = Path(path)
        self.run = run
        self.final: dict[str, Any] = r.metadata.get("final") or {}
        self.complete = bool(self.final) and not r.truncated
        self.truncated = r.truncated
        self.scenario = scenario_from_dict(run["scenario"], str(path))
        n = self.n = int(run["n_agents"])
        ticks = r.topics.get("/world/tick", [])
        states = r.topics.get("/world/state", [])
        t_end = max((m["tick"] for m in states), default=0)
        P = np.zeros((t_end + 1, n, 2))
        H = np.zeros((t_end + 1, n))
        G = np.zeros((t_end + 1, n, 2))
        V = np.zeros((t_end + 1, n))
        for m in states:
            k = m["tick"]
            for row in m["robots"]:
                i = row["id"]
                P[k, i] = row["position"]
                H[k, i] = row["heading"]
                G[k, i] = row["goal"]
                V[k, i] = row["v_pref"]
        goal_step = np.full(n, -1, dtype=np.int64)
        collision_step = np.full(n, -1, dtype=np.int64)
        self.lost = np.zeros(n, dtype=bool)
        self.lost_step = np.full(n, -1, dtype=np.int64)
        self.watchdog_stops = np.zeros(n, dtype=np.int64)
        self.reconnects = np.zeros(n, dtype=np.int64)
        for e in r.topics.get("/world/events", []):
            i = e.get("robot", -1)
            if e.get("kind") == "goal":
                goal_step[i] = e["step"]
            elif e.get("kind") == "collision":
                collision_step[i] = e["step"]
            elif e.get("kind") == "lost" and not self.lost[i]:
                self.lost[i] = True
                self.lost_step[i] = e["tick"]
            elif e.get("kind") == "watchdog_stop":
                self.watchdog_stops[i] += 1
            elif e.get("kind") == "reconnect":
                self.reconnects[i] += 1
        acc = Accounting(n)
        self.late_cmds = 0
        self.cmd_age_ms: list[float] = []
        cmd_defaults, stats_defaults = _defaults(Cmd), _defaults(Stats)  # recordings made before a field existed
        for batch in r.topics.get("/world/cmds", []):
            for m in batch["cmds"]:
                rec = m.get("received") or {}
                acc.add_cmd(SimpleNamespace(**{**cmd_defaults, **m, "links": tuple(m["links"])}))
                if rec.get("late"):
                    self.late_cmds += 1
                if rec.get("age_ms") is not None:
                    self.cmd_age_ms.append(float(rec["age_ms"]))
        for _, m in r.merged([f"/robot/{i}/stats" for i in range(n)]):
            acc.set_stats(SimpleNamespace(**{**stats_defaults, **m}))
        for m in ticks:
            k = m["tick"]
            deciding = np.zeros(n, dtype=bool)
            deciding[m["deciding"]] = True
            miss = np.zeros(n, dtype=np.int64)
            miss[m["misses"]] = 1
            acc.deadline_misses += miss
            acc.add_tick(k, P[k], G[k], V[k], H[k], deciding, int(m["links_made"]))
        self.tick_links = [[tuple(x) for x in m["links"]] for m in ticks]
        self.acc = acc
        T = int(self.final.get("ticks", len(ticks)))
        T = min(T, t_end)
        self.goals = G[0]
        self.record = EpisodeRecord(
            scenario=self.scenario, positions=P[: T + 1].copy(), headings=H[: T + 1].copy(), goal_step=goal_step,
            collision_step=collision_step, links=None, n_links=acc.links.copy(), n_asked=acc.tele["queries_sent"],
            steps=T, min_gap=np.zeros(n),
        )  # fmt: skip

    def summary(self) -> dict[str, Any]:
        """What the world wrote to ``summary.json`` (``_jsonable``: None for non-finite numbers)."""
        from dmca.sim_world.world_node import _jsonable, build_summary

        f = self.final
        meta = {k: self.run.get(k) for k in
                ("scenario_source", "policy", "comm", "model", "mode", "rate_hz", "fleet", "trial", "max_steps",
                 "cmd_timeout_ticks", "episode")}
        s = build_summary(
            rec=self.record, scenario_name=str(self.run.get("scenario_name", self.scenario.name)), meta=meta,
            acc=self.acc, lost=self.lost, lost_step=self.lost_step, late_cmds=self.late_cmds,
            world_overruns=int(f.get("world_overruns", 0)), cmd_age_ms=self.cmd_age_ms,
            watchdog_stops=self.watchdog_stops, reconnects=self.reconnects,
            world_drops=dict(f.get("world_drops", {})), wall_s=f.get("wall_s"),
            interrupted=bool(f.get("interrupted", True)),
        )  # fmt: skip
        return _jsonable(s)

    def write_npz(self, path: str | Path) -> None:
        """The trajectory arrays of ``trajectories.npz`` that the recording holds."""
        rec, s = self.record, self.scenario
        T = rec.steps
        C = max((sum(1 for a, _ in tl if a == i) for tl in self.tick_links for i in range(self.n)), default=0)
        links = np.full((T, self.n, max(C, 1)), -1, dtype=np.int32)
        for k, tl in enumerate(self.tick_links[:T]):
            fill = np.zeros(self.n, dtype=np.int64)
            for a, b in tl:
                links[k, a, fill[a]] = b
                fill[a] += 1
        np.savez_compressed(
            path, positions=rec.positions, headings=rec.headings, goals=s.goals, starts=s.starts, radii=s.radii,
            obstacle_centers=s.obstacle_centers, obstacle_radii=s.obstacle_radii, goal_step=rec.goal_step,
            collision_step=rec.collision_step, links=links, n_links=self.acc.links, lost_step=self.lost_step,
            links_per_tick=np.asarray(self.acc.links_per_tick[:T], dtype=np.int64),
        )  # fmt: skip


def _defaults(cls: type) -> dict[str, Any]:
    """The default of every field of a message class that has one."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="a run.mcap written by dmca world / dmca launch")
    p.add_argument("--json", action="store_true", help="print the whole summary as JSON (as summary.json)")
    p.add_argument("--npz", default=None, metavar="FILE", help="also write the trajectories to FILE (.npz)")


def run(args: argparse.Namespace) -> int:
    r = ReplayedRun(args.recording)
    s = r.summary()
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        for line in _lines(s):
            print(line)
    if not r.complete:
        why = "is cut short" if r.truncated else "has no final record"
        print(f"dmca replay: note: {args.recording} {why} (the run did not end cleanly): its summary up to there, "
              "counted as interrupted", file=sys.stderr)  # fmt: skip
    if args.npz:
        try:
            r.write_npz(args.npz)
        except OSError as e:
            raise UserError(f"cannot write {args.npz}: {e.strerror or e}") from None
    return 0


def _lines(s: dict[str, Any]) -> list[str]:
    ttg = s["time_to_goal"]
    m, b = s["messages"], s["broadcast"]
    all_msgs = b["all"]["messages"]
    share = f"{100.0 * m['links'] / all_msgs:.1f} % of broadcast to all" if all_msgs else "no broadcast baseline"
    return [
        f"{s['scenario']} N={s['n_agents']} {s['policy']}/{s['comm']} ({s['mode']}, fleet {s['fleet']}, "
        f"trial {s['trial']}){' INTERRUPTED' if s['interrupted'] else ''}",
        f"outcome: success {s['success_rate']:.2f}, collisions {s['collision_rate']:.2f}, stuck "
        f"{s['stuck_rate']:.2f}, timeout {s['timeout_rate']:.2f}, lost {s['agents_lost']}, time to goal "
        f"{'NR' if ttg is None else f'{ttg:g} steps'}, {s['ticks']} ticks",
        f"messages: {m['links']} links ({share}), {m['queries_sent']} queries sent, {m['replies_received']} "
        f"answered, {m['queries_failed']} failed, {m['queries_served']} served; {m['bytes_sent']} B sent, "
        f"{m['bytes_received']} B received",
        f"world: {s['deadline_misses']} deadline misses, {s['late_cmds']} late commands, "
        f"{s['world_overruns']} overruns; decision p50 {_ms(s['decision_ms']['p50'])} p99 "
        f"{_ms(s['decision_ms']['p99'])}",
        "per robot: " + ", ".join(f"{a['id']} {a['outcome']} ({a['links']} links)" for a in s["per_agent"]),
    ]


def _ms(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f} ms"


__all__ = ["ReplayedRun", "add_arguments", "run"]
