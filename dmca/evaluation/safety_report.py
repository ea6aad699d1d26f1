"""The safety layer's report: every policy with and without the layer on every suite we report.

::

    python -m dmca.evaluation.safety_report --out docs/results/safety [--trials 20] [--random-trials 20]
        [--families circle_r0.5,swap,...] [--policies dmca,dmca-lc,ga3c] [--quick]

Each family is one grid (``results.json``, ``results.md`` in ``OUT/FAMILY/``, written by the same code as
``dmca eval``), run for every learned policy bare and with ``+safe``, and ORCA. ``OUT/README.md`` then puts
them side by side, per family and policy: success and collision rates without and with the layer,
overrides and ORCA hand-overs per 1000 decisions, and the issue's checks (CR = 0 with the layer; SR at
least the bare policy's and ORCA's - 0.02; at most 50 overrides per 1000 decisions on the circle and swap
cells). Collisions that start inside the horizon at the first tick cannot be avoided by any layer; the
report counts them apart (``first-tick``). Trials are the paper protocol's reported trials
(``--first-trial``, default 0) and the general suite's report split; the layer's defaults were chosen on
the suite's validation split, validation trials (300+) of the paper cells and scenes of our own, never on
these.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dmca.errors import UserError
from dmca.evaluation.cli import run_meta, write_outputs
from dmca.evaluation.grid import Grid, run_grid
from dmca.evaluation.policies import parse_policies
from dmca.evaluation.suite import run_suite, suite_markdown
from dmca.sim_world.scenarios.general import FAMILIES as FAMILIES_GENERAL


@dataclass(frozen=True)
class Family:
    """One grid of the report."""

    name: str
    scenario: str
    agents: tuple[int, ...]
    radius: float | None = None
    random: bool = False
    """Uses ``--random-trials`` (randomised layouts) rather than ``--trials``."""
    paper_cell: bool = False
    """A circle/swap cell: the override budget applies."""
    suite: bool = False
    """The general validation suite (``dmca eval --suite general``, report split), not a grid."""


FAMILIES: tuple[Family, ...] = (
    Family("circle_r0.5", "circle", (4, 6, 10, 20, 30), 0.5, paper_cell=True),
    Family("circle_r0.2", "circle", (4, 6, 10, 20, 30), 0.2, paper_cell=True),
    Family("swap", "swap", (4, 6, 10, 20, 30), 0.5, paper_cell=True),
    Family("random", "random", (2, 4, 6, 8, 10, 20, 30), random=True),
    Family("selcomm_random", "selcomm_random", (8, 16, 24), random=True),
    Family("crossing", "crossing", (2, 4, 6, 8), 0.3, random=True),
    Family("group_swap", "group_swap", (12,)),
    Family("obstacle_swap", "obstacle_swap", (8,)),
    Family("parked_column", "parked_column", (6, 10, 17)),
    Family("formation", "formation", (9, 16)),
    Family("general", "general", (), suite=True),
)
DEFAULT_POLICIES = "dmca,dmca-lc,ga3c,ga3c-cadrl"
"""Learned policies of the report, each bare and with ``+safe``."""
OVERRIDE_BUDGET = 50.0
"""Overrides per 1000 decisions the layer may make on the circle and swap cells (issue: at most 5 %)."""
SR_SLACK = 0.02
"""The layer's success rate may trail ORCA's by this much (issue target)."""


def _pooled(rows: list[dict[str, Any]], suite: bool = False) -> dict[str, float | None]:
    """Agent-weighted means over a family's cells (the suite: each of its families counts once)."""
    w = [1.0 / len(rows) if suite else r["n_agents"] * r["trials"] for r in rows]
    tot = float(sum(w))

    def mean(key: str) -> float | None:
        vals = [r.get(key) for r in rows]
        if any(v is None for v in vals):
            return None
        return sum(v * wi for v, wi in zip(vals, w)) / tot

    pooled = {k: mean(k) for k in ("success_rate", "collision_rate", "stuck_rate", "timeout_rate",
                                   "overrides_per_1000", "fallbacks_per_1000")}
    pooled["first_tick"] = float(sum(r.get("first_tick_collisions", 0) / (r["n_agents"] * r["trials"]) * wi
                                     for r, wi in zip(rows, w))) / tot
    return pooled


def _f(x: float | None, fmt: str = "{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def summary_markdown(by_family: dict[str, list[dict[str, Any]]], learned: list[str], command: str) -> str:
    lines = [
        "# The safety layer under every policy", "",
        f"`{command}`", "",
        "Every learned policy bare and with the safety layer (`+safe`, `dmca/agent/safety.py`, defaults: 2 s "
        "horizon, 0.05 m margin, ORCA hand-over when something static is in the way), ORCA beside them. "
        "Rates are over all agents of all cells of the family (agent-weighted); per-cell tables are in each "
        "family's `results.md`. "
        "Overrides: decisions per 1000 the layer replaced; ORCA: of those, the ones ORCA's command drove. "
        "Checks (issue): with the layer CR = 0; SR >= the bare policy's and >= ORCA's - 0.02; on circle and "
        f"swap cells overrides <= {OVERRIDE_BUDGET:g} per 1000.", "",
        "| family | policy | SR bare | SR +safe | CR bare | CR +safe | stuck / timeout +safe | overrides/1000 "
        "| ORCA/1000 | first-tick CR | ORCA SR | checks |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    misses: list[str] = []
    for fam in FAMILIES:
        rows = by_family.get(fam.name)
        if not rows:
            continue
        orca = _pooled([r for r in rows if r["policy"] == "orca"], fam.suite)
        for pol in learned:
            bare = [r for r in rows if r["policy"] == pol]
            safe = [r for r in rows if r["policy"] == f"{pol}+safe"]
            if not bare or not safe:
                continue
            b, s = _pooled(bare, fam.suite), _pooled(safe, fam.suite)
            fails = []
            if s["collision_rate"] - s["first_tick"] > 1e-12:
                fails.append("CR")
            if s["success_rate"] + 1e-9 < b["success_rate"]:
                fails.append("SR < bare")
            if orca["success_rate"] is not None and s["success_rate"] + 1e-9 < orca["success_rate"] - SR_SLACK:
                fails.append("SR < ORCA - 0.02")
            if fam.paper_cell and pol == "dmca" and (s["overrides_per_1000"] or 0.0) > OVERRIDE_BUDGET:
                fails.append("overrides")
            misses += [f"{fam.name} {pol}+safe: {f}" for f in fails]
            lines.append(
                f"| {fam.name} | {pol} | {_f(b['success_rate'])} | {_f(s['success_rate'])} | "
                f"{_f(b['collision_rate'])} | {_f(s['collision_rate'])} | "
                f"{_f(s['stuck_rate'])} / {_f(s['timeout_rate'])} | {_f(s['overrides_per_1000'], '{:.1f}')} | "
                f"{_f(s['fallbacks_per_1000'], '{:.1f}')} | {_f(s['first_tick'], '{:.3f}')} | "
                f"{_f(orca['success_rate'])} | "
                f"{'ok' if not fails else ', '.join(fails)} |")
    suite_rows = by_family.get("general")
    if suite_rows:
        lines += ["", "## The general suite per family (report split)", "",
                  "Success / collision rate per family of `dmca eval --suite general --split report`; the "
                  "`general` line above is the mean over its families.", ""]
        pols = [p for p in dict.fromkeys(r["policy"] for r in suite_rows)]
        lines += ["| family | " + " | ".join(pols) + " |", "|---|" + "---:|" * len(pols)]
        by = {(r["family"], r["policy"]): r for r in suite_rows}
        for f in dict.fromkeys(r["family"] for r in suite_rows):
            lines.append(f"| {f} | " + " | ".join(
                f"{by[f, p]['success_rate']:.2f} / {by[f, p]['collision_rate']:.2f}" if (f, p) in by else "-"
                for p in pols) + " |")
            for p in pols:
                r = by.get((f, p))
                if r and p.endswith("+safe") and r["collision_rate"] * r["n_agents"] * r["trials"] > \
                        r.get("first_tick_collisions", 0) + 1e-9:
                    misses.append(f"general/{f} {p}: CR {r['collision_rate']:.3f}")
    lines += ["", "## Checks missed", ""]
    lines += [f"* {m}" for m in misses] or ["* none"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dmca.evaluation.safety_report", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output folder (docs/results/safety)")
    ap.add_argument("--trials", type=int, default=20, help="trials per cell of fixed layouts (default 20)")
    ap.add_argument("--random-trials", type=int, default=20, help="trials per cell of randomised layouts (20)")
    ap.add_argument("--general-trials", type=int, default=10, help="scenes per family of the general suite (10)")
    ap.add_argument("--first-trial", type=int, default=0, help="first trial id (default 0: the reported ones)")
    ap.add_argument("--families", default=",".join(f.name for f in FAMILIES), help="comma list of families")
    ap.add_argument("--policies", default=DEFAULT_POLICIES,
                    help="learned policies, each bare and +safe (rows of other policies already in OUT are kept)")
    ap.add_argument("--quick", action="store_true", help="2 trials, smallest two N per family (a smoke test)")
    args = ap.parse_args(argv)
    try:
        names = [t.strip() for t in args.families.split(",") if t.strip()]
        known = {f.name: f for f in FAMILIES}
        bad = [n for n in names if n not in known]
        if bad:
            raise UserError(f"unknown family {bad[0]!r}; choose from: {', '.join(known)}")
        learned = [t.strip() for t in args.policies.split(",") if t.strip()]
        specs = parse_policies(",".join([*(x for p in learned for x in (p, f"{p}+safe")), "orca"]))
        if min(args.trials, args.random_trials, args.general_trials) < 1 or args.first_trial < 0:
            raise UserError("--trials, --random-trials and --general-trials must be >= 1, --first-trial >= 0")
    except UserError as e:
        print(f"safety_report: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    command = "python -m dmca.evaluation.safety_report " + " ".join(argv if argv is not None else sys.argv[1:])
    by_family: dict[str, list[dict[str, Any]]] = {}
    for name in names:
        fam = known[name]
        if fam.suite:
            trials = 2 if args.quick else args.general_trials
            print(f"[safety] {name}: {len(FAMILIES_GENERAL)} families x {len(specs)} policies x {trials} scenes",
                  file=sys.stderr, flush=True)
            rows = [r.row for r in run_suite(specs, split="report", trials=trials)]
            fdir = out / name
            fdir.mkdir(parents=True, exist_ok=True)
            if (fdir / "results.json").is_file():  # keep the rows of policies this run did not evaluate
                mine = {r["policy"] for r in rows}
                old = json.loads((fdir / "results.json").read_text(encoding="utf-8"))
                rows = [r for r in old if r["policy"] not in mine] + rows
            (fdir / "results.json").write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")
            (fdir / "results.md").write_text(suite_markdown(rows, f"{command} (family {name})"), encoding="utf-8")
            by_family[name] = rows
            continue
        trials = 2 if args.quick else (args.random_trials if fam.random else args.trials)
        agents = fam.agents[:2] if args.quick else fam.agents
        grid = Grid(scenarios=[fam.scenario], agents=list(agents), radii=[fam.radius], policies=specs,
                    trials=trials, first_trial=args.first_trial)
        t0 = time.perf_counter()
        print(f"[safety] {name}: {len(grid.cells)} cells x {trials} trials", file=sys.stderr, flush=True)
        results = run_grid(grid, progress=True)
        fdir = out / name
        fdir.mkdir(parents=True, exist_ok=True)
        write_outputs(results, fdir, f"{command} (family {name})", plots=False, merge=True)
        (fdir / "run.json").write_text(json.dumps(run_meta(grid, command, time.perf_counter() - t0), indent=1)
                                       + "\n", encoding="utf-8")
        by_family[name] = [r.row for r in results]
    # the summary covers every family on disk, so a later --families run refreshes one and the report
    for fam in FAMILIES:
        f = out / fam.name / "results.json"
        if fam.name not in by_family and f.is_file():
            by_family[fam.name] = json.loads(f.read_text(encoding="utf-8"))
    # every learned policy on disk with its +safe twin, this run's first
    on_disk = [r["policy"] for rows in by_family.values() for r in rows]
    learned += [p for p in dict.fromkeys(on_disk) if f"{p}+safe" in on_disk and p not in learned]
    order = DEFAULT_POLICIES.split(",")
    learned.sort(key=lambda p: order.index(p) if p in order else len(order))
    (out / "README.md").write_text(summary_markdown(by_family, learned, command), encoding="utf-8")
    print(f"wrote {out / 'README.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
