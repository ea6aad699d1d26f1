"""Parked column: the end of a dense swap, where robots already parked at their goals form a wall (not in the
paper).

On held-out trials of the 30-agent swap, 31 of the shipped policy's 70 failed robots were stuck 14-21 m from their
goals, 2-4 m behind the far team's column, which had meanwhile parked there and walled them in; most of the 28
collisions were two robots docking into neighbouring slots of their own column. This layout isolates both. A column
of ``n - trapped`` slots at x = 0, rows ``row_spacing`` m apart (the swap's 1.5 m), holds robots parked at their
goals (start = goal; they arrive on the first step); ``docking`` of its slots, drawn per trial, are empty and are
the goals of robots that start 3-6 m in front of the column (x < 0), up to 3 m above or below their slot;
``trapped`` robots start 2-4.5 m behind it (x > 0) with goals 4-6 m in front of it, so they must go round one of its
ends. With ``n = 17`` the column has the swap-30's 15 rows.
"""

from __future__ import annotations

import numpy as np

from dmca.sim_world.scenario import Scenario
from dmca.sim_world.scenarios._common import CLEARANCE, ScenarioSpec, require, sample_disks


def parked_column(n: int, radius: float, rng: np.random.Generator | None = None, docking: int = 2,
                  trapped: int = 2, row_spacing: float = 1.5) -> Scenario:
    """``n`` robots: ``n - docking - trapped`` parked, ``docking`` docking, ``trapped`` behind the column."""
    assert rng is not None
    docking, trapped = int(docking), int(trapped)
    require(docking >= 0 and trapped >= 0 and docking + trapped >= 1,
            f"parked_column: docking and trapped must be >= 0 and not both 0, got {docking} and {trapped}")
    rows = n - trapped
    require(rows - docking >= 2,
            f"parked_column: needs at least docking + trapped + 2 robots ({docking + trapped + 2}), got {n}")
    require(row_spacing - 2.0 * radius >= CLEARANCE,
            f"parked_column: robots of radius {radius:g} m overlap in rows {row_spacing:g} m apart; "
            f"use --radius <= {(row_spacing - CLEARANCE) / 2.0:.2f}")
    ys = (np.arange(rows) - (rows - 1) / 2.0) * row_spacing
    column = np.stack([np.zeros(rows), ys], axis=1)
    empty = np.zeros(rows, dtype=bool)
    empty[rng.choice(rows, size=docking, replace=False)] = True
    parked = column[~empty]
    slots = column[empty]
    half = float(ys[-1]) if rows > 1 else 0.0
    r = np.full(docking + trapped, float(radius))

    def start(g: np.random.Generator, i: int) -> np.ndarray:
        if i < docking:
            return np.array([-g.uniform(3.0, 6.0), slots[i, 1] + g.uniform(-3.0, 3.0)])
        return np.array([g.uniform(2.0, 4.5), g.uniform(-0.8 * half, 0.8 * half)])

    starts = sample_disks(rng, start, r, parked, np.full(len(parked), float(radius)), CLEARANCE,
                          "parked_column robots")
    far = sample_disks(rng, lambda g, i: np.array([-g.uniform(4.0, 6.0), g.uniform(-half, half)]),
                       r[:trapped], slots, np.full(docking, float(radius)), CLEARANCE, "parked_column goals")
    goals = np.concatenate([parked, slots, far])
    return Scenario.make(f"parked_column-{n}", np.concatenate([parked, starts]), goals, radius)


SPEC = ScenarioSpec(
    name="parked_column",
    builder=parked_column,
    default_n=17,
    default_radius=0.5,
    valid_n="N >= 6 (docking + trapped + 2 with the defaults); 17 gives the swap-30's 15 rows",
    check_n=lambda n: n >= 6,
    description="a column of robots parked at their goals, two docking into it, two trapped behind it",
    paper="none (the end of a dense swap)",
    randomised=True,
    stream=4,
    params={"docking": 2, "trapped": 2, "row_spacing": 1.5},
)
