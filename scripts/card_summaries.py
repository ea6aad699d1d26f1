"""Copy each learned model's evaluation (docs/results/*/results.json) into its model card, and add a note on
training time. Run after ``scripts/final_eval.sh``. The grids ran the bare policy (``"safety": "none"``); the
safety report (docs/results/safety, ``python -m dmca.evaluation.safety_report``) adds the same model with the
safety layer under it (``safety_layer``: per family, success and collision rates and overrides per 1000).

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
            "safety": "none", "grids": grids}


def safety_summary(results: Path, policy: str) -> dict:
    """Per family of the safety report: the model with the layer (``policy+safe``), agent-weighted."""
    fams: dict[str, dict] = {}
    for p in sorted((results / "safety").glob("*/results.json")):
        rows = [r for r in json.loads(p.read_text()) if r["policy"] == f"{policy}+safe"]
        if not rows:
            continue
        # agent-weighted over a grid's cells; the general suite counts each of its families once (its own mean)
        w = [1.0 if p.parent.name == "general" else r["n_agents"] * r["trials"] for r in rows]
        fams[p.parent.name] = {k: round(sum(r[k] * x for r, x in zip(rows, w)) / sum(w), 4)
                               for k in ("success_rate", "collision_rate", "overrides_per_1000")}
    return {"source": f"{results / 'safety'} (python -m dmca.evaluation.safety_report)", "safety": "orca",
            "families": fams} if fams else {}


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
        layer = safety_summary(Path(a.results), name)
        if layer:
            card["safety_layer"] = layer
        if name in notes:
            card.setdefault("training", {})["note"] = notes[name]
        card_path.write_text(json.dumps(card, indent=1) + "\n")
        print(f"{card_path}: {sum(len(v) for v in ev['grids'].values())} cells")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
