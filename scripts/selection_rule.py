"""The bookkeeping steps of the model-selection rules (docs/results/training/stage*-selection-rule.md).

Works only on the JSON files ``scripts/select_checkpoint.py`` writes (one entry per checkpoint: ``score``,
``target_cells``, ``links_per_agent_step`` and per-cell ``links_per_agent_step``); it runs no episode. Three
steps, the same in every stage since 14:

* ``finalists R1.json ...``: round 1 -> the five best by score and the five best by (target cells, score),
  printed on one line (the ranking goes to stderr);
* ``rank R2.json ... --incumbent FILE:CHECKPOINT``: round 2 -> the finalists ranked by (target cells, score)
  and whether the first ranks above the shipped model by the same key (``WINS`` / ``STAYS``);
* ``links-below --selection SEL.json --table4 T4.json --ref FILE_SEL:FILE_T4:CHECKPOINT``: which checkpoints
  link less than the reference on the selection set *and* at every N of the Table-4 replica (the
  ``dmca-lc`` twin rule; with ``--above`` the reverse, the gate a new ``dmca`` must pass against the shipped
  ``dmca-lc``), and the best round-1 score among them.

Usage: .venv/bin/python scripts/selection_rule.py finalists runs/sel-a.json runs/sel-b.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

Entries = dict[str, dict]


def load(*files: str | Path) -> Entries:
    """Every checkpoint entry of the given ``select_checkpoint.py`` outputs (later files win on a clash)."""
    out: Entries = {}
    for f in files:
        out.update(json.loads(Path(f).read_text()))
    return out


def key(e: dict) -> tuple[int, float]:
    """The rule's ranking key: target cells first, the score breaking ties."""
    return int(e["target_cells"]), float(e["score"])


def finalists(entries: Entries, top: int = 5) -> list[str]:
    """The ``top`` best by score, then the ``top`` best by :func:`key` not already named."""
    by_score = sorted(entries, key=lambda k: entries[k]["score"], reverse=True)[:top]
    by_key = sorted(entries, key=lambda k: key(entries[k]), reverse=True)[:top]
    return list(dict.fromkeys(by_score + by_key))


def rank(entries: Entries, incumbent: dict) -> tuple[list[str], bool]:
    """Checkpoints best first by :func:`key`, and whether the first ranks strictly above ``incumbent``."""
    order = sorted(entries, key=lambda k: key(entries[k]), reverse=True)
    return order, bool(order) and key(entries[order[0]]) > key(incumbent)


def link_profile(sel: dict, t4: dict) -> dict[str, float]:
    """Links per agent-step by name: ``selection`` (the selection set's), then each Table-4 cell's."""
    prof = {"selection": float(sel["links_per_agent_step"])}
    prof.update({name: float(c["links_per_agent_step"]) for name, c in t4["cells"].items()})
    return prof


def links_below(sel: Entries, t4: Entries, ref: dict[str, float], above: bool = False) -> list[str]:
    """Checkpoints (present in both files) whose every link figure is below ``ref``'s (above with ``above``)."""
    ok = []
    for k in sorted(set(sel) & set(t4)):
        prof = link_profile(sel[k], t4[k])
        if set(prof) != set(ref):
            raise ValueError(f"{k}: link figures for {sorted(prof)}, the reference has {sorted(ref)}")
        if all((prof[c] > r) if above else (prof[c] < r) for c, r in ref.items()):
            ok.append(k)
    return ok


def _entry(path: str, ckpt: str) -> dict:
    data = load(path)
    if ckpt not in data:
        raise ValueError(f"{ckpt!r} is not in {path} (it holds {', '.join(sorted(data)) or 'nothing'})")
    return data[ckpt]


def main(argv: list[str] | None = None) -> int:
    """Exit code 2 and one line on bad input (a missing or malformed file, an unknown checkpoint)."""
    try:
        return _main(argv)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"error: {exc}; give the JSON files scripts/select_checkpoint.py wrote", file=sys.stderr)
        return 2


def _main(argv: list[str] | None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="step", required=True)
    f = sub.add_parser("finalists", help="round 1 -> finalists")
    f.add_argument("files", nargs="+")
    f.add_argument("--top", type=int, default=5, help="how many by each key (>= 1)")
    r = sub.add_parser("rank", help="round 2 -> winner against the shipped model")
    r.add_argument("files", nargs="+")
    r.add_argument("--incumbent", required=True, help="FILE:CHECKPOINT of the shipped model's round-2 entry")
    lb = sub.add_parser("links-below", help="the dmca-lc twin rule (or, with --above, the dmca gate)")
    lb.add_argument("--selection", nargs="+", required=True, help="select_checkpoint.py outputs, selection set")
    lb.add_argument("--table4", nargs="+", required=True, help="their --cells table4 outputs")
    lb.add_argument("--ref", required=True, help="SEL_FILE:T4_FILE:CHECKPOINT, the model to compare with")
    lb.add_argument("--above", action="store_true", help="keep those linking MORE than the reference")
    args = ap.parse_args(argv)

    if args.step == "finalists":
        d = load(*args.files)
        fin = finalists(d, args.top)
        for k in sorted(d, key=lambda k: key(d[k]), reverse=True):
            print(k, *key(d[k]), "FINALIST" if k in fin else "", file=sys.stderr)
        print(" ".join(fin))
    elif args.step == "rank":
        path, sep, ckpt = args.incumbent.partition(":")
        if not sep:
            raise ValueError(f"--incumbent {args.incumbent!r} is not FILE:CHECKPOINT")
        d, inc = load(*args.files), _entry(path, ckpt)
        if not d:
            raise ValueError("no checkpoint in the round-2 files")
        order, wins = rank(d, inc)
        for k in order:
            print(k, *key(d[k]))
        print(f"best {order[0]} {key(d[order[0]])} vs incumbent {key(inc)}: {'WINS' if wins else 'STAYS'}")
    else:
        parts = args.ref.split(":", 2)
        if len(parts) != 3:
            raise ValueError(f"--ref {args.ref!r} is not SEL_FILE:T4_FILE:CHECKPOINT")
        sel_file, t4_file, ckpt = parts
        ref = link_profile(_entry(sel_file, ckpt), _entry(t4_file, ckpt))
        sel, t4 = load(*args.selection), load(*args.table4)
        ok = links_below(sel, t4, ref, args.above)
        for k in sorted(set(sel) & set(t4)):
            prof = " ".join(f"{x:.4f}" for x in link_profile(sel[k], t4[k]).values())
            print(k, f"score {sel[k]['score']:.3f} cells {sel[k]['target_cells']} links {prof}",
                  "QUALIFIES" if k in ok else "")
        print("reference", ckpt, "links", " ".join(f"{x:.4f}" for x in ref.values()))
        print("candidate:", max(ok, key=lambda k: sel[k]["score"]) if ok else "none qualifies")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
