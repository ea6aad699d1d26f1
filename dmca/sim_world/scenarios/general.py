"""General scene families: a procedural generator of ordinary fleet traffic (DESIGN §5, issue 31).

One function, :func:`draw_scene`, draws ONE scene of a family from a ``numpy.random.Generator``; the general
validation suite (``dmca eval --suite general``, :mod:`dmca.evaluation.suite`) and training's scene generator
share it. :func:`scene` is the seeded entry point: ``scene(family, seed)`` draws from
``numpy.random.default_rng([seed, STREAM_BASE + family stream])``, so the same seed always gives the same
scene, and different families on the same seed are independent.

Seeds: training draws from :data:`TRAINING_SEEDS` (0 .. 999 999); the suite's validation and report splits
use seeds from 1 000 000 up (:mod:`dmca.evaluation.suite`), so the three never share a scene.

Every family draws, per robot (unless its docstring says otherwise): radius uniform in [0.2, 0.5] m,
``v_pref`` uniform in [0.5, 1.5] m/s (a mixed fleet, DESIGN §5), heading towards the goal plus a jitter
uniform in +-45 degrees. N ranges over 2 .. 30 across the families (each family's range is in
:data:`FAMILIES`). The step limit is ``max(500, ceil(3 * max_i |g_i - s_i| / v_pref_i / DT))``: three times
the slowest robot's straight-line time, never below the paper's 500 steps. Every scene passes
:func:`dmca.sim_world.scenario_io.validate_scenario` (a draw that does not is redrawn from the same
generator, so it stays deterministic); starts, goals and obstacles keep a surface gap of at least
``CLEARANCE`` (12 cm).

The idea of training on many scene families at once, with robots of different sizes, is Fan, Long et al.,
"Fully distributed multi-robot collision avoidance via deep reinforcement learning for safe and efficient
navigation in complex scenarios", IJRR 2020 (arXiv 1808.03841): a multi-scenario, multi-stage training
whose policy carried over to heterogeneous robots and scenes it had not seen (cited by issue 31). The
families here follow the kinds of scene listed in DESIGN §5 and issue 31, not their exact layouts.

Parked robots (family ``parked``) start on their goals (start == goal is valid; they arrive on the first
step and then stand still as agents, like any robot at its goal, DESIGN §2); they count in SR like any
robot, so a family's SR is over moving and parked robots alike.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dmca.errors import UserError
from dmca.sim_world.dynamics import DT, MAX_STEPS
from dmca.sim_world.scenario import Scenario
from dmca.sim_world.scenarios._common import CLEARANCE, sample_disks

R_MIN, R_MAX = 0.2, 0.5
"""Robot radius range, metres (DESIGN §5; the paper's random scenario, Fig. 7)."""
V_MIN, V_MAX = 0.5, 1.5
"""Preferred speed range, m/s (DESIGN §5: a mixed fleet)."""
N_MIN, N_MAX = 2, 30
"""Fleet sizes across the families (the paper's tables go to N = 30)."""
HEADING_JITTER = math.pi / 4
"""Initial heading: towards the goal plus U[-45, 45] degrees."""
TIME_FACTOR = 3.0
"""Step limit: this many times the slowest robot's straight-line time (and at least MAX_STEPS)."""
WALL_GAP = 0.1
"""Surface gap between neighbouring disks of a wall: below the smallest robot's diameter (0.4 m), so no
robot slips through a wall."""
WALL_RADIUS = (0.3, 0.45)
"""Radius range of a wall's disks, metres. Not smaller: a robot senses its K_obs = 10 nearest neighbours
(DESIGN §3), agents and obstacles alike, and a wall of 0.2 m disks fills all 10 slots within about 2.5 m, so
a robot in a corridor no longer sees the robot coming the other way (ORCA then collided with 22 % of the
robots in the corridor family; with these disks 2-4 %)."""
TRAINING_SEEDS = range(0, 1_000_000)
"""Seeds reserved for training's generator; the suite's splits (dmca.evaluation.suite) use none of them."""
STREAM_BASE = 7000
"""Offset of the families' random streams (the built-in scenarios use streams 0 .. 4)."""
MAX_REDRAWS = 200
"""A draw whose layout does not fit (rejection sampling ran out, or validation failed) is redrawn."""
_TRIES = 3000
"""Rejection-sampling tries per placement call (then the whole scene is redrawn)."""


@dataclass(frozen=True)
class Family:
    """A registry entry of the general suite."""

    name: str
    draw: Callable[[np.random.Generator], Scenario]
    n_range: tuple[int, int]
    """Smallest and largest N the family draws."""
    obstacles: bool
    """The family may have static obstacles (False: it never has any)."""
    description: str
    stream: int
    """Random stream (fixed forever: changing it changes every seeded scene of the family)."""


# -- helpers -----------------------------------------------------------------------------------------------


def _robots(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-robot radius U[0.2, 0.5] m and v_pref U[0.5, 1.5] m/s."""
    return rng.uniform(R_MIN, R_MAX, n), rng.uniform(V_MIN, V_MAX, n)


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def step_limit(starts: np.ndarray, goals: np.ndarray, v_pref: np.ndarray) -> int:
    """``max(500, ceil(3 * max_i |g_i - s_i| / v_i / DT))`` steps."""
    t = float(np.max(np.hypot(*(goals - starts).T) / v_pref)) if len(v_pref) else 0.0
    return max(MAX_STEPS, int(math.ceil(TIME_FACTOR * t / DT)))


def _finish(name: str, rng: np.random.Generator, starts: np.ndarray, goals: np.ndarray, radii: np.ndarray,
            v_pref: np.ndarray, obstacle_centers: np.ndarray | None = None,
            obstacle_radii: np.ndarray | None = None, parked: np.ndarray | None = None) -> Scenario:
    """The scenario: headings jittered, the step limit from the distances and speeds."""
    starts, goals = np.asarray(starts, float).reshape(-1, 2), np.asarray(goals, float).reshape(-1, 2)
    n = len(starts)
    d = goals - starts
    head = np.arctan2(d[:, 1], d[:, 0]) + rng.uniform(-HEADING_JITTER, HEADING_JITTER, n)
    if parked is not None and parked.any():
        head[parked] = rng.uniform(-math.pi, math.pi, int(parked.sum()))
    head = (head + math.pi) % (2.0 * math.pi) - math.pi
    oc = None if obstacle_centers is None or len(obstacle_centers) == 0 else obstacle_centers
    return Scenario.make(f"{name}-n{n}", starts, goals, radii, v_pref, head, oc,
                         None if oc is None else obstacle_radii, step_limit(starts, goals, v_pref))


def _disks(rng: np.random.Generator, sampler: Callable[[np.random.Generator, int], np.ndarray | None],
           radii: np.ndarray, fixed_c: np.ndarray | None = None, fixed_r: np.ndarray | None = None,
           clearance: float = CLEARANCE, what: str = "robots") -> np.ndarray:
    fc = np.zeros((0, 2)) if fixed_c is None else np.asarray(fixed_c, float).reshape(-1, 2)
    fr = np.zeros(0) if fixed_r is None else np.asarray(fixed_r, float).reshape(-1)
    return sample_disks(rng, sampler, radii, fc, fr, clearance, what, max_tries=_TRIES)


def _wall(a: np.ndarray, b: np.ndarray, r: float) -> np.ndarray:
    """Centres of disks of radius ``r`` from ``a`` to ``b`` (inclusive), ``WALL_GAP`` apart."""
    length = float(np.hypot(*(b - a)))
    k = max(1, int(math.ceil(length / (2.0 * r + WALL_GAP))))
    t = np.linspace(0.0, 1.0, k + 1)[:, None]
    return a + t * (b - a)


def _in_square(half: float, radii: np.ndarray) -> Callable[[np.random.Generator, int], np.ndarray]:
    return lambda g, i: g.uniform(-(half - radii[i]), half - radii[i], 2)


def _far_goal(starts: np.ndarray, base: Callable[[np.random.Generator, int], np.ndarray],
              min_distance: float) -> Callable[[np.random.Generator, int], np.ndarray | None]:
    def sampler(g: np.random.Generator, i: int) -> np.ndarray | None:
        p = base(g, i)
        return p if np.hypot(*(p - starts[i])) >= min_distance else None

    return sampler


# -- families ----------------------------------------------------------------------------------------------


def _circle_layout(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n robots on a circle of random radius R (each angle jittered by up to 10 % of the spacing), goals
    antipodal. R >= the radius at which neighbours keep CLEARANCE at the largest robot size, >= 3 m."""
    spacing = 2.0 * math.pi / n
    chord = 2.0 * R_MAX + CLEARANCE + 0.1
    r_lo = max(3.0, chord / (2.0 * math.sin(0.8 * spacing / 2.0)) if n > 1 else 3.0)
    big_r = rng.uniform(r_lo, r_lo + 5.0)
    ang = rng.uniform(0, 2 * math.pi) + spacing * np.arange(n) + rng.uniform(-0.1, 0.1, n) * spacing
    starts = big_r * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    return starts, -starts


def circle(rng: np.random.Generator) -> Scenario:
    """Circle: N in 2..30 robots on a circle of random radius R in [R_min, R_min + 5] m (R_min >= 3 m, the
    smallest circle on which 0.5 m robots keep a gap), goals antipodal (the GA3C-CADRL/paper circle, at sizes
    and with robots it was not tuned on); mixed radii and speeds."""
    n = int(rng.integers(2, 31))
    starts, goals = _circle_layout(rng, n)
    radii, vp = _robots(rng, n)
    return _finish("circle", rng, starts, goals, radii, vp)


def mixed_speed_circle(rng: np.random.Generator) -> Scenario:
    """Mixed-speed circle: N in 4..30 on a random circle, antipodal goals, neighbours alternately slow
    (v_pref U[0.5, 0.7]) and fast (U[1.2, 1.5]), each robot small (r U[0.2, 0.3]) or large (U[0.4, 0.5]) by a
    coin flip: the mixed fleet that makes fast robots side-swipe slow neighbours (issue 31)."""
    n = int(rng.integers(4, 31))
    starts, goals = _circle_layout(rng, n)
    fast = (np.arange(n) + int(rng.integers(2))) % 2 == 1
    vp = np.where(fast, rng.uniform(1.2, V_MAX, n), rng.uniform(V_MIN, 0.7, n))
    radii = np.where(rng.random(n) < 0.5, rng.uniform(R_MIN, 0.3, n), rng.uniform(0.4, R_MAX, n))
    return _finish("mixed_speed_circle", rng, starts, goals, radii, vp)


def swap(rng: np.random.Generator) -> Scenario:
    """Swap: two columns of 1..15 rows W in [6, 12] m apart, rows 1.2-1.8 m apart, each robot's x jittered by
    up to 0.3 m; row k left <-> row k right (the paper's swap, Table 3, at random sizes); N = 2..30 even."""
    m = int(rng.integers(1, 16))
    width, spacing = rng.uniform(6.0, 12.0), rng.uniform(1.2, 1.8)
    y = (np.arange(m) - (m - 1) / 2.0) * spacing
    xl = -width / 2.0 + rng.uniform(-0.3, 0.3, m)
    xr = width / 2.0 + rng.uniform(-0.3, 0.3, m)
    starts = np.concatenate([np.stack([xl, y], 1), np.stack([xr, y], 1)])
    goals = np.concatenate([np.stack([-xl, y], 1), np.stack([-xr, y], 1)])
    rot = _rot(rng.uniform(0, 2 * math.pi))
    radii, vp = _robots(rng, 2 * m)
    return _finish("swap", rng, starts @ rot.T, goals @ rot.T, radii, vp)


def random_crowd(rng: np.random.Generator) -> Scenario:
    """Random crowd: N in 2..30 robots with starts and goals uniform in a square whose side gives a density
    of 0.04-0.25 robots per m^2 (side >= 6 m), start-goal >= min(4 m, 0.4 side) (the paper's random scenario,
    Fig. 7, at a random density)."""
    n = int(rng.integers(2, 31))
    side = max(6.0, math.sqrt(n / rng.uniform(0.04, 0.25)))
    radii, vp = _robots(rng, n)
    pt = _in_square(side / 2.0, radii)
    starts = _disks(rng, pt, radii)
    goals = _disks(rng, _far_goal(starts, pt, min(4.0, 0.4 * side)), radii)
    return _finish("random_crowd", rng, starts, goals, radii, vp)


def crossing_streams(rng: np.random.Generator) -> Scenario:
    """Crossing streams: two streams (N in 2..30 split between them) of 1 or 2 lanes (1.3 m apart), robots
    1.2-2.0 m apart along the stream, cross at the origin at an angle uniform in [30, 150] degrees (either
    side); the lead robot starts 4-6 m before the crossing, each goal lies straight ahead past it."""
    n = int(rng.integers(2, 31))
    theta = math.radians(rng.uniform(30.0, 150.0)) * (1.0 if rng.random() < 0.5 else -1.0)
    base = rng.uniform(0, 2 * math.pi)
    sizes = (n // 2, n - n // 2)
    starts, goals = [], []
    for direction, m in zip((base, base + theta), sizes, strict=True):
        if m == 0:
            continue
        lanes = 1 if m < 4 else int(rng.integers(1, 3))
        spacing, lead = rng.uniform(1.2, 2.0), rng.uniform(4.0, 6.0)
        u = np.array([math.cos(direction), math.sin(direction)])
        v = np.array([-u[1], u[0]])
        j = np.arange(m)
        row, lane = j // lanes, j % lanes
        rows = int(row.max()) + 1
        s = -(lead + row * spacing)[:, None] * u + ((lane - (lanes - 1) / 2.0) * 1.3)[:, None] * v
        starts.append(s)
        goals.append(s + (2.0 * lead + (rows - 1) * spacing) * u)
    radii, vp = _robots(rng, n)
    return _finish("crossing_streams", rng, np.concatenate(starts), np.concatenate(goals), radii, vp)


def _cluster(rng: np.random.Generator, radii: np.ndarray, center: np.ndarray) -> np.ndarray:
    spread = 0.9 * math.sqrt(len(radii)) + 0.6

    def pt(g: np.random.Generator, i: int) -> np.ndarray | None:
        p = g.uniform(-spread, spread, 2)
        return center + p if np.hypot(*p) <= spread else None

    return _disks(rng, pt, radii, what="a group")


def group_swap(rng: np.random.Generator) -> Scenario:
    """Group swap: two groups (N in 4..30 split between them), each a random blob, their centres D = blob
    sizes + 4-8 m apart, swap places keeping their shape; half the draws put a disk obstacle (r 0.3-1.0 m)
    between them (after the paper's group swap, Fig. 10)."""
    n = int(rng.integers(4, 31))
    ma = n // 2
    radii, vp = _robots(rng, n)
    spread = 0.9 * math.sqrt(n - ma) + 0.6 + R_MAX
    dist = 2.0 * spread + rng.uniform(4.0, 8.0)
    rot = _rot(rng.uniform(0, 2 * math.pi))
    ca, cb = rot @ np.array([-dist / 2.0, 0.0]), rot @ np.array([dist / 2.0, 0.0])
    sa, sb = _cluster(rng, radii[:ma], ca), _cluster(rng, radii[ma:], cb)
    starts = np.concatenate([sa, sb])
    goals = np.concatenate([sa - ca + cb, sb - cb + ca])
    oc = orad = None
    if rng.random() < 0.5:
        oc, orad = np.zeros((1, 2)), np.array([rng.uniform(0.3, 1.0)])
    return _finish("group_swap", rng, starts, goals, radii, vp, oc, orad)


def _shape(rng: np.random.Generator, kind: str, n: int, spacing: float) -> np.ndarray:
    """n slots of a formation, >= spacing apart, centred on the origin, randomly rotated."""
    if kind == "grid":
        k = int(math.ceil(math.sqrt(n)))
        j = np.arange(n)
        p = np.stack([j % k, j // k], 1) * spacing
    elif kind == "line":
        p = np.stack([np.arange(n) * spacing, np.zeros(n)], 1)
    elif kind == "ring":
        rr = max(spacing / (2.0 * math.sin(math.pi / n)), spacing) if n > 1 else 0.0
        a = 2 * math.pi * np.arange(n) / n
        p = rr * np.stack([np.cos(a), np.sin(a)], 1)
    else:  # wedge: a V of two arms at +-35 degrees
        j = np.arange(n)
        k = (j + 1) // 2
        side = np.where(j % 2 == 1, 1.0, -1.0)
        a = math.radians(35.0)
        p = np.stack([k * spacing * math.cos(a), side * k * spacing * math.sin(a)], 1)
    p = p - p.mean(axis=0)
    return p @ _rot(rng.uniform(0, 2 * math.pi)).T


def formation_change(rng: np.random.Generator) -> Scenario:
    """Formation change: N in 4..25 robots go from one formation (grid, line, ring or wedge, slots 1.3-2.0 m
    apart) to a different one whose centre is 0-8 m away, each robot to a random slot (after the paper's
    formation scenario, which reverses a grid)."""
    n = int(rng.integers(4, 26))
    kinds = ["grid", "line", "ring", "wedge"]
    a = kinds[int(rng.integers(4))]
    b = [k for k in kinds if k != a][int(rng.integers(3))]
    shift = rng.uniform(0.0, 8.0) * np.array([1.0, 0.0]) @ _rot(rng.uniform(0, 2 * math.pi)).T
    starts = _shape(rng, a, n, rng.uniform(1.3, 2.0)) - shift / 2.0
    goals = _shape(rng, b, n, rng.uniform(1.3, 2.0))[rng.permutation(n)] + shift / 2.0
    radii, vp = _robots(rng, n)
    return _finish("formation_change", rng, starts, goals, radii, vp)


def random_obstacles(rng: np.random.Generator) -> Scenario:
    """Random obstacles: 3-12 disk obstacles (r 0.3-1.0 m, >= 1.2 m apart so the largest robot passes every
    gap) in the middle of a 10-14 m square, N in 2..24 robots with starts and goals in the square, start-goal
    >= 4 m (after the SelComm random scene, paper Table 5)."""
    n = int(rng.integers(2, 25))
    half = rng.uniform(10.0, 14.0) / 2.0
    k = int(rng.integers(3, 13))
    orad = rng.uniform(0.3, 1.0, k)
    oc = _disks(rng, _in_square(0.8 * half, orad), orad, clearance=2.0 * R_MAX + 0.2, what="obstacles")
    radii, vp = _robots(rng, n)
    pt = _in_square(half, radii)
    starts = _disks(rng, pt, radii, oc, orad)
    goals = _disks(rng, _far_goal(starts, pt, 4.0), radii, oc, orad)
    return _finish("random_obstacles", rng, starts, goals, radii, vp, oc, orad)


def walls_doorway(rng: np.random.Generator) -> Scenario:
    """Wall with a doorway: a straight wall 12-20 m long of disks (r 0.3-0.45 m, 10 cm apart, so nothing
    slips through; see WALL_RADIUS) with one doorway 1.6-3.0 m wide (clear width) within 2 m of its middle;
    N in 2..10 robots, each starting 2-6 m from the wall and going to the other side on a straight line
    through the doorway (so the doorway is on every robot's way); half the draws start every robot on one
    side (one-way traffic), half on both (two-way traffic through one door)."""
    n = int(rng.integers(2, 11))
    half_len = rng.uniform(6.0, 10.0)
    rw = rng.uniform(*WALL_RADIUS)
    door_y, door_w = rng.uniform(-2.0, 2.0), rng.uniform(1.6, 3.0)
    lo, hi = door_y - door_w / 2.0 - rw, door_y + door_w / 2.0 + rw
    oc = np.concatenate([_wall(np.array([0.0, -half_len]), np.array([0.0, lo]), rw),
                         _wall(np.array([0.0, hi]), np.array([0.0, half_len]), rw)])
    orad = np.full(len(oc), rw)
    radii, vp = _robots(rng, n)
    one_way = rng.random() < 0.5
    side = np.where(rng.random(n) < 0.5, -1.0, 1.0) if not one_way else np.full(n, -1.0)

    def start(g: np.random.Generator, i: int) -> np.ndarray:
        return np.array([side[i] * g.uniform(2.0, 6.0), door_y + g.uniform(-3.0, 3.0)])

    starts = _disks(rng, start, radii, oc, orad)

    def goal(g: np.random.Generator, i: int) -> np.ndarray | None:
        through = np.array([0.0, door_y + g.uniform(-1.0, 1.0) * max(door_w / 2.0 - radii[i] - 0.1, 0.0)])
        p = through + (through - starts[i]) * g.uniform(0.6, 1.4)
        return p if 2.0 <= abs(p[0]) <= 7.0 and abs(p[1]) <= half_len - 1.0 else None

    goals = _disks(rng, goal, radii, oc, orad)
    rot = _rot(rng.uniform(0, 2 * math.pi))
    return _finish("walls_doorway", rng, starts @ rot.T, goals @ rot.T, radii, vp, oc @ rot.T, orad)


def corridor(rng: np.random.Generator) -> Scenario:
    """Corridor: two parallel walls of disks (r 0.3-0.45 m, 10 cm apart; see WALL_RADIUS) 6-12 m long with a
    clear width of 2.6-4.0 m; N in 2..12 robots start 0.5-4 m beyond either end and go to the far end, in the
    lanes of the corridor (straight lines that stay inside it): two-way traffic in a corridor."""
    n = int(rng.integers(2, 13))
    half_len, width = rng.uniform(3.0, 6.0), rng.uniform(2.6, 4.0)
    rw = rng.uniform(*WALL_RADIUS)
    yw = width / 2.0 + rw
    oc = np.concatenate([_wall(np.array([-half_len, s * yw]), np.array([half_len, s * yw]), rw)
                         for s in (-1.0, 1.0)])
    orad = np.full(len(oc), rw)
    radii, vp = _robots(rng, n)
    side = np.where(rng.random(n) < 0.5, -1.0, 1.0)

    def lane(g: np.random.Generator, i: int) -> float:
        return g.uniform(-1.0, 1.0) * (width / 2.0 - radii[i] - 0.1)

    def start(g: np.random.Generator, i: int) -> np.ndarray:
        return np.array([side[i] * (half_len + g.uniform(0.5, 4.0)), lane(g, i)])

    def goal(g: np.random.Generator, i: int) -> np.ndarray:
        return np.array([-side[i] * (half_len + g.uniform(0.5, 4.0)), lane(g, i)])

    starts = _disks(rng, start, radii, oc, orad)
    goals = _disks(rng, goal, radii, oc, orad)
    rot = _rot(rng.uniform(0, 2 * math.pi))
    return _finish("corridor", rng, starts @ rot.T, goals @ rot.T, radii, vp, oc @ rot.T, orad)


def _block(rng: np.random.Generator, center: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """A block ``size`` m across (<= 3 m): one disk, a square of 3 x 3 overlapping disks, or a bar of
    overlapping disks; returns (centres, radii)."""
    kind = int(rng.integers(3))
    if kind == 0:
        return center[None, :], np.array([size / 2.0])
    if kind == 1:
        g = np.linspace(-1.0, 1.0, 3) * size / 3.0
        xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
        r = np.full(9, size / 6.0 * 1.45)  # neighbours overlap: no gaps
        c = xy * ((size / 2.0 - r[0]) / (size / 3.0)) @ _rot(rng.uniform(0, math.pi)).T
        return center + c, r
    r0 = rng.uniform(0.3, 0.5)
    a = np.array([1.0, 0.0]) @ _rot(rng.uniform(0, math.pi)).T * (size / 2.0 - r0)
    c = np.linspace(-a, a, max(2, int(math.ceil(size / r0))))  # overlapping: a solid bar
    return center + c, np.full(len(c), r0)


def blocks(rng: np.random.Generator) -> Scenario:
    """Blocks: large static obstacles up to 3 m across (a disk of radius 0.75-1.5 m, a square of overlapping
    disks or a solid bar). Half the draws are a 4-way intersection (four 2-3 m blocks at the corners of a
    cross of streets 2.5-4 m wide, N in 2..24 robots from the ends of the streets to another street's end),
    half put 1-4 blocks at random in the middle of a 14 m square (N in 2..24, start-goal >= 5 m)."""
    n = int(rng.integers(2, 25))
    radii, vp = _robots(rng, n)
    cs, rs = [], []
    if rng.random() < 0.5:
        size, street = rng.uniform(2.0, 3.0), rng.uniform(2.5, 4.0)
        c = street / 2.0 + size / 2.0
        for sx in (-1.0, 1.0):
            for sy in (-1.0, 1.0):
                bc, br = _block(rng, np.array([sx * c, sy * c]), size)
                cs.append(bc)
                rs.append(br)
        oc, orad = np.concatenate(cs), np.concatenate(rs)
        arm = rng.integers(0, 4, n)
        arm_to = (arm + rng.integers(1, 4, n)) % 4
        edge = street / 2.0 + size

        def end(g: np.random.Generator, k: int, r: float) -> np.ndarray:
            along = edge + g.uniform(0.5, 5.0)
            lat = g.uniform(-1.0, 1.0) * (street / 2.0 - r - 0.1)
            u = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])[k]
            return along * u + lat * np.array([-u[1], u[0]])

        starts = _disks(rng, lambda g, i: end(g, int(arm[i]), radii[i]), radii, oc, orad)
        goals = _disks(rng, lambda g, i: end(g, int(arm_to[i]), radii[i]), radii, oc, orad)
        rot = _rot(rng.uniform(0, 2 * math.pi))
        return _finish("blocks", rng, starts @ rot.T, goals @ rot.T, radii, vp, oc @ rot.T, orad)
    k = int(rng.integers(1, 5))
    sizes = rng.uniform(1.5, 3.0, k)
    centers = _disks(rng, _in_square(4.0, sizes / 2.0), sizes / 2.0, clearance=1.5, what="blocks")
    for ctr, size in zip(centers, sizes, strict=True):
        bc, br = _block(rng, ctr, size)
        cs.append(bc)
        rs.append(br)
    oc, orad = np.concatenate(cs), np.concatenate(rs)
    pt = _in_square(7.0, radii)
    starts = _disks(rng, pt, radii, oc, orad)
    goals = _disks(rng, _far_goal(starts, pt, 5.0), radii, oc, orad)
    return _finish("blocks", rng, starts, goals, radii, vp, oc, orad)


def parked(rng: np.random.Generator) -> Scenario:
    """Parked robots: N in 4..30, of which 30-60 % are parked at their goals (start == goal). Half the draws
    park them at random in a square (density 0.05-0.2 robots per m^2, side >= 8 m) among moving robots with
    start-goal >= 4 m; half park them in a row across the middle (1.3-2.5 m apart) that the moving robots
    must pass, starting 2-6 m on one side and going 2-6 m past it (the end of a swap, issue 31)."""
    n = int(rng.integers(4, 31))
    k = int(np.clip(round(rng.uniform(0.3, 0.6) * n), 1, n - 1))
    radii, vp = _robots(rng, n)
    rp, rm = radii[:k], radii[k:]
    if rng.random() < 0.5:
        half = max(8.0, math.sqrt(n / rng.uniform(0.05, 0.2))) / 2.0
        ppos = _disks(rng, _in_square(half, rp), rp)
        pt = _in_square(half, rm)
        ms = _disks(rng, pt, rm, ppos, rp)
        mg = _disks(rng, _far_goal(ms, pt, 4.0), rm, ppos, rp)
    else:
        spacing = rng.uniform(1.3, 2.5)
        ppos = np.stack([np.zeros(k), (np.arange(k) - (k - 1) / 2.0) * spacing], 1)
        ppos[:, 0] += rng.uniform(-0.2, 0.2, k)
        span = (k - 1) / 2.0 * spacing + 1.0
        side = np.where(rng.random(n - k) < 0.5, -1.0, 1.0)
        ms = _disks(rng, lambda g, i: np.array([side[i] * g.uniform(2.0, 6.0), g.uniform(-span, span)]),
                    rm, ppos, rp)
        mg = _disks(rng, lambda g, i: np.array([-side[i] * g.uniform(2.0, 6.0), g.uniform(-span, span)]),
                    rm, ppos, rp)
        rot = _rot(rng.uniform(0, 2 * math.pi))
        ppos, ms, mg = ppos @ rot.T, ms @ rot.T, mg @ rot.T
    is_parked = np.arange(n) < k
    return _finish("parked", rng, np.concatenate([ppos, ms]), np.concatenate([ppos, mg]), radii, vp,
                   parked=is_parked)


FAMILIES: dict[str, Family] = {f.name: f for f in (
    Family("circle", circle, (2, 30), False, "circle of random radius, antipodal goals", 1),
    Family("swap", swap, (2, 30), False, "two columns swap row by row, random width and row spacing", 2),
    Family("random_crowd", random_crowd, (2, 30), False, "random starts/goals at a random density", 3),
    Family("crossing_streams", crossing_streams, (2, 30), False,
           "two 1-2 lane streams cross at a random angle in [30, 150] degrees", 4),
    Family("group_swap", group_swap, (4, 30), True,
           "two random groups swap places (half the draws with a disk between them)", 5),
    Family("formation_change", formation_change, (4, 25), False,
           "grid/line/ring/wedge to another formation, random slot assignment", 6),
    Family("random_obstacles", random_obstacles, (2, 24), True, "3-12 random disk obstacles in a square", 7),
    Family("walls_doorway", walls_doorway, (2, 10), True, "a wall of small disks with one doorway, two-way", 8),
    Family("corridor", corridor, (2, 12), True, "two-way traffic through a corridor of disk walls", 9),
    Family("blocks", blocks, (2, 24), True, "blocks up to 3 m across: a 4-way intersection or random", 10),
    Family("parked", parked, (4, 30), False, "30-60 % of the robots parked at their goals", 11),
    Family("mixed_speed_circle", mixed_speed_circle, (4, 30), False,
           "circle with alternating slow/fast and small/large robots", 12),
)}
"""Registry: family name -> :class:`Family` (``dmca scenario suite`` lists it). Streams never change."""


def get_family(name: str) -> Family:
    """The family ``name``; an unknown name is a one-line :class:`UserError`."""
    if name not in FAMILIES:
        raise UserError(f"unknown scene family {name!r}; choose one of: {', '.join(FAMILIES)}")
    return FAMILIES[name]


def draw_scene(family: str, rng: np.random.Generator) -> Scenario:
    """Draw one valid scene of ``family`` from ``rng`` (advancing it). A layout that does not fit is drawn
    again from the same generator, so a generator in a given state always gives the same scene."""
    from dmca.sim_world.scenario_io import validate_scenario

    fam = get_family(family)
    for _ in range(MAX_REDRAWS):
        try:
            s = fam.draw(rng)
            validate_scenario(s, source=f"general/{family}")
            return s
        except UserError:
            continue
    raise RuntimeError(f"general/{family}: no valid scene in {MAX_REDRAWS} draws (a generator bug)")


def family_rng(family: str, seed: int) -> np.random.Generator:
    """The generator of scene ``seed`` of ``family``: ``default_rng([seed, STREAM_BASE + stream])``."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise UserError(f"general/{family}: seed must be an integer >= 0, got {seed!r}")
    return np.random.default_rng([int(seed), STREAM_BASE + get_family(family).stream])


def scene(family: str, seed: int) -> Scenario:
    """Scene ``seed`` of ``family`` (deterministic), named ``FAMILY-nN-sSEED``."""
    from dataclasses import replace

    s = draw_scene(family, family_rng(family, seed))
    return replace(s, name=f"{s.name}-s{seed}")


__all__ = ["FAMILIES", "Family", "draw_scene", "family_rng", "get_family", "scene", "step_limit",
           "TRAINING_SEEDS", "R_MIN", "R_MAX", "V_MIN", "V_MAX", "N_MIN", "N_MAX"]
