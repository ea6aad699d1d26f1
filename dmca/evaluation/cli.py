"""``dmca eval``: run an evaluation grid and write ``results.json``, ``results.md``, ``run.json`` and plots.

Example (paper Table 2 baselines)::

    dmca eval --scenario circle --agents 4,6,10,20,30 --radius 0.2,0.5 --policies orca,bvc \\
        --trials 20 --out docs/results/circle_baselines

``--scenario`` takes comma-separated built-in names (``dmca scenario list``) and/or scenario JSON files
(for a file, ``--agents`` and ``--radius`` are ignored). ``--policies`` takes comma-separated policy specs
(``orca``, ``bvc``, ``straight``, ``dmca``, ``dmca-lc``, ``ga3c``, a model path; learned ones optionally
``+none``, ``+broadcast``, ``+distance:D``; any policy ``+safe`` last, for the safety layer).

``--suite general`` runs the general validation suite instead of a grid (:mod:`dmca.evaluation.suite`)::

    dmca eval --suite general --split validation --trials 10 --policies orca,dmca --out out/general

``--suite`` and ``--scenario`` exclude each other; with ``--suite``, ``--agents``, ``--radius``,
``--first-trial`` and ``--jitter`` do not apply (the families draw their own sizes), and ``--split`` and
``--families`` apply only to it. A bad combination is a one-line error (exit code 2).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from dmca.errors import UserError
from dmca.evaluation.grid import CellResult, Grid, is_scenario_file, run_grid
from dmca.evaluation.policies import parse_policies
from dmca.sim_world.scenarios import get_spec


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default=None,
                   help="comma list of scenario names (dmca scenario list) and/or scenario .json files")
    p.add_argument("--suite", default=None,
                   help="run a validation suite instead of a grid: general (every family of dmca scenario "
                        "suite on fixed seeds); excludes --scenario")
    p.add_argument("--split", default=None,
                   help="suite seeds: validation (default; select checkpoints on it) or report (reported "
                        "tables only)")
    p.add_argument("--families", default=None,
                   help="suite only: comma list of families (default: all; dmca scenario suite lists them)")
    p.add_argument("--agents", default=None,
                   help="comma list of agent counts, e.g. 4,6,10,20,30 (default: the scenario's default; "
                        "ignored for files)")
    p.add_argument("--radius", default=None,
                   help="comma list of agent radii in metres, e.g. 0.2,0.5 (default: the scenario's)")
    p.add_argument("--policies", default="orca",
                   help="comma list of policies: orca, bvc, straight, dmca, dmca-lc, ga3c or a model path; "
                        "learned ones take a link rule: dmca+none, dmca+broadcast, dmca+distance:6; any takes "
                        "+safe last for the safety layer: dmca+safe, dmca+none+safe (default: orca)")
    p.add_argument("--trials", default=None,
                   help="trials per cell (default 20; the paper uses 20, 50 for random); with --suite, "
                        "scenes per family (default 10)")
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument("--seed", default="0", help="policy seed, the same for every cell (default 0)")
    p.add_argument("--first-trial", default=None,
                   help="id of the first trial (trial k jitters starts with seed k; default 0)")
    p.add_argument("--jitter", default=None,
                   help="start jitter bound in metres per trial (default 0.05; 0: exact layouts)")
    p.add_argument("--no-plots", action="store_true", help="skip the plots")
    p.add_argument("--quiet", action="store_true", help="no progress output on stderr")
    p.add_argument("--record", default=None, metavar="DIR",
                   help="write one MCAP recording per trial to DIR/<cell>/trial_<k>.mcap (opens in Foxglove)")


def _int(text: str, flag: str, minimum: int) -> int:
    try:
        v = int(text.strip())
    except ValueError:
        raise UserError(f"{flag}: {text.strip()!r} is not an integer") from None
    if v < minimum:
        raise UserError(f"{flag} must be >= {minimum}, got {v}")
    return v


def _float(text: str, flag: str) -> float:
    try:
        return float(text.strip())
    except ValueError:
        raise UserError(f"{flag}: {text.strip()!r} is not a number") from None


def parse_agent_counts(text: str | None, flag: str = "--agents") -> list[int | None]:
    """'4,6,10' -> [4, 6, 10] (duplicates dropped; None: the scenario's default count)."""
    if text is None:
        return [None]
    out: list[int | None] = []
    for t in text.split(","):
        try:
            v = int(t.strip())
        except ValueError:
            raise UserError(f"{flag}: {t.strip()!r} is not an integer; give a list like 4,6,10") from None
        if v < 1:
            raise UserError(f"{flag}: agent counts must be >= 1, got {v}")
        if v not in out:
            out.append(v)
    return out


def parse_trial_range(text: str, flag: str = "--trials") -> range:
    """'300-305' -> range(300, 306); a single number is a one-trial range."""
    first, _, last = text.strip().partition("-")
    try:
        lo, hi = int(first), int(last or first)
    except ValueError:
        raise UserError(f"{flag} must be FIRST-LAST (e.g. 300-305), got {text!r}") from None
    if lo < 0 or hi < lo:
        raise UserError(f"{flag} must be FIRST-LAST with 0 <= FIRST <= LAST, got {text!r}")
    return range(lo, hi + 1)


def _float_list(text: str | None, flag: str) -> list[float | None]:
    if text is None:
        return [None]
    out: list[float | None] = []
    for t in text.split(","):
        try:
            v = float(t.strip())
        except ValueError:
            raise UserError(f"{flag}: {t.strip()!r} is not a number; give a list like 0.2,0.5") from None
        if not math.isfinite(v) or v <= 0.0:
            raise UserError(f"{flag}: radii must be positive metres, got {t.strip()}")
        if v not in out:
            out.append(v)
    return out


def _scenarios(text: str) -> list[str]:
    out = []
    for t in text.split(","):
        t = t.strip()
        if not t:
            raise UserError("--scenario: empty entry; give names like circle,swap or .json files")
        if not is_scenario_file(t):
            get_spec(t)  # raises for unknown names
        out.append(t)
    return out


def build_grid(args: argparse.Namespace) -> Grid:
    return Grid(
        scenarios=_scenarios(args.scenario),
        agents=parse_agent_counts(args.agents, "--agents"),
        radii=_float_list(args.radius, "--radius"),
        policies=parse_policies(args.policies),
        trials=_int(args.trials, "--trials", 1),
        seed=_int(args.seed, "--seed", 0),
        first_trial=_int(args.first_trial, "--first-trial", 0),
        jitter=_float(args.jitter, "--jitter"),
    )


def write_outputs(results: list[CellResult], out: Path, command: str, plots: bool = True,
                  merge: bool = False) -> list[Path]:
    """results.json (list of rows), results.md (paper layout) and, with ``plots``, plots/*.png.

    With ``merge``, rows already in ``out/results.json`` for policies this run did not evaluate are kept
    (so a grid can be filled in policy by policy)."""
    from dmca.evaluation.tables import groups, results_markdown

    rows = [r.row for r in results]
    if merge and (out / "results.json").is_file():
        mine = {r["policy"] for r in rows}
        old = json.loads((out / "results.json").read_text(encoding="utf-8"))
        rows = [r for r in old if r.get("policy") not in mine] + rows
    written = [out / "results.json", out / "results.md"]
    (out / "results.json").write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")
    (out / "results.md").write_text(results_markdown(rows, command=command), encoding="utf-8")
    if not plots:
        return written
    from dmca.evaluation.plots import plot_success, plot_trajectories, slug

    pdir = out / "plots"
    pdir.mkdir(exist_ok=True)
    for scen, rad, grp in groups(rows):
        rtag = "rmixed" if rad is None else f"r{rad:g}"
        written.append(plot_success(grp, pdir / f"success_{slug(scen)}_{rtag}.png",
                                    f"{scen}, {'mixed radii' if rad is None else f'r = {rad:g} m'}"))
        sub = [res for res in results if res.row["scenario"] == scen and res.row["agent_radius"] == rad]
        for pol in dict.fromkeys(res.row["policy"] for res in sub):
            mine = [res for res in sub if res.row["policy"] == pol]
            big = max(mine, key=lambda res: res.row["n_agents"])
            n = big.row["n_agents"]
            written.append(plot_trajectories(
                big.first_record, pdir / f"traj_{slug(scen)}_{slug(pol)}_n{n}_{rtag}.png",
                f"{scen}, {pol}, N = {n}, {rtag.replace('r', 'r = ', 1)} (trial {big.row['first_trial']})"))
    return written


def run_meta(grid: Any, command: str, wall: float, **extra: Any) -> dict[str, Any]:
    """What ``run.json`` records of a grid run (``extra`` keys come first)."""
    return {
        "command": command,
        **extra,
        "scenarios": grid.scenarios,
        "agents": grid.agents,
        "radii": grid.radii,
        "policies": [p.label for p in grid.policies],
        "trials": grid.trials,
        "seed": grid.seed,
        "first_trial": grid.first_trial,
        "jitter": grid.jitter,
        "cells": len(grid.cells),
        "wall_s": round(wall, 2),
        "python": platform.python_version(),
        "machine": platform.machine(),
    }


def command_line(args: argparse.Namespace) -> str:
    """The command that reproduces this run (for results.md and run.json)."""
    parts = ["dmca", "eval", "--scenario", args.scenario]
    for flag, val in (("--agents", args.agents), ("--radius", args.radius), ("--policies", args.policies),
                      ("--trials", args.trials), ("--seed", args.seed), ("--first-trial", args.first_trial),
                      ("--jitter", args.jitter)):
        if val is not None:
            parts += [flag, str(val)]
    parts += ["--out", str(args.out)]
    if args.no_plots:
        parts.append("--no-plots")
    return " ".join(shlex.quote(p) for p in parts)


GRID_DEFAULTS = {"trials": "20", "first_trial": "0", "jitter": "0.05"}
GRID_ONLY = (("agents", "--agents"), ("radius", "--radius"), ("first_trial", "--first-trial"),
             ("jitter", "--jitter"))
SUITE_ONLY = (("split", "--split"), ("families", "--families"))


def check_mode(args: argparse.Namespace) -> str:
    """'grid' or 'suite'; a bad combination of flags is a one-line :class:`UserError`."""
    if args.suite is not None and args.scenario is not None:
        raise UserError("--suite and --scenario exclude each other; give one of them")
    if args.suite is None and args.scenario is None:
        raise UserError("give --scenario NAMES (a grid) or --suite general (the validation suite)")
    if args.suite is None:
        for key, flag in SUITE_ONLY:
            if getattr(args, key) is not None:
                raise UserError(f"{flag} applies only to --suite; drop it or use --suite general")
        return "grid"
    from dmca.evaluation.suite import SUITES

    if args.suite not in SUITES:
        raise UserError(f"--suite: unknown suite {args.suite!r}; choose one of: {', '.join(SUITES)}")
    for key, flag in GRID_ONLY:
        if getattr(args, key) is not None:
            raise UserError(f"{flag} does not apply to --suite (the families draw their own scenes); drop it")
    return "suite"


def suite_command_line(args: argparse.Namespace, split: str, trials: int) -> str:
    parts = ["dmca", "eval", "--suite", args.suite, "--split", split, "--trials", str(trials)]
    if args.families is not None:
        parts += ["--families", args.families]
    parts += ["--policies", args.policies, "--seed", str(args.seed), "--out", str(args.out)]
    return " ".join(shlex.quote(p) for p in parts)


def run_suite_cli(args: argparse.Namespace) -> int:
    from dmca.evaluation.suite import (
        DEFAULT_SPLIT,
        DEFAULT_TRIALS,
        SPLITS,
        mean_over_families,
        parse_families,
        run_suite,
        split_seeds,
        suite_markdown,
    )

    split = DEFAULT_SPLIT if args.split is None else args.split.strip()
    trials = DEFAULT_TRIALS if args.trials is None else _int(args.trials, "--trials", 1)
    split_seeds(split, trials)
    families = parse_families(args.families)
    policies = parse_policies(args.policies)
    seed = _int(args.seed, "--seed", 0)
    out = _out_dir(args.out)
    command = suite_command_line(args, split, trials)
    t0 = time.perf_counter()
    results = run_suite(policies, split, trials, seed, families, progress=not args.quiet)
    wall = time.perf_counter() - t0
    rows = [r.row for r in results]
    (out / "results.json").write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")
    (out / "results.md").write_text(suite_markdown(rows, command), encoding="utf-8")
    meta = {"command": command, "suite": args.suite, "split": split,
            "seeds": [SPLITS[split][0], SPLITS[split][trials - 1]], "trials": trials, "families": families,
            "policies": [p.label for p in policies], "seed": seed, "wall_s": round(wall, 2),
            "mean_over_families": mean_over_families(rows), "python": platform.python_version(),
            "machine": platform.machine()}
    (out / "run.json").write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
    print(f"{len(rows)} (family, policy) rows in {wall:.1f} s; wrote {out / 'results.json'}, "
          f"{out / 'results.md'}")
    return 0


def _out_dir(path: str) -> Path:
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot create the folder ({exc.strerror})") from None
    return out


def run(args: argparse.Namespace) -> int:
    if check_mode(args) == "suite":
        return run_suite_cli(args)
    for key, default in GRID_DEFAULTS.items():
        if getattr(args, key) is None:
            setattr(args, key, default)
    grid = build_grid(args)
    if args.agents is not None and all(is_scenario_file(s) for s in grid.scenarios):
        print("dmca eval: note: --agents/--radius are ignored for scenario files", file=sys.stderr)
    out = _out_dir(args.out)
    command = command_line(args)
    record = Path(args.record) if args.record else None
    if record is not None:
        try:
            record.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"--record {record}: cannot create the folder ({exc.strerror})") from None
    t0 = time.perf_counter()
    results = run_grid(grid, progress=not args.quiet, record_dir=record)
    wall = time.perf_counter() - t0
    written = write_outputs(results, out, command, plots=not args.no_plots)
    meta = run_meta(grid, command, wall)
    (out / "run.json").write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
    print(f"{len(grid.cells)} cells in {wall:.1f} s; wrote {', '.join(str(p) for p in written[:2])}"
          + (f" and {len(written) - 2} plots" if len(written) > 2 else ""))
    if record is not None:
        print(f"recordings: {sum(1 for _ in record.rglob('trial_*.mcap'))} MCAP files in {record}")
    return 0
