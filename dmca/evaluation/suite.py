"""The general validation suite (``dmca eval --suite general``, DESIGN §5, issue 31 item 2).

Every family of :mod:`dmca.sim_world.scenarios.general` (12 of them: mixed radii in [0.2, 0.5] m and
``v_pref`` in [0.5, 1.5] m/s, N from 2 to 30, with and without obstacles) is run on ``trials`` fixed seeds of a
split; each (family, policy) is one batched engine run (all its scenes at once) and one results row with the
grid's columns (:func:`dmca.evaluation.grid.make_row`).

Seeds (scene ``k`` of a split is ``general.scene(family, first_seed + k)``; each family draws from its own
random stream, so the same seed in two families gives unrelated scenes):

==============  =========================  ===============================================================
split           seeds                      use
==============  =========================  ===============================================================
training        0 .. 999 999               training's scene generator (``general.TRAINING_SEEDS``)
validation      1 000 000 .. 1 009 999     checkpoint selection, tuning, ``dmca eval --suite general``
report          2 000 000 .. 2 009 999     reported tables only (``--split report``); never select on it
==============  =========================  ===============================================================

``--trials K`` takes the first K seeds of the split (default 10, at most 10 000), so a longer run extends a
shorter one. The policy seed (``--seed``, default 0) is the same for every family, as in the grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, TextIO

from dmca.agent.policy import Policy
from dmca.errors import UserError
from dmca.evaluation.grid import Cell, Progress, first_tick_collisions, make_row, run_scenes
from dmca.evaluation.policies import PolicySpec, make_policy
from dmca.sim_world.engine import run_episodes
from dmca.sim_world.metrics import TrialMetrics
from dmca.sim_world.scenario import Scenario
from dmca.sim_world.scenarios.general import FAMILIES, TRAINING_SEEDS, get_family, scene

SUITES = ("general",)
SPLIT_SIZE = 10_000
SPLITS: dict[str, range] = {
    "validation": range(1_000_000, 1_000_000 + SPLIT_SIZE),
    "report": range(2_000_000, 2_000_000 + SPLIT_SIZE),
}
"""The suite's seed ranges; disjoint from each other and from ``TRAINING_SEEDS``."""
DEFAULT_SPLIT = "validation"
DEFAULT_TRIALS = 10
MEAN_LABEL = "mean over families"

for _a, _b in ((SPLITS["validation"], SPLITS["report"]), (SPLITS["validation"], TRAINING_SEEDS),
               (SPLITS["report"], TRAINING_SEEDS)):
    assert _a.start >= _b.stop or _b.start >= _a.stop, "suite seed ranges overlap"


def split_seeds(split: str, trials: int) -> list[int]:
    """The first ``trials`` seeds of ``split``."""
    if split not in SPLITS:
        raise UserError(f"--split: unknown split {split!r}; choose one of: {', '.join(SPLITS)}")
    if not 1 <= trials <= SPLIT_SIZE:
        raise UserError(f"--trials must be in 1..{SPLIT_SIZE} for the suite, got {trials}")
    return list(SPLITS[split][:trials])


def parse_families(text: str | None) -> list[str]:
    """'circle,swap' -> ['circle', 'swap'] (None: every family)."""
    if text is None:
        return list(FAMILIES)
    out = []
    for t in text.split(","):
        name = t.strip()
        get_family(name)  # raises for unknown names
        if name not in out:
            out.append(name)
    return out


def suite_scenes(family: str, split: str, trials: int) -> list[Scenario]:
    """The family's scenes of the split (deterministic)."""
    return [scene(family, s) for s in split_seeds(split, trials)]


@dataclass
class FamilyResult:
    family: str
    policy: str
    row: dict[str, Any]
    trial_metrics: list[TrialMetrics]


def family_row(family: str, spec: PolicySpec, scens: list[Scenario], metrics: list[TrialMetrics],
               seed: int, split: str, wall_s: float) -> dict[str, Any]:
    """The results.json row of one (family, policy): the grid's columns (N is the mean over the scenes, the
    radius None: mixed) plus the suite's own (``family``, ``split``, seeds, N range, obstacles)."""
    seeds = split_seeds(split, len(scens))
    row = make_row(Cell(f"general/{family}", None, None, spec), scens[0], metrics, seed, seeds[0], wall_s)
    ns = [s.n_agents for s in scens]
    row.update({
        "n_agents": round(sum(ns) / len(ns), 2),
        "agent_radius": None,
        "max_steps": max(s.max_steps for s in scens),
        "n_obstacles": round(sum(s.n_obstacles for s in scens) / len(scens), 2),
        "scenario_source": f"suite general, split {split}",
        "suite": "general",
        "family": family,
        "split": split,
        "seeds": [seeds[0], seeds[-1]],
        "n_agents_min": min(ns),
        "n_agents_max": max(ns),
    })
    return row


def run_family(family: str, spec: PolicySpec, policy: Policy, split: str, trials: int, seed: int = 0,
               progress: Progress | None = None) -> FamilyResult:
    """One (family, policy): the family's ``trials`` scenes of ``split`` as one batched engine run."""
    scens = suite_scenes(family, split, trials)
    records, metrics, wall = run_scenes(scens, policy, seed, progress)
    row = family_row(family, spec, scens, metrics, seed, split, wall)
    row["first_tick_collisions"] = first_tick_collisions(records)
    return FamilyResult(family, spec.label, row, metrics)


def run_suite(policies: list[PolicySpec], split: str = DEFAULT_SPLIT, trials: int = DEFAULT_TRIALS,
              seed: int = 0, families: list[str] | None = None, progress: bool = True,
              stream: TextIO | None = None) -> list[FamilyResult]:
    """Every (family, policy), policies built once each (and warmed up for two steps, so one-off costs do
    not count in the first family's wall time)."""
    families = list(FAMILIES) if families is None else families
    split_seeds(split, trials)  # check the arguments before anything runs
    bar = Progress(len(families) * len(policies), stream, enabled=progress)
    out = []
    for spec in policies:
        policy = make_policy(spec)
        run_episodes([replace(scene(families[0], SPLITS[split][0]), max_steps=2)], policy, seed=0)
        for fam in families:
            bar.start(f"general/{fam} {spec.label}")
            res = run_family(fam, spec, policy, split, trials, seed, bar)
            r = res.row
            bar.finish_cell(f"SR {r['success_rate']:.2f} CR {r['collision_rate']:.2f} "
                            f"stuck {r['stuck_rate']:.2f} N {r['n_agents_min']}-{r['n_agents_max']}")
            out.append(res)
    return out


MEAN_KEYS = ("success_rate", "collision_rate", "stuck_rate", "timeout_rate", "time_to_goal", "makespan",
             "path_length", "links_per_agent", "agent_time_to_goal", "overrides_per_1000",
             "fallbacks_per_1000")


def mean_over_families(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per policy, the unweighted mean over families of each metric (families where it is None, e.g. time
    to goal "NR", are left out of that metric's mean; ``families_with_value`` says how many counted)."""
    out = []
    for pol in dict.fromkeys(r["policy"] for r in rows):
        mine = [r for r in rows if r["policy"] == pol]
        m: dict[str, Any] = {"policy": pol, "family": MEAN_LABEL, "families": len(mine),
                             "trials": sum(r["trials"] for r in mine)}
        counted = {}
        for k in MEAN_KEYS:
            vals = [r[k] for r in mine if r.get(k) is not None and math.isfinite(r[k])]
            m[k] = round(sum(vals) / len(vals), 6) if vals else None
            counted[k] = len(vals)
        m["families_with_value"] = counted
        m["wall_s"] = round(sum(r["wall_s"] for r in mine), 3)
        out.append(m)
    return out


def _rate(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def suite_markdown(rows: list[dict[str, Any]], command: str | None = None) -> str:
    """results.md: the SR / CR summary (families x policies, with the mean over families), then per family
    the grid's detail columns, one row per policy, then the mean-over-families details."""
    from dmca.evaluation.tables import DETAIL_COLUMNS

    pols = list(dict.fromkeys(r["policy"] for r in rows))
    fams = list(dict.fromkeys(r["family"] for r in rows))
    by = {(r["family"], r["policy"]): r for r in rows}
    means = {m["policy"]: m for m in mean_over_families(rows)}
    splits = sorted({r["split"] for r in rows})
    trials = sorted({r["trials"] for r in rows})
    seeds = sorted({tuple(r["seeds"]) for r in rows})
    out = ["# General validation suite", ""]
    if command:
        out += [f"`{command}`", ""]
    out += [
        f"Split {'/'.join(splits)}: seeds {', '.join(f'{a}..{b}' for a, b in seeds)} of every family "
        f"({'/'.join(map(str, trials))} scenes per family; `dmca/evaluation/suite.py`). Families: "
        "`dmca/sim_world/scenarios/general.py` (`dmca scenario suite`); per robot radius U[0.2, 0.5] m and "
        "v_pref U[0.5, 1.5] m/s; step limit max(500, 3 x the slowest robot's straight-line time).",
        "",
        "SR: fraction of robots at their goal without collision (parked robots count, they start on their "
        "goals). CR: fraction that collided. Stuck: moved less than 0.1 m in the last 5 s; timeout: still "
        "moving at the limit. TTG: mean over the scenes where every robot arrived of the step the last one "
        "arrived (NR: none). Definitions: `dmca/sim_world/metrics.py`. The mean over families is unweighted "
        "(each family counts once, whatever its N).",
        "",
        "## SR / CR per family",
        "",
    ]
    head = ["family", "N", "obstacles"] + [f"{p} SR / CR" for p in pols]
    out += ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 3 + ["---:"] * len(pols)) + "|"]
    for f in fams:
        any_row = next(r for r in rows if r["family"] == f)
        cells = [f"{_rate(by[f, p]['success_rate'])} / {_rate(by[f, p]['collision_rate'])}"
                 if (f, p) in by else "-" for p in pols]
        out.append("| " + " | ".join([f, f"{any_row['n_agents_min']}-{any_row['n_agents_max']}",
                                      "yes" if any_row["n_obstacles"] else "no", *cells]) + " |")
    cells = [f"**{_rate(means[p]['success_rate'])} / {_rate(means[p]['collision_rate'])}**" for p in pols]
    out += ["| " + " | ".join([f"**{MEAN_LABEL}**", "", "", *cells]) + " |", ""]
    cols = [c for c in DETAIL_COLUMNS if c[0] != "n_agents"]
    head = [h for _, h, _ in cols]
    table_head = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for f in fams:
        grp = [by[f, p] for p in pols if (f, p) in by]
        r0 = grp[0]
        out += [f"## {f} (N {r0['n_agents_min']}-{r0['n_agents_max']}, mean {r0['n_agents']:g}; "
                f"{r0['trials']} scenes; mean {r0['n_obstacles']:g} obstacle disks; limit <= {r0['max_steps']} "
                "steps)", "", *table_head]
        out += ["| " + " | ".join(fn(r.get(k)) for k, _, fn in cols) + " |" for r in grp]
        out.append("")
    out += [f"## {MEAN_LABEL}", "", *table_head]
    for p in pols:
        m = means[p]
        out.append("| " + " | ".join(fn(m.get(k)) if k != "trials_all_arrived" else "-" for k, _, fn in cols)
                   + " |")
    out.append("")
    return "\n".join(out)


__all__ = ["SUITES", "SPLITS", "SPLIT_SIZE", "DEFAULT_SPLIT", "DEFAULT_TRIALS", "FamilyResult", "run_suite",
           "run_family", "suite_scenes", "split_seeds", "parse_families", "mean_over_families",
           "suite_markdown", "family_row"]
