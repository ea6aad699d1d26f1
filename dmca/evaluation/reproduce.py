"""Regenerate ``docs/results/`` (issue 3) with one command: every evaluation grid, the communication analysis
(paper Table 4 and Fig. 8) and ``RESULTS.md``, our numbers beside the paper's and beside the issue's
GA3C-CADRL target.

::

    python -m dmca.evaluation.reproduce --out docs/results [--trials 20] \
        [--models dmca,dmca-lc,ga3c] [--quick]

Grids (one subfolder each, written by the same code as ``dmca eval``: ``results.json``, ``results.md``,
``run.json``, ``plots/``):

==================  =================  ==========================  =======================================
folder              scenario           N                           trials
==================  =================  ==========================  =======================================
circle_r0.2         circle, r = 0.2    4, 6, 10, 20, 30            ``--trials`` (20; paper Table 2)
circle_r0.5         circle, r = 0.5    4, 6, 10, 20, 30            ``--trials`` (paper Table 2)
swap                swap, r = 0.5      4, 6, 10, 20, 30            ``--trials`` (paper Table 3)
formation           formation          9, 16                       ``--trials`` (paper Fig. 3)
random              random             2, 4, 6, 8, 10, 20, 30      ``--random-trials`` (50; paper Fig. 4)
selcomm_random      selcomm_random     8, 16, 24                   ``--trials`` (paper Table 5)
group_swap          group_swap         12                          ``--trials`` (paper Fig. 10)
obstacle_swap       obstacle_swap      8                           ``--trials`` (paper Fig. 6)
crossing            crossing, r = 0.3  2, 4, 6, 8                  ``--random-trials`` (not in the paper)
parked_column       parked_column      6, 10, 17                   ``--trials`` (not in the paper)
==================  =================  ==========================  =======================================

Policies: the learned models of ``--models`` (default ``dmca,dmca-lc,ga3c``; a model missing from
``models/`` is skipped with a note), ``orca``, ``bvc``, and the link-rule variants of the first model
(``+none``, ``+broadcast``, ``+distance:6``). ``--policies`` replaces that list outright.

Then ``comm/``: ``table4_links.{md,json}`` (links one agent makes in the circle, N = 2, 4, 6, against
broadcast) and ``fig8_link_hist_MODEL.{npz,png}`` for every communicating model with its learned rule.

``RESULTS.md`` is assembled from what is on disk under ``--out`` (so a later ``--grids circle_r0.5`` run
refreshes one grid and the report; every grid's provenance is listed). ``--quick``: 2 trials and small N
everywhere, episodes capped at 200 steps (a smoke test; the numbers mean nothing). Progress goes to
stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from dmca.errors import UserError
from dmca.evaluation.comm_analysis import pin_model
from dmca.evaluation.policies import PolicySpec, make_policy, parse_policy

Row = dict[str, Any]
Cellv = float | str | None  # a paper cell: a number, "NR" (no trial had every agent arrive) or "NC"

# ---------------------------------------------------------------------------------------------------------
# Numbers from the DMCA paper (/work/shared/paper/dmca-paper.tex; also DESIGN §8):
#   Table 2 (tab:comparision): circle, agent radius 0.2 m and 0.5 m, 20 trials, N = 4/6/10/20/30. The r = 0.2
#     block labels the method "NavSIC"/"NavSIC-LC", the paper's earlier name for DMCA/DMCA-LC.
#   Table 3 (tab:scenario2): swap, N = 4/6/10/20/30.
#   Table 4 (tab:comm_link): links made by a single agent in the circle, N = 2/4/6, and broadcast counts.
#   Table 5 (tab:selcomm_random): SelComm random benchmark, N = 8/16/24 (SR, CR in %; NT in steps).
# "NR": no trial had every agent arrive; "NC": not converged in 500 steps, not deadlocked.
# ---------------------------------------------------------------------------------------------------------
_N5 = (4, 6, 10, 20, 30)
PAPER: dict[str, Any] = {
    "circle_r0.2": {
        "table": "Table 2 (circle, agent radius 0.2 m)",
        "ns": _N5,
        "rows": {
            "dmca": {"cr": [0.00, 0.00, 0.00, 0.00, 0.05], "ttg": [113.2, 114.6, 114.2, 201.6, 242.3],
                     "sr": [1.00, 1.00, 1.00, 1.00, 0.95], "avg_sr": 0.99},
            "dmca-lc": {"cr": [0.00, 0.00, 0.00, 0.43, 0.45], "ttg": [144.3, 125.2, 124.2, "NR", "NR"],
                        "sr": [1.00, 1.00, 1.00, 0.57, 0.55], "avg_sr": 0.82},
            "orca": {"cr": [0.00, 0.00, 0.00, 0.02, 0.50], "ttg": [109.2, 116.2, 118.4, 214.8, "NR"],
                     "sr": [1.00, 1.00, 1.00, 0.98, 0.36], "avg_sr": 0.87},
            "ga3c": {"cr": [0.10, 0.30, 0.62, 0.90, 0.97], "ttg": [108.3, 109.8, "NR", "NR", "NR"],
                     "sr": [0.90, 0.70, 0.37, 0.10, 0.03], "avg_sr": 0.42},
            "bvc": {"cr": [0.00, 0.00, 0.00, 0.00, 0.00], "ttg": [222.5, 227.2, 345.4, 265.2, "NC"],
                    "sr": [1.00, 1.00, 1.00, 1.00, "NC"], "avg_sr": None},
        },
    },
    "circle_r0.5": {
        "table": "Table 2 (circle, agent radius 0.5 m)",
        "ns": _N5,
        "rows": {
            "dmca": {"cr": [0.00, 0.00, 0.00, 0.00, 0.00], "ttg": [114.7, 117.5, 144.3, 242.0, 276.0],
                     "sr": [1.00, 1.00, 1.00, 1.00, 0.99], "avg_sr": 0.99},
            "dmca-lc": {"cr": [0.00, 0.00, 0.00, 0.10, 0.32], "ttg": [123.8, 127.4, 166.6, 287.0, "NR"],
                        "sr": [1.00, 1.00, 1.00, 0.90, 0.63], "avg_sr": 0.91},
            "orca": {"cr": [0.00, 0.00, 0.00, 0.00, 0.02], "ttg": [116.1, 134.2, 199.1, 327.5, "NR"],
                     "sr": [1.00, 1.00, 1.00, 1.00, 0.75], "avg_sr": 0.95},
            "ga3c": {"cr": [0.35, 1.00, 1.00, 1.00, 1.00], "ttg": [104.0, "NR", "NR", "NR", "NR"],
                     "sr": [0.65, 0.00, 0.00, 0.00, 0.00], "avg_sr": 0.13},
            "bvc": {"cr": [0.00, 0.00, 0.00, 0.00, 0.00], "ttg": [213.8, 372.5, "NC", "NC", "NC"],
                    "sr": [1.00, 1.00, "NC", "NC", "NC"], "avg_sr": None},
        },
    },
    "swap": {
        "table": "Table 3 (swap)",
        "ns": _N5,
        "rows": {
            "dmca": {"cr": [0.00, 0.00, 0.00, 0.00, 0.00], "ttg": [123, 136, 153, "NR", "NR"],
                     "sr": [1.00, 1.00, 1.00, 0.70, 0.73], "avg_sr": 0.89},
            "dmca-lc": {"cr": [0.00, 0.00, 0.00, 0.00, 0.17], "ttg": [122, 136, 146, "NR", "NR"],
                        "sr": [1.00, 1.00, 1.00, 0.75, 0.60], "avg_sr": 0.88},
            "orca": {"cr": [0.00, 0.00, 0.00, 0.00, 0.00], "ttg": [116, 161, 160, "NR", "NR"],
                     "sr": [1.00, 1.00, 1.00, 0.60, 0.63], "avg_sr": 0.85},
        },
    },
    "selcomm_random": {
        "table": "Table 5 (SelComm random benchmark; the paper gives SR and CR in %, NT in steps)",
        "ns": (8, 16, 24),
        "rows": {
            "dmca": {"cr": [0.0, 0.0, 0.0], "ttg": [94.48, 96.43, 98.42], "sr": [1.0, 1.0, 1.0],
                     "avg_sr": 1.0},
            "SelComm (DVN)": {"cr": [0.1759, 0.3446, 0.4742], "ttg": [95, 87, 93],
                              "sr": [0.7614, 0.5843, 0.4367], "avg_sr": None},
        },
    },
    "table4": {
        "dmca": {2: 76, 4: 234, 6: 252},
        "dmca-lc": {2: 1, 4: 13, 6: 59},
        "within_3m": {2: 0, 4: 30, 6: 123},
        "within_5m": {2: 42, 4: 200, 6: 360},
        "within_6m": {2: 57, 4: 247, 6: 418},
        "within_8m": {2: 82, 4: 315, 6: 532},
        "all": {2: 115, 4: 345, 6: 590},
    },
}
"""The paper's numbers, keyed by our grid folder and policy label."""

# The GA3C-CADRL target of issue 3 (what our models must at least reach): circle r = 0.5 success rate and
# time to goal (steps), swap success rate (no steps given).
ISSUE3_TARGET: dict[str, dict[str, Any]] = {
    "circle_r0.5": {"ns": _N5, "sr": [1.00, 1.00, 1.00, 1.00, 0.98], "ttg": [101, 103, 126, 284, 312]},
    "swap": {"ns": _N5, "sr": [1.00, 1.00, 1.00, 0.95, 0.93], "ttg": None},
}
TARGET_MAX_CR = 0.01
TARGET_TTG_FACTOR = 1.1

NAMES = {"dmca": "DMCA", "dmca-lc": "DMCA-LC", "ga3c": "GA3C-CADRL", "orca": "ORCA", "bvc": "BVC"}


@dataclass(frozen=True)
class GridPlan:
    name: str
    """Subfolder under --out."""
    scenario: str
    agents: tuple[int, ...]
    radius: float | None
    quick_agents: tuple[int, ...]
    random_trials: bool = False
    """Use --random-trials (50, the paper's random protocol) instead of --trials."""
    what: str = ""


PLANS: tuple[GridPlan, ...] = (
    GridPlan("circle_r0.2", "circle", _N5, 0.2, (4,), what="paper Table 2, top"),
    GridPlan("circle_r0.5", "circle", _N5, 0.5, (4, 6), what="paper Table 2, bottom; issue 3 target"),
    GridPlan("swap", "swap", _N5, 0.5, (4,), what="paper Table 3; issue 3 target"),
    GridPlan("formation", "formation", (9, 16), 0.5, (4,), what="paper Fig. 3"),
    GridPlan("random", "random", (2, 4, 6, 8, 10, 20, 30), None, (2, 4), random_trials=True,
             what="paper Fig. 4 (50 trials)"),
    GridPlan("selcomm_random", "selcomm_random", (8, 16, 24), None, (4,), what="paper Table 5"),
    GridPlan("group_swap", "group_swap", (12,), None, (4,), what="paper Fig. 10"),
    GridPlan("obstacle_swap", "obstacle_swap", (8,), None, (4,), what="paper Fig. 6"),
    GridPlan("crossing", "crossing", (2, 4, 6, 8), 0.3, (2,), random_trials=True,
             what="not in the paper: two streams crossing at a random angle in [30, 150] degrees"),
    GridPlan("parked_column", "parked_column", (6, 10, 17), 0.5, (6,),
             what="not in the paper: the end of a dense swap, two robots docking into a parked column and two "
                  "trapped behind it; the parked robots count as arrived, so at N = 17 SR runs from 13/17 = "
                  "0.76 (no mover home) to 1.00"),
)
PLAN_BY_NAME = {p.name: p for p in PLANS}
DEFAULT_MODELS = ("dmca", "dmca-lc", "ga3c")
MODEL_BASED = ("orca", "bvc", "ga3c-cadrl")
"""Baselines run beside the learned models: the planners and the published GA3C-CADRL network."""
VARIANT_RULES = ("none", "broadcast", "distance:6")
COMM_DIR = "comm"
QUICK_MAX_STEPS = 200


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# -- policies ------------------------------------------------------------------------------------------------
@dataclass
class PolicyChoice:
    specs: list[PolicySpec]
    """The policies that run."""
    skipped: list[tuple[str, str]]
    """(policy label, why) for those that do not."""
    communicating: list[PolicySpec]
    """Learned policies with their own link rule whose model communicates: the comm analysis models."""


def default_policies(models: Sequence[str]) -> list[str]:
    """``models``, then ORCA and BVC, then the first model's link-rule variants."""
    out = [*models, *MODEL_BASED]
    if models:
        out += [f"{models[0]}+{r}" for r in VARIANT_RULES]
    return out


def choose_policies(models: Sequence[str], policies: Sequence[str] | None = None) -> PolicyChoice:
    """Parse and load-check every policy once; a learned model that cannot be loaded (not in ``models/``,
    bad card) is skipped with its reason, as are its variants."""
    texts = list(policies) if policies is not None else default_policies(models)
    specs, skipped, comm = [], [], []
    broken: dict[str, str] = {}
    seen: set[str] = set()
    for t in texts:
        spec = parse_policy(t)
        if spec.label in seen:
            continue
        seen.add(spec.label)
        base = spec.base
        if base in broken:
            skipped.append((spec.label, broken[base]))
            continue
        spec, why = pin_model(spec)
        if why is not None:
            broken[base] = why
            skipped.append((spec.label, why))
            continue
        try:
            pol = make_policy(spec)
        except UserError as exc:
            reason = str(exc)
            if spec.learned:
                broken[base] = reason
            skipped.append((spec.label, reason))
            continue
        specs.append(spec)
        if spec.learned and spec.link_rule in (None, "learned") and pol.communicates:
            comm.append(spec)
    return PolicyChoice(specs, skipped, comm)


# -- grids ---------------------------------------------------------------------------------------------------
def _utc() -> str:
    return datetime.now(timezone.utc).replace(microsecond=0).isoformat()


def _capped_cell_type() -> type:
    from dmca.evaluation.grid import Cell
    from dmca.sim_world.scenarios import JITTER

    @dataclass(frozen=True)
    class CappedCell(Cell):
        """A grid cell whose episodes stop after ``max_steps`` (quick runs only)."""

        max_steps: int = 500

        def trials(self, trials: int, first_trial: int = 0, jitter: float = JITTER) -> list[Any]:
            return [replace(s, max_steps=min(int(s.max_steps), self.max_steps))
                    for s in super().trials(trials, first_trial, jitter)]

    return CappedCell


def run_plan(plan: GridPlan, specs: list[PolicySpec], out: Path, trials: int, seed: int = 0,
             quick: bool = False, plots: bool = True, max_steps: int | None = None,
             merge: bool = False) -> list[Row]:
    """Run one grid with :mod:`dmca.evaluation.grid` and write it like ``dmca eval`` does; ``max_steps``
    caps the episodes (below the scenarios' 500) for smoke tests."""
    from dmca.evaluation.cli import command_line, run_meta, write_outputs
    from dmca.evaluation.grid import Grid, run_grid

    agents = plan.quick_agents if quick else plan.agents
    folder = out / plan.name
    folder.mkdir(parents=True, exist_ok=True)
    grid = Grid(scenarios=[plan.scenario], agents=list(agents), radii=[plan.radius], policies=specs,
                trials=trials, seed=seed)
    if max_steps is not None:
        capped = _capped_cell_type()
        grid.cells = [capped(c.scenario, c.n_agents, c.radius, c.policy, int(max_steps)) for c in grid.cells]
    ns = argparse.Namespace(
        scenario=plan.scenario, agents=",".join(map(str, agents)),
        radius=None if plan.radius is None else f"{plan.radius:g}", policies=",".join(s.label for s in specs),
        trials=str(trials), seed=str(seed), first_trial="0", jitter=str(grid.jitter), out=str(folder),
        no_plots=not plots)
    command = command_line(ns)
    log(f"== grid {plan.name}: {plan.scenario} N = {','.join(map(str, agents))}, {len(specs)} policies, "
        f"{trials} trials, {len(grid.cells)} cells ==")
    t0 = time.perf_counter()
    results = run_grid(grid, progress=True)
    wall = time.perf_counter() - t0
    write_outputs(results, folder, command, plots=plots, merge=merge)
    meta = run_meta(grid, command, wall, reproduce=True, quick=quick, max_steps_cap=max_steps,
                    created_utc=_utc())
    previous = _load_json(folder / "run.json") if merge else None
    if previous:  # a merged grid keeps the provenance of the runs whose rows it kept
        meta["previous_runs"] = previous.pop("previous_runs", []) + [previous]
    (folder / "run.json").write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
    log(f"== grid {plan.name}: {len(grid.cells)} cells in {wall:.1f} s -> {folder}")
    return [r.row for r in results]


# -- communication analysis ----------------------------------------------------------------------------------
def run_comm(models: list[PolicySpec], out: Path, trials: int, hist_trials: int, seed: int = 0,
             quick: bool = False, plots: bool = True, max_steps: int | None = None) -> dict[str, Any]:
    """Table 4 and Fig. 8 into ``out/comm``; returns a summary (also written as ``comm/comm.json``)."""
    from dmca.evaluation import comm_analysis as ca

    folder = out / COMM_DIR
    folder.mkdir(parents=True, exist_ok=True)
    ns = (2, 4) if quick else ca.TABLE4_NS
    scen = (("circle", 4), ("swap", 4)) if quick else ca.DEFAULT_HIST_SCENARIOS
    log(f"== comm: Table 4 ({', '.join(s.label for s in models)}; N = {','.join(map(str, ns))}, "
        f"{trials} trials) ==")
    t0 = time.perf_counter()
    rows = ca.links_table(models, ns=ns, radius=0.5, trials=trials, seed=seed, max_steps=max_steps)
    ca.write_links(rows, folder, paper=PAPER["table4"])
    t_links = time.perf_counter() - t0
    hists = []
    for m in models:
        log(f"== comm: Fig. 8 histogram for {m.label} ({len(scen)} scenarios x {hist_trials} trials) ==")
        h = ca.link_probability_histogram(m, scen, trials=hist_trials, seed=seed, max_steps=max_steps)
        files = ca.write_histogram(h, folder, plot=plots)
        s = ca.histogram_summary(h)
        s["files"] = [p.name for p in files]
        hists.append(s)
    summary = {"created_utc": _utc(), "quick": quick, "max_steps_cap": max_steps,
               "models": [m.label for m in models],
               "table4_trials": trials, "hist_trials": hist_trials, "seed": seed,
               "hist_scenarios": [f"{a}:{b}" for a, b in scen], "histograms": hists,
               "wall_s": round(time.perf_counter() - t0, 2), "links_wall_s": round(t_links, 2)}
    (folder / "comm.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    return summary


# -- RESULTS.md ----------------------------------------------------------------------------------------------
def _num(v: Cellv, fmt: str) -> str:
    if v is None:
        return "NR"
    if isinstance(v, str):
        return v
    return fmt.format(v)


def _rate(v: Cellv) -> str:
    return _num(v, "{:.2f}")


def _steps(v: Cellv) -> str:
    return str(v) if isinstance(v, int) else _num(v, "{:.1f}")  # the paper's swap table gives whole steps


def _name(label: str) -> str:
    return NAMES.get(label, label)


def _load_json(p: Path) -> Any:
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def target_checks(rows: list[Row], target: dict[str, Any]) -> list[Row]:
    """Pass/fail of each (policy, N) row against the issue-3 target: SR >= target, CR <= 0.01 and (where
    the target gives steps) TTG <= 1.1 x target."""
    out = []
    ns = list(target["ns"])
    for r in rows:
        n = r["n_agents"]
        if n not in ns:
            continue
        i = ns.index(n)
        sr_t = float(target["sr"][i])
        ttg_t = None if target.get("ttg") is None else float(target["ttg"][i])
        sr, cr, ttg = r["success_rate"], r["collision_rate"], r["time_to_goal"]
        ok_sr = sr is not None and sr >= sr_t - 1e-6
        ok_cr = cr is not None and cr <= TARGET_MAX_CR + 1e-6
        ok_t = ttg_t is None or (ttg is not None and ttg <= TARGET_TTG_FACTOR * ttg_t + 1e-6)
        out.append({"policy": r["policy"], "n_agents": n, "success_rate": sr, "collision_rate": cr,
                    "time_to_goal": ttg, "target_sr": sr_t, "target_ttg": ttg_t, "ok_sr": ok_sr,
                    "ok_cr": ok_cr, "ok_ttg": ok_t, "pass": bool(ok_sr and ok_cr and ok_t)})
    return out


def target_markdown(name: str, checks: list[Row]) -> list[str]:
    t = ISSUE3_TARGET[name]
    lines = []
    if t.get("ttg") is None:
        crit = f"SR ≥ target, CR ≤ {TARGET_MAX_CR:.2f} (the issue gives no time to goal for the swap)"
    else:
        crit = f"SR ≥ target, CR ≤ {TARGET_MAX_CR:.2f}, TTG ≤ {TARGET_TTG_FACTOR:g} × target steps"
    lines += [f"Criteria: {crit}.", ""]
    pols = list(dict.fromkeys(c["policy"] for c in checks))
    summ = []
    for p in pols:
        mine = [c for c in checks if c["policy"] == p]
        summ.append(f"{p} {sum(c['pass'] for c in mine)}/{len(mine)}")
    lines += ["Cells passing: " + ", ".join(summ) + ".", ""]
    lines += ["| policy | N | SR | target SR | CR | TTG | target TTG (limit) | pass |",
              "|---|---:|---:|---:|---:|---:|---:|:---:|"]
    for c in checks:
        tt = "-" if c["target_ttg"] is None else (f"{c['target_ttg']:.0f} "
                                                  f"(≤ {TARGET_TTG_FACTOR * c['target_ttg']:.1f})")
        bad = [k for k, ok in (("SR", c["ok_sr"]), ("CR", c["ok_cr"]), ("TTG", c["ok_ttg"])) if not ok]
        verdict = "pass" if c["pass"] else "**FAIL** (" + ", ".join(bad) + ")"
        lines.append(f"| {c['policy']} | {c['n_agents']} | {_rate(c['success_rate'])} | "
                     f"{c['target_sr']:.2f} | {_rate(c['collision_rate'])} | "
                     f"{_steps(c['time_to_goal'])} | {tt} | {verdict} |")
    lines.append("")
    return lines


def paper_comparison(name: str, rows: list[Row]) -> tuple[list[str], list[str]]:
    """The paper-layout table (CR, TTG, SR per N, avg SR) with 'X, paper' and 'X, ours' rows; ours SR cells
    below the paper's are bold. Returns (lines, shortfalls)."""
    paper = PAPER[name]
    ns_p = list(paper["ns"])
    ns = sorted({r["n_agents"] for r in rows}) if rows else ns_p
    by = {(r["policy"], r["n_agents"]): r for r in rows}
    ours_pols = list(dict.fromkeys(r["policy"] for r in rows))
    head = ["", *(f"CR {n}" for n in ns), *(f"TTG {n}" for n in ns), *(f"SR {n}" for n in ns), "Avg SR"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    short: list[str] = []

    def pv(prow: dict[str, Any], key: str, n: int) -> Cellv:
        return prow[key][ns_p.index(n)] if n in ns_p else "-"

    done: set[str] = set()
    order = [*[p for p in paper["rows"] if p in ours_pols], *[p for p in paper["rows"] if p not in ours_pols],
             *[p for p in ours_pols if p not in paper["rows"]]]
    for pol in order:
        if pol in done:
            continue
        done.add(pol)
        prow = paper["rows"].get(pol)
        if prow is not None:
            avg = prow.get("avg_sr")
            lines.append("| " + " | ".join([f"{_name(pol)}, paper", *(_rate(pv(prow, "cr", n)) for n in ns),
                                            *(_steps(pv(prow, "ttg", n)) for n in ns),
                                            *(_rate(pv(prow, "sr", n)) for n in ns),
                                            "-" if avg is None else _rate(avg)]) + " |")
        if pol not in ours_pols:
            continue
        srs, cells_sr = [], []
        for n in ns:
            r = by.get((pol, n))
            if r is None:
                cells_sr.append("-")
                continue
            srs.append(r["success_rate"])
            txt = _rate(r["success_rate"])
            p_sr = pv(prow, "sr", n) if prow is not None else None
            if isinstance(p_sr, (int, float)) and r["success_rate"] < float(p_sr) - 0.005:
                txt = f"**{txt}**"
                short.append(f"{name}, {pol}, N = {n}: SR {r['success_rate']:.2f} < paper {float(p_sr):.2f}")
            cells_sr.append(txt)
        cr = [_rate(by[(pol, n)]["collision_rate"]) if (pol, n) in by else "-" for n in ns]
        tg = [_steps(by[(pol, n)]["time_to_goal"]) if (pol, n) in by else "-" for n in ns]
        avg = _rate(sum(srs) / len(srs)) if srs else "-"
        lines.append("| " + " | ".join([f"{_name(pol)}, ours", *cr, *tg, *cells_sr, avg]) + " |")
    lines.append("")
    return lines, short


def _histogram_lines(comm: dict[str, Any]) -> list[str]:
    lines = []
    for h in comm.get("histograms", []):
        png = [f for f in h.get("files", []) if f.endswith(".png")]
        lines += [f"**{_name(h['model'])}** ({h['samples']} candidate-steps; mean p_link "
                  f"{_rate(h['mean_p'])}, linked (p_link > 0.5) {_rate(h['link_rate'])}):", ""]
        ring = h.get("rings", {})
        if ring:
            lines += ["| candidate distance | samples | mean p_link | linked |", "|---|---:|---:|---:|"]
            for k, v in ring.items():
                lines.append(f"| {k} | {v['samples']} | {_rate(v['mean_p']) if v['samples'] else '-'} | "
                             f"{_rate(v['link_rate']) if v['samples'] else '-'} |")
            lines.append("")
        if png:
            lines += [f"![{h['model']} link histogram]({COMM_DIR}/{png[0]})", ""]
    return lines


def results_markdown(out: Path, header: list[str]) -> tuple[str, dict[str, Any]]:
    """RESULTS.md from the grids and comm analysis found under ``out``; also returns the pass/fail and
    shortfall summary."""
    from dmca.evaluation import comm_analysis as ca
    from dmca.evaluation.tables import paper_table

    lines = list(header)
    grids: dict[str, list[Row]] = {}
    runs: dict[str, dict[str, Any]] = {}
    for p in PLANS:
        rows = _load_json(out / p.name / "results.json")
        if isinstance(rows, list) and rows:
            grids[p.name] = rows
            runs[p.name] = _load_json(out / p.name / "run.json") or {}
    summary: dict[str, Any] = {"targets": {}, "shortfalls": []}

    lines += ["## 1. Issue 3 target (GA3C-CADRL numbers from the issue)", "",
              "Circle r = 0.5 m, N = 4/6/10/20/30: SR 1.00/1.00/1.00/1.00/0.98 in 101/103/126/284/312 steps; "
              "swap N = 4/6/10/20/30: SR 1.00/1.00/1.00/0.95/0.93. Every policy of the grid is checked; the "
              "target is meant for DMCA.", ""]
    for name in ISSUE3_TARGET:
        lines += [f"### {name}", ""]
        if name not in grids:
            lines += ["(not run)", ""]
            continue
        checks = target_checks(grids[name], ISSUE3_TARGET[name])
        summary["targets"][name] = checks
        lines += target_markdown(name, checks)

    lines += ["## 2. Against the paper", "",
              "Rows 'X, paper' are the paper's; 'X, ours' this run's. SR cells of ours below the paper's are "
              "in bold. TTG: mean over the trials in which every agent arrived of the step the last one "
              "arrived (NR: no such trial; NC: the paper's 'not converged'). Policies the paper does not "
              "have (link-rule variants) are ours only.", ""]
    shortfalls: list[str] = []
    for name in ("circle_r0.2", "circle_r0.5", "swap", "selcomm_random"):
        lines += [f"### {name}: {PAPER[name]['table']}", ""]
        if name not in grids:
            lines += ["(not run)", ""]
            continue
        tbl, short = paper_comparison(name, grids[name])
        lines += tbl
        if name == "selcomm_random":
            lines += ["SelComm's NT is its time to goal; ours is the makespan of trials where all arrived "
                      "(the mean arrival step per agent is `agent TTG` in `selcomm_random/results.md`).", ""]
        lines += [f"Details: [`{name}/results.md`]({name}/results.md).", ""]
        shortfalls += short
    summary["shortfalls"] = shortfalls

    lines += ["## 3. Scenarios without paper numbers", ""]
    for p in PLANS:
        if p.name in PAPER or p.name not in grids:
            continue
        rows = grids[p.name]
        lines += [f"### {p.name} ({p.what}; {rows[0]['trials']} trials)", "", paper_table(rows), "",
                  f"Details and plots: [`{p.name}/results.md`]({p.name}/results.md).", ""]
    missing = [p.name for p in PLANS if p.name not in grids]
    if missing:
        lines += [f"Not run: {', '.join(missing)}.", ""]

    lines += ["## 4. Communication (paper Table 4 and Fig. 8)", ""]
    links = _load_json(out / COMM_DIR / "table4_links.json")
    comm = _load_json(out / COMM_DIR / "comm.json") or {}
    if isinstance(links, list) and links:
        lines += ["### Table 4: links made by one agent in the circle", "",
                  ca.links_markdown(links, PAPER["table4"]).rstrip(), "",
                  "The paper estimates broadcast as time to goal x (N - 1) (its Discussion); ours counts "
                  "every step the agent was active, from the same run's positions. Files: "
                  f"[`{COMM_DIR}/table4_links.md`]({COMM_DIR}/table4_links.md), `table4_links.json`.", ""]
    else:
        lines += ["(Table 4 not run: no communicating model.)", ""]
    if comm.get("histograms"):
        lines += ["### Fig. 8: mean link probability over the candidate's ego-frame position", "",
                  f"Scenarios: {', '.join(comm.get('hist_scenarios', []))}, {comm.get('hist_trials')} "
                  "trials each; every candidate (at most 3 agents within 6 m) of every deciding agent at "
                  "every step. x: ahead, towards the agent's goal; y: to its left. The paper observes that "
                  "DMCA-LC links closer neighbours than DMCA.", ""]
        lines += _histogram_lines(comm)

    lines += ["## 5. Provenance", "", "| folder | created (UTC) | trials | cells | wall (s) | policies |",
              "|---|---|---:|---:|---:|---|"]
    for name, meta in runs.items():
        lines.append(f"| [{name}]({name}/results.md) | {meta.get('created_utc', '?')}"
                     f"{' (quick)' if meta.get('quick') else ''} | {meta.get('trials', '?')} | "
                     f"{meta.get('cells', '?')} | {meta.get('wall_s', '?')} | "
                     f"{', '.join(meta.get('policies', []))} |")
    if comm:
        lines.append(f"| [{COMM_DIR}]({COMM_DIR}/table4_links.md) | {comm.get('created_utc', '?')}"
                     f"{' (quick)' if comm.get('quick') else ''} | {comm.get('table4_trials', '?')} | - | "
                     f"{comm.get('wall_s', '?')} | {', '.join(comm.get('models', []))} |")
    lines += ["", "Each grid folder's `run.json` holds the equivalent `dmca eval` command.", ""]
    if shortfalls:
        lines += ["## 6. Shortfalls against the paper (SR below the paper's)", "",
                  *[f"- {s}" for s in shortfalls], ""]
    return "\n".join(lines), summary


# -- command line --------------------------------------------------------------------------------------------
def _csv(text: str | None) -> list[str] | None:
    if text is None:
        return None
    return [t.strip() for t in text.split(",") if t.strip()]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dmca.evaluation.reproduce",
                                description="Regenerate docs/results (issue 3): grids, comm analysis, "
                                            "RESULTS.md.")
    p.add_argument("--out", default="docs/results", help="output folder (default docs/results)")
    p.add_argument("--trials", type=int, default=20, help="trials per cell (default 20, the paper's)")
    p.add_argument("--random-trials", type=int, default=50, help="trials per cell of the random grid (50)")
    p.add_argument("--hist-trials", type=int, default=3,
                   help="trials per scenario of the Fig. 8 histogram (3)")
    p.add_argument("--models", default=",".join(DEFAULT_MODELS),
                   help="learned models (default dmca,dmca-lc,ga3c); missing ones are skipped with a note; "
                        "the first one's link-rule variants (+none, +broadcast, +distance:6) also run")
    p.add_argument("--policies", default=None,
                   help="the exact policy list (overrides --models and the default list), e.g. "
                        "untrained,orca")
    p.add_argument("--grids", default=None,
                   help=f"comma subset of the grids ({', '.join(PLAN_BY_NAME)}), or 'none'")
    p.add_argument("--no-comm", action="store_true", help="skip the communication analysis")
    p.add_argument("--merge", action="store_true",
                   help="keep the rows of other policies already in each grid's results.json")
    p.add_argument("--no-plots", action="store_true", help="no trajectory/success/histogram PNGs")
    p.add_argument("--seed", type=int, default=0, help="policy seed (default 0)")
    p.add_argument("--quick", action="store_true",
                   help="2 trials, small N and episodes of at most 200 steps everywhere (smoke test)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="cap every episode at this many steps (default: the scenarios' 500; --quick: 200)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _main(args, argv)
    except UserError as exc:
        print(f"reproduce: error: {exc}", file=sys.stderr)
        return 2


def _main(args: argparse.Namespace, argv: list[str] | None) -> int:
    t0 = time.perf_counter()
    for flag in ("trials", "random_trials", "hist_trials"):
        if getattr(args, flag) < 1:
            raise UserError(f"--{flag.replace('_', '-')} must be >= 1")
    trials = 2 if args.quick else args.trials
    random_trials = 2 if args.quick else args.random_trials
    hist_trials = 2 if args.quick else args.hist_trials
    max_steps = args.max_steps if args.max_steps is not None else (QUICK_MAX_STEPS if args.quick else None)
    if max_steps is not None and max_steps < 1:
        raise UserError("--max-steps must be >= 1")
    grid_names = _csv(args.grids)
    if grid_names is None:
        plans = list(PLANS)
    elif grid_names == ["none"]:
        plans = []
    else:
        bad = [g for g in grid_names if g not in PLAN_BY_NAME]
        if bad:
            raise UserError(f"--grids: unknown grid {bad[0]!r}; choose from {', '.join(PLAN_BY_NAME)}")
        plans = [PLAN_BY_NAME[g] for g in grid_names]
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot create the folder ({exc.strerror})") from None

    models = _csv(args.models) or []
    choice = choose_policies(models, _csv(args.policies))
    for label, why in choice.skipped:
        log(f"note: skipping {label}: {why}")
    if not choice.specs:
        raise UserError("no policy is available to run")
    log(f"policies: {', '.join(s.label for s in choice.specs)}")

    walls: dict[str, float] = {}
    for plan in plans:
        t = time.perf_counter()
        run_plan(plan, choice.specs, out, random_trials if plan.random_trials else trials, args.seed,
                 args.quick, plots=not args.no_plots, max_steps=max_steps, merge=args.merge)
        walls[plan.name] = time.perf_counter() - t
    if not args.no_comm:
        if choice.communicating:
            t = time.perf_counter()
            run_comm(choice.communicating, out, trials, hist_trials, args.seed, args.quick,
                     plots=not args.no_plots, max_steps=max_steps)
            walls[COMM_DIR] = time.perf_counter() - t
        else:
            log("note: no communicating learned model available: skipping the communication analysis")

    cmd = "python -m dmca.evaluation.reproduce " + " ".join(sys.argv[1:] if argv is None else argv)
    wall = time.perf_counter() - t0
    header = [
        "# Results: DMCA reproduction (issue 3)", "",
        f"Regenerate: `python -m dmca.evaluation.reproduce --out {out}` (this run: `{cmd.strip()}`, "
        f"{_utc()}, {wall:.0f} s on {platform.machine()}, Python {platform.python_version()}). "
        "Paper: the DMCA paper's Tables 2-5 (numbers in `dmca/evaluation/reproduce.py`, `PAPER`); "
        "protocol: DESIGN §5-§6, 500-step limit, start jitter up to 5 cm per trial, policy seed "
        f"{args.seed}.", "",
    ]
    if args.quick:
        header += ["**Quick mode: 2 trials, small N, short episodes; a smoke test, not results.**", ""]
    if max_steps is not None:
        header += [f"Episodes capped at {max_steps} steps (the paper's limit is 500).", ""]
    if plans or (not args.no_comm and choice.communicating):
        header += ["Policies of this run: " + ", ".join(f"`{s.label}`" for s in choice.specs) + ".", ""]
    else:
        header += ["This run only re-assembled RESULTS.md from the folders below (see Provenance).", ""]
    if choice.skipped:
        header += ["Skipped (not available):", "",
                   *[f"- `{label}`: {why}" for label, why in choice.skipped], ""]
    text, summary = results_markdown(out, header)
    notes = out / "NOTES.md"  # hand-written analysis (the gap, what was tried) travels with the tables
    if notes.is_file():
        text = text.rstrip("\n") + "\n\n" + notes.read_text(encoding="utf-8").strip() + "\n"
    (out / "RESULTS.md").write_text(text, encoding="utf-8")
    summary.update({"created_utc": _utc(), "command": cmd.strip(), "quick": args.quick,
                    "wall_s": round(wall, 2),
                    "walls_s": {k: round(v, 2) for k, v in walls.items()},
                    "policies": [s.label for s in choice.specs],
                    "skipped": [{"policy": a, "why": b} for a, b in choice.skipped]})
    (out / "results_summary.json").write_text(json.dumps(summary, indent=1, default=_jsonable) + "\n",
                                              encoding="utf-8")
    log(f"wrote {out / 'RESULTS.md'} ({wall:.1f} s)")
    print(out / "RESULTS.md")
    return 0


def _jsonable(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if hasattr(x, "item"):
        return x.item()
    return str(x)


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["PAPER", "ISSUE3_TARGET", "PLANS", "GridPlan", "choose_policies", "default_policies", "run_plan",
           "run_comm", "target_checks", "paper_comparison", "results_markdown", "main"]
