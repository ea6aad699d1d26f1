"""Experiment grids: scenario x N x radius x policy, each cell's trials run as one batched engine run.

A cell is one (scenario, number of agents, agent radius, policy); its ``trials`` episodes (trial ids
``first_trial .. first_trial + trials - 1``) are built with :func:`dmca.sim_world.scenarios.build` and
stepped together by one :class:`~dmca.sim_world.engine.BatchedEngine` (all trials at once). Every policy
sees the same trials, so policies are compared on identical starts. ``seed`` seeds the policy
(``Policy.reset``: ORCA's perturbation, stochastic policies) and is the same for every cell.

A scenario may also be a scenario JSON file: its agent count and radii are the file's; trial k is the
file's layout with the starts jittered by up to 5 cm with seed k (like the built-ins).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from dmca.agent.policy import Policy
from dmca.errors import UserError
from dmca.evaluation.policies import PolicySpec, make_policy
from dmca.sim_world.engine import BatchedEngine, EpisodeRecord, run_episodes
from dmca.sim_world.metrics import TrialMetrics, aggregate, trial_metrics
from dmca.sim_world.scenario import Scenario
from dmca.sim_world.scenarios import JITTER, SCENARIOS, build, jitter_starts


def is_scenario_file(name: str) -> bool:
    return name not in SCENARIOS and (name.endswith(".json") or Path(name).exists())


@dataclass(frozen=True)
class Cell:
    """One grid cell. ``n_agents`` / ``radius`` None: the scenario's default (or the file's)."""

    scenario: str
    n_agents: int | None
    radius: float | None
    policy: PolicySpec

    def trials(self, trials: int, first_trial: int = 0, jitter: float = JITTER) -> list[Scenario]:
        ids = range(first_trial, first_trial + trials)
        if is_scenario_file(self.scenario):
            from dmca.sim_world.scenario_io import load_scenario

            base = load_scenario(self.scenario)
            return [jitter_starts(base, k, jitter) for k in ids]
        return [build(self.scenario, self.n_agents, self.radius, trial=k, jitter=jitter) for k in ids]


@dataclass
class CellResult:
    cell: Cell
    row: dict[str, Any]
    """The results.json row."""
    trial_metrics: list[TrialMetrics]
    first_record: EpisodeRecord
    """The first trial's episode (for trajectory plots)."""
    wall_s: float


def uniform_radius(s: Scenario) -> float | None:
    r = s.radii
    return float(r[0]) if r.size and np.all(r == r[0]) else None


def scenario_label(cell: Cell, s: Scenario) -> str:
    return s.name if is_scenario_file(cell.scenario) else cell.scenario


def _clean(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), 6)


def make_row(cell: Cell, scen: Scenario, metrics: list[TrialMetrics], seed: int, first_trial: int,
             wall_s: float) -> dict[str, Any]:
    agg = aggregate(metrics)
    return {
        "scenario": scenario_label(cell, scen),
        "policy": cell.policy.label,
        "n_agents": scen.n_agents,
        "agent_radius": uniform_radius(scen),
        "trials": agg.trials,
        "success_rate": _clean(agg.success_rate),
        "collision_rate": _clean(agg.collision_rate),
        "stuck_rate": _clean(agg.stuck_rate),
        "timeout_rate": _clean(agg.timeout_rate),
        "time_to_goal": _clean(agg.time_to_goal),
        "makespan": _clean(agg.makespan),
        "path_length": _clean(agg.path_length),
        "links_per_agent": _clean(agg.links_per_agent),
        # extras
        "trials_all_arrived": agg.trials_all_arrived,
        "agent_time_to_goal": _clean(agg.agent_time_to_goal),
        "broadcast_links_per_agent": _clean(agg.broadcast_links_per_agent),
        "links_vs_broadcast": _clean(agg.links_vs_broadcast),
        "safety": "orca" if cell.policy.safety else "none",
        "overrides_per_1000": _clean(agg.overrides_per_1000),
        "fallbacks_per_1000": _clean(agg.fallbacks_per_1000),
        "max_steps": int(scen.max_steps),
        "n_obstacles": scen.n_obstacles,
        "seed": seed,
        "first_trial": first_trial,
        "wall_s": round(wall_s, 3),
        "scenario_source": cell.scenario,
    }


class Progress:
    """A tiny stderr progress bar over cells (with the running cell's step). On a non-terminal stream it
    prints one line per finished cell instead (readable in ``nohup`` logs)."""

    def __init__(self, total: int, stream: TextIO | None = None, enabled: bool = True, width: int = 24):
        self.total, self.done, self.width = total, 0, width
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.monotonic()
        self._last = 0.0
        self.label = ""

    def _bar(self, frac: float) -> str:
        k = int(round(frac * self.width))
        return "[" + "#" * k + "." * (self.width - k) + "]"

    def start(self, label: str) -> None:
        self.label = label
        self.step(0, 1)

    def step(self, t: int, max_steps: int) -> None:
        if not (self.enabled and self.tty):
            return
        now = time.monotonic()
        if now - self._last < 0.2 and t:
            return
        self._last = now
        frac = (self.done + min(t / max(max_steps, 1), 1.0)) / max(self.total, 1)
        line = (f"\r{self._bar(frac)} {self.done}/{self.total} cells  {self.label}  step {t}/{max_steps}  "
                f"{now - self.t0:6.1f}s")
        self.stream.write(line[:160].ljust(100))
        self.stream.flush()

    def finish_cell(self, summary: str) -> None:
        self.done += 1
        if not self.enabled:
            return
        el = time.monotonic() - self.t0
        if self.tty:
            self.stream.write("\r" + " " * 160 + "\r")
        self.stream.write(f"[{self.done}/{self.total}] {self.label}: {summary} ({el:.1f}s)\n")
        self.stream.flush()


@dataclass
class Grid:
    """The cells of an evaluation, built and checked before anything runs."""

    scenarios: list[str]
    agents: list[int | None]
    radii: list[float | None]
    policies: list[PolicySpec]
    trials: int = 20
    seed: int = 0
    first_trial: int = 0
    jitter: float = JITTER
    """Start jitter bound in metres (0: the exact layouts; then trials differ only by the policy seed)."""
    cells: list[Cell] = field(init=False)

    def __post_init__(self) -> None:
        if self.trials < 1:
            raise UserError(f"--trials must be >= 1, got {self.trials}")
        if self.first_trial < 0:
            raise UserError(f"--first-trial must be >= 0, got {self.first_trial}")
        if not (math.isfinite(self.jitter) and 0.0 <= self.jitter <= 0.5):
            raise UserError(f"--jitter must be in [0, 0.5] metres, got {self.jitter}")
        cells = []
        for sc in self.scenarios:
            file = is_scenario_file(sc)
            for r in ([None] if file else self.radii):
                for n in ([None] if file else self.agents):
                    for p in self.policies:
                        cells.append(Cell(sc, n, r, p))
        self.cells = cells
        seen = set()
        for c in cells:  # validate every (scenario, n, radius) once, up front
            key = (c.scenario, c.n_agents, c.radius)
            if key not in seen:
                seen.add(key)
                c.trials(1, self.first_trial, self.jitter)


def cell_slug(cell: Cell) -> str:
    """A file-name-safe label of a cell (the folder of its trials' recordings)."""
    raw = cell_label(cell).replace(" ", "_").replace("=", "")
    return "".join(ch if ch.isalnum() or ch in "._-+" else "-" for ch in raw)


def run_scenes(scens: list[Scenario], policy: Policy, seed: int = 0, progress: Progress | None = None
               ) -> tuple[list[EpisodeRecord], list[TrialMetrics], float]:
    """The scenes as one batched engine run: their records, their metrics and the wall time (s)."""
    t0 = time.perf_counter()
    max_steps = max(s.max_steps for s in scens)

    def on_step(engine: BatchedEngine) -> None:
        if progress is not None:
            progress.step(engine.t, max_steps)

    records = run_episodes(scens, policy, seed=seed, on_step=on_step)
    wall = time.perf_counter() - t0
    return records, [trial_metrics(r) for r in records], wall


def first_tick_collisions(records: list[EpisodeRecord]) -> int:
    """Agents that collided at the first step: before any decision could avoid it (starts inside the horizon)."""
    return int(sum(int((r.collision_step == 1).sum()) for r in records))


def run_cell(cell: Cell, policy: Policy, trials: int, seed: int = 0, first_trial: int = 0,
             progress: Progress | None = None, jitter: float = JITTER,
             record_dir: Path | None = None) -> CellResult:
    """Run one cell's trials as one batch; with ``record_dir``, one MCAP per trial in
    ``record_dir/<cell>/trial_<k>.mcap`` (:func:`~dmca.sim_world.recording.record_episode`)."""
    scens = cell.trials(trials, first_trial, jitter)
    records, metrics, wall = run_scenes(scens, policy, seed, progress)
    row = make_row(cell, scens[0], metrics, seed, first_trial, wall)
    row["jitter"] = jitter
    row["first_tick_collisions"] = first_tick_collisions(records)
    if record_dir is not None:
        from dmca.sim_world.dynamics import DT
        from dmca.sim_world.recording import record_episode

        folder = Path(record_dir) / cell_slug(cell)
        for k, rec in enumerate(records):
            meta = {"policy": cell.policy.label, "seed": seed, "trial": first_trial + k, "jitter": jitter,
                    "outcomes": [str(o) for o in metrics[k].outcomes]}
            try:
                record_episode(folder / f"trial_{first_trial + k}.mcap", rec, meta, DT)
            except OSError as e:
                raise UserError(f"cannot write the recording in {folder}: {e.strerror or e}") from None
    return CellResult(cell, row, metrics, records[0], wall)


def warm_up(cell: Cell, policy: Policy, first_trial: int = 0) -> None:
    """Run the policy for two steps so one-off costs (numba compilation, ONNX session start) are not
    counted in the first cell's wall time."""
    s = cell.trials(1, first_trial)[0]
    run_episodes([replace(s, max_steps=2)], policy, seed=0)


def cell_label(cell: Cell) -> str:
    n = "" if cell.n_agents is None else f" N={cell.n_agents}"
    r = "" if cell.radius is None else f" r={cell.radius:g}"
    return f"{Path(cell.scenario).name}{n}{r} {cell.policy.label}"


def run_grid(grid: Grid, progress: bool = True, stream: TextIO | None = None,
             record_dir: Path | None = None) -> list[CellResult]:
    """Run every cell (policies are built once each and reused); ``record_dir``: see :func:`run_cell`."""
    bar = Progress(len(grid.cells), stream, enabled=progress)
    policies: dict[str, Policy] = {}
    out = []
    for cell in grid.cells:
        if cell.policy.label not in policies:
            policies[cell.policy.label] = make_policy(cell.policy)
            warm_up(cell, policies[cell.policy.label], grid.first_trial)
        bar.start(cell_label(cell))
        res = run_cell(cell, policies[cell.policy.label], grid.trials, grid.seed, grid.first_trial, bar,
                       grid.jitter, record_dir)
        r = res.row
        ttg = "NR" if r["time_to_goal"] is None else f"{r['time_to_goal']:.1f}"
        bar.finish_cell(f"SR {r['success_rate']:.2f} CR {r['collision_rate']:.2f} "
                        f"stuck {r['stuck_rate']:.2f} TTG {ttg}")
        out.append(res)
    return out


__all__ = ["Cell", "CellResult", "Grid", "Progress", "cell_slug", "run_cell", "run_grid", "run_scenes",
           "first_tick_collisions", "make_row", "is_scenario_file"]
