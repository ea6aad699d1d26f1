"""Paper-style tables (Tables 2 and 3 of the DMCA paper) from results.json rows, as Markdown.

For each (scenario, agent radius): one row per policy with the collision rate, the time to goal (steps;
"NR" when no trial had every agent arrive) and the success rate for every N, then the success rate averaged
over the N values. A details table follows with every metric per cell.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

Row = dict[str, Any]


def _rate(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def _steps(x: float | None) -> str:
    return "NR" if x is None else f"{x:.1f}"


def _num(x: float | None, fmt: str = "{:.1f}") -> str:
    return "-" if x is None else fmt.format(x)


def _radius_text(r: float | None) -> str:
    return "mixed radii" if r is None else f"agent radius {r:g} m"


def _unique(seq: Iterable[Any]) -> list[Any]:
    out: list[Any] = []
    for x in seq:
        if x not in out:
            out.append(x)
    return out


def groups(rows: list[Row]) -> list[tuple[str, float | None, list[Row]]]:
    keys = _unique((r["scenario"], r["agent_radius"]) for r in rows)
    return [(s, rad, [r for r in rows if r["scenario"] == s and r["agent_radius"] == rad]) for s, rad in keys]


def paper_table(rows: list[Row]) -> str:
    """One group's table: Policy | CR per N | TTG per N | SR per N | Avg SR."""
    ns = sorted(_unique(r["n_agents"] for r in rows))
    pols = _unique(r["policy"] for r in rows)
    head = (["Policy"] + [f"CR {n}" for n in ns] + [f"TTG {n}" for n in ns] + [f"SR {n}" for n in ns]
            + ["Avg SR"])
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for p in pols:
        by_n = {r["n_agents"]: r for r in rows if r["policy"] == p}
        cr = [_rate(by_n[n]["collision_rate"]) if n in by_n else "-" for n in ns]
        tg = [_steps(by_n[n]["time_to_goal"]) if n in by_n else "-" for n in ns]
        sr = [_rate(by_n[n]["success_rate"]) if n in by_n else "-" for n in ns]
        srs = [by_n[n]["success_rate"] for n in ns if n in by_n]
        avg = _rate(sum(srs) / len(srs)) if srs else "-"
        lines.append("| " + " | ".join([p, *cr, *tg, *sr, avg]) + " |")
    return "\n".join(lines)


DETAIL_COLUMNS = (
    ("policy", "Policy", str),
    ("n_agents", "N", str),
    ("success_rate", "SR", _rate),
    ("collision_rate", "CR", _rate),
    ("stuck_rate", "stuck", _rate),
    ("timeout_rate", "timeout", _rate),
    ("time_to_goal", "TTG", _steps),
    ("trials_all_arrived", "all arrived", str),
    ("agent_time_to_goal", "agent TTG", _num),
    ("makespan", "makespan", _num),
    ("path_length", "path (m)", lambda x: _num(x, "{:.2f}")),
    ("links_per_agent", "links/agent", _num),
    ("overrides_per_1000", "overrides/1000", _num),
    ("fallbacks_per_1000", "ORCA fallbacks/1000", _num),
    ("wall_s", "wall (s)", _num),
)


def detail_table(rows: list[Row]) -> str:
    head = [h for _, h, _ in DETAIL_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    pols = _unique(x["policy"] for x in rows)
    for r in sorted(rows, key=lambda r: (r["n_agents"], pols.index(r["policy"]))):
        lines.append("| " + " | ".join(f(r.get(k)) for k, _, f in DETAIL_COLUMNS) + " |")
    return "\n".join(lines)


def results_markdown(rows: list[Row], title: str = "Evaluation results", command: str | None = None) -> str:
    """The whole results.md."""
    out = [f"# {title}", ""]
    if command:
        out += [f"`{command}`", ""]
    out += [
        "CR: collision rate (fraction of agents that collided). TTG: time to goal in steps of 0.1 s, the "
        "mean over the trials in which every agent arrived of the step the last agent arrived (NR: no such "
        "trial). SR: success rate (fraction of agents at their goal without collision). Stuck: moved less "
        "than 0.1 m in the last 5 s; timeout: still moving at the step limit. Definitions: "
        "`dmca/sim_world/metrics.py`. Overrides/1000: decisions per thousand that the safety layer "
        "(`+safe`, `dmca/agent/safety.py`) replaced, and of those the ORCA fallbacks; - without the layer.",
        "",
    ]
    for scen, rad, grp in groups(rows):
        trials = _unique(r["trials"] for r in grp)
        steps = _unique(r.get("max_steps") for r in grp)
        out += [f"## {scen}, {_radius_text(rad)} ({'/'.join(map(str, trials))} trials, "
                f"limit {'/'.join(map(str, steps))} steps)", "", paper_table(grp), "", "Details:", "",
                detail_table(grp), ""]
    return "\n".join(out)


__all__ = ["paper_table", "detail_table", "results_markdown", "groups"]
