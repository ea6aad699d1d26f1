"""Model selection on held-out trials: score training checkpoints on a selection set and name the best.

The trainer's in-loop validation (14 episodes, trials 100-101) is noisy: its success swings by +-0.1 between
neighbouring checkpoints. This scores every checkpoint given on a larger set of its own (trials 300-301,
disjoint from validation and from the reported trials 0-19): circle r = 0.5 and swap at N = 4 ... 30, dense
circle r = 0.2 and random. Score = mean over cells of (success - collision). Each cell also keeps its
makespan (the evaluation's time to goal), and each checkpoint the number of the issue's ten target cells
(circle r = 0.5 and swap at N = 4 ... 30: SR, CR and, for the circle, time to goal) it passes on these trials,
``target_cells``. Results are cached per file in the output JSON, so it can be re-run as new checkpoints
appear.

``--cells selection16`` adds the crossing scenario at N = 2, 4, 6, 8 (r = 0.3) to the selection cells (stage
16's rule). ``--cells selection36`` adds the obstacle swap (N = 8) and the parked column (N = 17) to those (stage 36's
rule). ``--cells table4`` scores the small circles of the paper's Table 4 instead (r = 0.5, N = 2, 4,
6): a held-out replica of the links comparison in RESULTS.md (reported on trials 0-19), to compare the link rates of
``dmca`` and ``dmca-lc`` candidates without looking at the reported trials.

Usage: .venv/bin/python scripts/select_checkpoint.py --out runs/selection.json CKPT [CKPT ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from dmca.errors import UserError
from dmca.evaluation.cli import parse_trial_range
from dmca.evaluation.reproduce import ISSUE3_TARGET, target_checks
from dmca.sim_world.scenarios import build
from dmca.training.model import load_checkpoint
from dmca.training.rollout import evaluate_greedy

TRIALS = (300, 301)
STAGE3_START = 130
"""Stage 3 (configs/dmca-stage3.toml) starts from stage 2's iteration 130; its checkpoints plot after it."""
CELLS = ([("circle", n, 0.5) for n in (4, 6, 10, 20, 30)] + [("swap", n, 0.5) for n in (4, 6, 10, 20, 30)]
         + [("circle", n, 0.2) for n in (20, 30)] + [("random", n, None) for n in (10, 20)])
CROSSING_CELLS = [("crossing", n, 0.3) for n in (2, 4, 6, 8)]
"""Stage 16 on: two streams crossing at a random angle (the collisions random crowds fail on)."""
STAGE36_CELLS = [("obstacle_swap", 8, None), ("parked_column", 17, None)]
"""Stage 36 on: the obstacle swap (34a's pick traded it away unseen, 0.94 -> 0.74) and the end of a dense swap
(its movers walled in behind a parked column, most of the 30-agent swap's failures)."""
CELL_SETS = {"selection": CELLS, "table4": [("circle", n, 0.5) for n in (2, 4, 6)],
             "selection16": CELLS + CROSSING_CELLS, "selection36": CELLS + CROSSING_CELLS + STAGE36_CELLS}
TARGET_GRIDS = {"circle": "circle_r0.5", "swap": "swap"}
"""Selection cells at r = 0.5 -> the grid of the issue's target (reproduce.ISSUE3_TARGET) they stand for."""


def target_cells_passed(cells: dict) -> int | None:
    """How many of the issue's target cells these held-out cells pass (the evaluation's own check,
    ``reproduce.target_checks``); None for entries scored before makespans were kept."""
    passed = 0
    for scenario, grid in TARGET_GRIDS.items():
        rows = []
        for n in ISSUE3_TARGET[grid]["ns"]:
            c = cells.get(f"{scenario}:{n}:0.5")
            if c is None or "makespan" not in c:
                return None
            ttg = c["makespan"]
            rows.append({"policy": "candidate", "n_agents": n, "success_rate": c["success_rate"],
                         "collision_rate": c["collision_rate"], "time_to_goal": None if np.isnan(ttg) else ttg})
        passed += sum(ch["pass"] for ch in target_checks(rows, ISSUE3_TARGET[grid]))
    return passed


def score(path: Path, trials: tuple[int, ...] = TRIALS, cell_set: str = "selection") -> dict:
    net, meta = load_checkpoint(path)
    cells = {}
    for name, n, r in CELL_SETS[cell_set]:
        kw = {"n": n} if r is None else {"n": n, "radius": r}
        v = evaluate_greedy(net, [build(name, trial=t, **kw) for t in trials])
        cells[f"{name}:{n}:{r}"] = {k: v[k] for k in ("success_rate", "collision_rate", "links_per_agent_step",
                                                       "makespan")}
    sc = float(np.mean([c["success_rate"] - c["collision_rate"] for c in cells.values()]))
    links = float(np.mean([c["links_per_agent_step"] for c in cells.values()]))
    return {"iteration": meta.get("iteration"), "score": sc, "links_per_agent_step": links, "trials": list(trials),
            "cell_set": cell_set, "cells": cells,
            "target_cells": target_cells_passed(cells) if cell_set.startswith("selection") else None}


def plot(done: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs: dict[str, list[tuple[int, float]]] = {}
    refs: dict[str, float] = {}  # checkpoints outside a run (e.g. a run's starting point): horizontal lines
    shifted = False
    for p, r in done.items():
        f = Path(p)
        if f.name == "best.pt":
            continue  # the trainer's pick is one of the snapshots already plotted
        if f.parent.name == "snapshots":  # RUN/snapshots/itNNNN.pt
            name = f.parent.parent.name
        elif f.parent.name in ("snaps", "soups"):  # RUN.TIMESTAMP.pt copies and RUN.avg...pt averages
            name = f.name.split(".")[0]
        else:
            refs[f.name] = r["score"]
            continue
        it = int(r["iteration"] or 0)
        if "stage1" in f.name:
            name += " stage 1 (start of stage 2)"
            it = 0
        if name.endswith("-s3"):
            name += f" (from stage 2 iteration {STAGE3_START})"
            it += STAGE3_START
            shifted = True
        if f.parent.name == "soups":
            name += ", weight average"
        runs.setdefault(name, []).append((it, r["score"]))
    fig, ax = plt.subplots(figsize=(8, 4))
    for name, pts in sorted(runs.items()):
        pts.sort()
        ax.plot([x for x, _ in pts], [y for _, y in pts], "o-" if len(pts) > 1 else "s", label=name, ms=4)
    for k, (name, y) in enumerate(sorted(refs.items())):
        ax.axhline(y, ls="--", lw=1, color=f"C{(len(runs) + k) % 10}", label=name)
    ax.set_xlabel("PPO iterations since the start of stage 2" if shifted else "PPO iteration of the run")
    ax.set_ylabel("selection score (mean SR - CR)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--out", required=True)
    ap.add_argument("--plot", default=None, help="also plot score against iteration per run (PNG)")
    ap.add_argument("--trials", default=None,
                    help="FIRST-LAST trial range instead of 300-301, for a second, larger round on the finalists "
                         "(keep it clear of 0-19, reported, and 100-101, validation)")
    ap.add_argument("--cells", choices=sorted(CELL_SETS), default="selection",
                    help="selection: the selection set (default); table4: circle r = 0.5, N = 2, 4, 6, for links")
    a = ap.parse_args()
    trials = TRIALS
    if a.trials:
        try:
            trials = tuple(parse_trial_range(a.trials))
        except UserError:
            trials = ()
        if not trials or set(trials) & (set(range(20)) | {100, 101}):
            print("select_checkpoint: --trials takes FIRST-LAST (e.g. 302-305), clear of the reported trials "
                  "0-19 and validation's 100-101", file=sys.stderr)
            return 2
    missing = [p for p in a.checkpoints if not Path(p).is_file()]
    if missing:
        print(f"select_checkpoint: no checkpoint file {missing[0]}"
              + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "")
              + "; pass files written by dmca train (RUN/snapshots/itNNNN.pt, RUN/best.pt)", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    out = Path(a.out)
    done = json.loads(out.read_text()) if out.is_file() else {}
    for p in a.checkpoints:
        if (p in done and done[p].get("trials", list(TRIALS)) == list(trials)
                and done[p].get("cell_set", "selection") == a.cells):
            continue  # cached, same trials and cells (older entries: trials 300-301, selection cells)
        done[p] = score(Path(p), trials, a.cells)
        out.write_text(json.dumps(done, indent=1))
        tc = done[p].get("target_cells")
        print(f"{p}: iteration {done[p]['iteration']} score {done[p]['score']:.3f} "
              f"links {done[p]['links_per_agent_step']:.2f}" + ("" if tc is None else f" target cells {tc}/10"),
              file=sys.stderr, flush=True)
    if a.plot:
        plot(done, Path(a.plot))
    best = max(done, key=lambda k: done[k]["score"])
    print(f"best: {best} (iteration {done[best]['iteration']}, score {done[best]['score']:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
