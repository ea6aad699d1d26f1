"""A teacher for one skill: the way round a column of parked robots (TrainConfig.aux_bc_teacher = 'column_end').

Most of the 30-agent swap's failures are robots walled in behind the far team's column, parked at its goals
(NOTES §7, stage 34). In the scene that isolates it, ``parked_column``, RL alone brought 14-18 of 40 trapped
robots home, whatever the discount (stages 34-36). ORCA is no teacher there (it has no plan round the wall and
leaves 36 of 40 stuck), and as a teacher of whole swaps its majority label, "straight ahead", swamped the rest
(stage 7). This one labels only the robots whose start and goal lie on opposite sides of a column of parked
robots, and only with the detour: sideways along the column to its nearer end, past it, then home, with ORCA
steered through those waypoints to keep off the other robots. It reads the column off the scenario (the robots
that start at their goals, within the arrival tolerance, and the empty slots in line with them), which the
learner never sees; the learner drives, and the teacher only labels.
"""

from __future__ import annotations

import numpy as np

from dmca.agent.observation import Observation
from dmca.agent.orca import OrcaPolicy
from dmca.sim_world.dynamics import ACTIONS, GOAL_TOLERANCE, wrap_angle
from dmca.sim_world.scenario import Scenario

CLEAR_M = 0.9
"""Gap kept between the robot's body and the column's end row on the way round, m (> the 0.5 m gaps in it)."""
PAST_M = 1.5
"""How far past the column's line the robot goes before it heads home, m."""
AIM_M = 5.0
"""ORCA is given a goal this far along the direction of a waypoint, m."""


class _Column:
    """A straight column of parked robots across x = ``x``, spanning ``y_lo .. y_hi`` (row centres)."""

    def __init__(self, x: float, y_lo: float, y_hi: float, row_radius: float, trapped: np.ndarray,
                 side: np.ndarray):
        self.x, self.y_lo, self.y_hi, self.row_radius = x, y_lo, y_hi, row_radius
        self.trapped = trapped
        """(N,) bool: agents whose goal lies across the column."""
        self.side = side
        """(N,) +1 / -1: the side of the column each agent starts on."""


def find_column(sc: Scenario) -> _Column | None:
    """The column of robots parked at their goals in ``sc`` (None if fewer than two are parked)."""
    parked = np.linalg.norm(sc.starts - sc.goals, axis=1) <= GOAL_TOLERANCE  # home on the first step
    if parked.sum() < 2:
        return None
    x = float(np.mean(sc.goals[parked, 0]))
    if np.ptp(sc.goals[parked, 0]) > 1e-3:  # not a straight column across x: nothing this teacher knows
        return None
    in_line = parked | (np.abs(sc.goals[:, 0] - x) < 1e-3)  # the empty slots belong to the column too
    ys = sc.goals[in_line, 1]
    side = np.where(sc.starts[:, 0] >= x, 1.0, -1.0)
    trapped = ~parked & ((sc.starts[:, 0] - x) * (sc.goals[:, 0] - x) < 0) & (np.abs(sc.goals[:, 0] - x) > 1.0)
    return _Column(x, float(ys.min()), float(ys.max()), float(sc.radii[parked].max()), trapped, side)


ENDS = ("nearer", "right", "left")
"""Which end of the column a trapped robot goes round: the nearer one, or the one on its right- / left-hand side
as it faces its goal across the column (the same for every robot of one side, wherever it stands)."""


def detour_target(col: _Column, agent: int, pos: np.ndarray, radius: float,
                  end_rule: str = "nearer") -> np.ndarray | None:
    """The waypoint a trapped agent at ``pos`` should head for now: along the column to the end ``end_rule``
    picks (see ENDS), then past it; None once it is past, and heads home."""
    if end_rule in ("right", "left"):
        # facing -x (side +1) the right hand points to +y; facing +x (side -1), to -y
        s = float(col.side[agent]) * (1.0 if end_rule == "right" else -1.0)
    else:
        s = 1.0 if pos[1] >= 0.5 * (col.y_lo + col.y_hi) else -1.0
    end = col.y_hi if s > 0 else col.y_lo
    outside = end + s * (col.row_radius + radius + CLEAR_M)  # the lane round the end row
    depth = col.side[agent] * (pos[0] - col.x)  # > 0: still on its start side
    beyond = s * (pos[1] - outside) >= -0.2
    if depth > 0.0 and not beyond:
        return np.array([col.x + col.side[agent] * max(depth, col.row_radius + radius + CLEAR_M), outside + s * 0.5])
    if depth > -PAST_M:
        return np.array([col.x - col.side[agent] * (PAST_M + 0.5), outside + s * 0.5])
    return None


def velocity_action(v: np.ndarray, heading: float, v_pref: float) -> int:
    """The discrete action that follows a planner's velocity ``v`` (m/s) from ``heading``: turn on the spot
    when it lies behind or is near zero, half speed in a sharp turn or when it is slow, full speed otherwise,
    always with the turn nearest its direction."""
    err = float(wrap_angle(np.arctan2(v[1], v[0]) - heading))
    speed = float(np.hypot(v[0], v[1])) / max(v_pref, 1e-9)
    frac = 0.0 if (abs(err) > np.pi / 2 or speed < 0.25) else 0.5 if (abs(err) > np.pi / 4 or speed < 0.75) else 1.0
    rows = np.flatnonzero(ACTIONS[:, 0] == frac)
    return int(rows[np.argmin(np.abs(wrap_angle(err - ACTIONS[rows, 1])))])


class ColumnEndTeacher:
    """Labels the trapped robots of a parked column with the detour round one of its ends; -1 elsewhere.

    ``end_rule`` (ENDS): 'nearer' needs the column's extent, which a robot in its middle cannot see, so a
    memoryless learner sees both labels in the same view there; 'right' is a convention it can read off what it
    sees (the wall ahead, its goal behind it)."""

    def __init__(self, end_rule: str = "nearer") -> None:
        if end_rule not in ENDS:
            raise ValueError(f"end_rule must be one of {ENDS}, got {end_rule!r}")
        self.end_rule = end_rule
        self._scenarios: list[Scenario] | None = None
        self._columns: dict[int, _Column | None] = {}
        # ORCA keeps the labelled robots off each other and the column on the way round: it is steered at the
        # detour's waypoints, which it could not find itself.
        self._orca = OrcaPolicy()

    def reset(self, seed: int) -> None:
        """Seeds ORCA's symmetry-breaking perturbation (the trainer's teacher interface)."""
        self._orca.reset(seed)

    def labels(self, obs: Observation, scenarios: list[Scenario], episodes: np.ndarray,
               agents: np.ndarray) -> np.ndarray:
        """(A,) action index per observed agent (episode ``episodes[i]``, agent ``agents[i]``), -1 if unlabelled."""
        if scenarios is not self._scenarios:
            self._scenarios, self._columns = scenarios, {}
        out = np.full(obs.n, -1, dtype=np.int64)
        rows, aims = [], []
        for i, (b, j) in enumerate(zip(episodes.tolist(), agents.tolist())):
            if b not in self._columns:
                self._columns[b] = find_column(scenarios[b])
            col = self._columns[b]
            if col is None or not col.trapped[j]:
                continue
            waypoint = detour_target(col, j, obs.pos[i], float(obs.radius[i]), self.end_rule)
            if waypoint is None:
                aims.append(obs.goal[i])
            else:  # aim through it, so ORCA does not slow down for it
                d = waypoint - obs.pos[i]
                aims.append(obs.pos[i] + AIM_M * d / max(float(np.hypot(d[0], d[1])), 1e-9))
            rows.append(i)
        if rows:
            sub = obs.take(np.array(rows))
            sub.goal = np.array(aims)
            v = self._orca.velocities(sub)
            out[rows] = [velocity_action(v[k], float(sub.heading[k]), float(sub.v_pref[k])) for k in range(len(rows))]
        return out
