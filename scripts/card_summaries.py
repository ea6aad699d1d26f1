"""Copy each learned model's evaluation (docs/results/*/results.json) into its model card, and add a note on
training time. Run after ``scripts/final_eval.sh``.

Usage: .venv/bin/python scripts/card_summaries.py [--results docs/results] [--note NAME=TEXT ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dmca.evaluation.reproduce import PLANS

GRIDS = tuple(p.name for p in PLANS)
KEEP = ("success_rate", "collision_rate", "time_to_goal")


def summary(results: Path, policy: str) -> dict:
    grids: dict[str, dict] = {}
    for g in GRIDS:
        p = results / g / "results.json"
        if not p.is_file():
            continue
        rows = [r for r in json.loads(p.read_text()) if r["policy"] == policy]
        if rows:
            grids[g] = {str(r["n_agents"]): {k: r[k] for k in KEEP} for r in rows}
    return {"source": f"{results} (python -m dmca.evaluation.reproduce), 20 trials per cell, 50 for random",
            "grids": grids}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--results", default="docs/results")
    ap.add_argument("--models", default="models")
    ap.add_argument("--note", action="append", default=[], metavar="NAME=TEXT")
    a = ap.parse_args()
    notes = dict(n.split("=", 1) for n in a.note)
    for card_path in sorted(Path(a.models).glob("*.json")):
        card = json.loads(card_path.read_text())
        name = card.get("name", card_path.stem)
        ev = summary(Path(a.results), name)
        if not ev["grids"]:
            continue
        card["evaluation"] = ev
        if name in notes:
            card.setdefault("training", {})["note"] = notes[name]
        card_path.write_text(json.dumps(card, indent=1) + "\n")
        print(f"{card_path}: {sum(len(v) for v in ev['grids'].values())} cells")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
