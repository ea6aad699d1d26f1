"""The selection rule's bookkeeping (scripts/selection_rule.py) on select_checkpoint-shaped JSON files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "selection_rule.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=60)


def _entry(score: float, cells: int, links: float, t4: tuple[float, float, float] = (0.3, 0.2, 0.6)) -> dict:
    names = ("circle:2:0.5", "circle:4:0.5", "circle:6:0.5")
    return {"score": score, "target_cells": cells, "links_per_agent_step": links,
            "cells": {n: {"links_per_agent_step": v} for n, v in zip(names, t4)}}


def _write(path: Path, entries: dict) -> str:
    path.write_text(json.dumps(entries))
    return str(path)


def test_finalists_take_the_best_by_score_and_by_target_cells_without_repeats(tmp_path):
    # by score: a e d; by (cells, score): d b c. The score list comes first, then the new names.
    d = {"a": _entry(0.95, 5, 1), "b": _entry(0.80, 7, 1), "c": _entry(0.70, 7, 1), "d": _entry(0.90, 8, 1),
         "e": _entry(0.92, 6, 1)}
    r = _run("finalists", "--top", "3", _write(tmp_path / "r1.json", d))
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["a", "e", "d", "b", "c"]


def test_rank_names_a_winner_only_strictly_above_the_incumbent(tmp_path):
    inc = _write(tmp_path / "inc.json", {"old": _entry(0.81, 7, 1)})
    tie = _write(tmp_path / "tie.json", {"x": _entry(0.81, 7, 1), "y": _entry(0.99, 6, 1)})
    better = _write(tmp_path / "better.json", {"z": _entry(0.82, 7, 1)})
    assert _run("rank", tie, "--incumbent", f"{inc}:old").stdout.strip().endswith("STAYS")
    out = _run("rank", tie, better, "--incumbent", f"{inc}:old").stdout.strip().splitlines()
    assert out[0].startswith("z ") and out[-1].endswith("WINS")


def test_links_below_needs_every_figure_below_the_reference(tmp_path):
    ref_sel = _write(tmp_path / "ref_sel.json", {"ref": _entry(0.8, 7, 1.40)})
    ref_t4 = _write(tmp_path / "ref_t4.json", {"ref": _entry(0.8, 7, 0, (0.30, 0.17, 0.64))})
    sel = _write(tmp_path / "sel.json", {"lo": _entry(0.85, 7, 1.36), "hi": _entry(0.95, 7, 1.36),
                                          "best_lo": _entry(0.90, 6, 1.39)})
    t4 = _write(tmp_path / "t4.json", {"lo": _entry(0, 0, 0, (0.29, 0.16, 0.60)),
                                        "hi": _entry(0, 0, 0, (0.31, 0.10, 0.50)),  # above at N = 2
                                        "best_lo": _entry(0, 0, 0, (0.20, 0.00, 0.63))})
    ref = f"{ref_sel}:{ref_t4}:ref"
    r = _run("links-below", "--selection", sel, "--table4", t4, "--ref", ref)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "candidate: best_lo"
    assert "hi " in r.stdout and "QUALIFIES" not in next(ln for ln in r.stdout.splitlines() if ln.startswith("hi "))
    up = _run("links-below", "--above", "--selection", sel, "--table4", t4, "--ref", ref)
    assert up.stdout.strip().splitlines()[-1] == "candidate: none qualifies"


@pytest.mark.parametrize("args", [["finalists", "no-such.json"], ["rank", "x.json", "--incumbent", "nocolon"]])
def test_bad_input_exits_2_with_one_line(tmp_path, args):
    r = _run(*args)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_links_below_refuses_a_candidate_scored_on_other_cells(tmp_path):
    ref_sel = _write(tmp_path / "ref_sel.json", {"ref": _entry(0.8, 7, 1.40)})
    ref_t4 = _write(tmp_path / "ref_t4.json", {"ref": _entry(0.8, 7, 0)})
    other = _entry(0, 0, 0)
    other["cells"] = {"circle:8:0.5": {"links_per_agent_step": 0.1}}
    sel = _write(tmp_path / "sel.json", {"x": _entry(0.9, 7, 1.0)})
    t4 = _write(tmp_path / "t4.json", {"x": other})
    r = _run("links-below", "--selection", sel, "--table4", t4, "--ref", f"{ref_sel}:{ref_t4}:ref")
    assert r.returncode == 2 and "circle:8:0.5" in r.stderr and "Traceback" not in r.stderr
