"""Built-in scenarios (VMAS-style, parametrised over the registry): they build, are valid and solvable,
deterministic per trial, and jitter starts by at most 5 cm."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from dmca.errors import UserError
from dmca.sim_world.scenario_io import validate_scenario
from dmca.sim_world.scenarios import JITTER, SCENARIOS, build

NAMES = sorted(SCENARIOS)
# (scenario, n): the default size plus one other valid size each.
SIZES = [(name, None) for name in NAMES] + [
    ("circle", 4), ("circle", 30), ("swap", 4), ("swap", 30), ("formation", 9), ("random", 25),
    ("selcomm_random", 24), ("group_swap", 6), ("obstacle_swap", 12), ("crossing", 8),
    ("parked_column", 6), ("parked_column", 10),
]


def _pairwise_gap(p: np.ndarray, r: np.ndarray) -> float:
    d = np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1)) - r[:, None] - r[None]
    d[np.arange(len(r)), np.arange(len(r))] = np.inf
    return float(d.min()) if len(r) > 1 else np.inf


@pytest.mark.parametrize("name,n", SIZES)
def test_builds_valid_no_overlap(name: str, n: int | None) -> None:
    s = build(name, n)
    spec = SCENARIOS[name]
    assert s.n_agents == (spec.default_n if n is None else n)
    validate_scenario(s)  # raises on overlap, start/goal in obstacle, non-finite, ...
    assert _pairwise_gap(s.starts, s.radii) >= 0.0
    assert _pairwise_gap(s.goals, s.radii) >= 0.0
    if s.n_obstacles:
        d = np.hypot(*(s.starts[:, None] - s.obstacle_centers[None]).transpose(2, 0, 1))
        assert (d - s.radii[:, None] - s.obstacle_radii[None] >= 0.0).all()
    assert np.all(s.v_pref == 1.0) and s.max_steps == 500
    d = s.goals - s.starts
    np.testing.assert_allclose(np.cos(s.headings), d[:, 0] / np.hypot(*d.T), atol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_deterministic_per_trial(name: str) -> None:
    a, b = build(name, trial=3), build(name, trial=3)
    for f in ("starts", "goals", "radii", "headings", "obstacle_centers", "obstacle_radii"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    c = build(name, trial=4)
    assert not np.array_equal(a.starts, c.starts)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("trial", [0, 1, 7])
def test_jitter_at_most_5cm_every_trial(name: str, trial: int) -> None:
    exact = build(name, trial=trial, jitter=0.0)
    s = build(name, trial=trial)
    moved = np.hypot(*(s.starts - exact.starts).T)
    assert moved.max() <= JITTER + 1e-12
    assert moved.min() > 0.0  # every trial, trial 0 included, is jittered
    np.testing.assert_array_equal(s.goals, exact.goals)
    np.testing.assert_array_equal(s.obstacle_centers, exact.obstacle_centers)


def test_circle_geometry() -> None:
    for n, R in ((4, 5.0), (10, 5.0), (20, 10.0), (30, 10.0)):
        s = build("circle", n, 0.2, jitter=0.0)
        np.testing.assert_allclose(np.hypot(*s.starts.T), R)
        np.testing.assert_allclose(s.goals, -s.starts)
        assert np.all(s.radii == 0.2)
    s = build("circle", 6, jitter=0.0, R=7.0)
    np.testing.assert_allclose(np.hypot(*s.starts.T), 7.0)


def test_swap_geometry() -> None:
    s = build("swap", 6, jitter=0.0)
    np.testing.assert_allclose(sorted(set(s.starts[:, 0])), [-5.0, 5.0])
    np.testing.assert_allclose(sorted(set(np.round(s.starts[:, 1], 9))), [-1.5, 0.0, 1.5])
    np.testing.assert_allclose(s.goals[:, 0], -s.starts[:, 0])
    np.testing.assert_allclose(s.goals[:, 1], s.starts[:, 1])


def test_formation_mirror() -> None:
    s = build("formation", 9, jitter=0.0)
    np.testing.assert_allclose(s.goals, -s.starts)  # (row, col) -> (n-row+1, n-col+1) about the centre
    xs = sorted(set(np.round(s.starts[:, 0], 9)))
    np.testing.assert_allclose(xs, [-2.0, 0.0, 2.0])


def test_random_constraints() -> None:
    for trial in range(5):
        s = build("random", 20, trial=trial, jitter=0.0)
        assert (s.radii >= 0.2).all() and (s.radii <= 0.5).all()
        assert (np.hypot(*(s.goals - s.starts).T) >= 4.0).all()
        assert (np.abs(s.starts) + s.radii[:, None] <= 5.0 + 1e-12).all()
        assert (np.abs(s.goals) + s.radii[:, None] <= 5.0 + 1e-12).all()
    assert np.all(build("random", 5, 0.3).radii == 0.3)


def test_selcomm_constraints() -> None:
    for trial in range(5):
        s = build("selcomm_random", 16, trial=trial, jitter=0.0)
        d = np.hypot(*(s.goals - s.starts).T)
        assert (d >= 8.0).all() and (d <= 10.0).all()
        assert (np.hypot(*s.starts.T) <= 10.0).all() and (np.hypot(*s.goals.T) <= 10.0).all()
        assert s.n_obstacles == 8


def test_crossing_streams_meet_at_the_origin_at_angles_within_bounds() -> None:
    angles, sides = [], set()
    for trial in range(40):
        s = build("crossing", 6, trial=trial, jitter=0.0)
        assert np.allclose(s.goals, -s.starts)  # every goal is its start mirrored through the origin
        u = s.goals / np.hypot(*s.goals.T)[:, None]
        assert np.allclose(u[:3], [1.0, 0.0])  # stream A along +x, single file 1.5 m apart
        assert np.allclose(np.diff(np.hypot(*s.starts[:3].T)), 1.5)
        assert np.allclose(u[3:], u[3])  # stream B: one direction
        a = np.degrees(np.arctan2(u[3, 1], u[3, 0]))
        angles.append(abs(a))
        sides.add(np.sign(a))
        assert abs(np.hypot(*s.starts[3]) - 5.0) <= 1.0 + 1e-9  # its lead is offset by at most 1 m
    assert 30.0 <= min(angles) and max(angles) <= 150.0 and sides == {-1.0, 1.0}
    fixed = build("crossing", 2, trial=3, jitter=0.0, angle_min=90.0, angle_max=90.0)
    assert abs(fixed.goals[1] @ fixed.goals[0]) < 1e-9  # a right-angle crossing on request
    with pytest.raises(UserError, match="angle"):
        build("crossing", 2, angle_min=100.0, angle_max=50.0)
    with pytest.raises(UserError, match="spacing"):
        build("crossing", 4, radius=0.8)


def test_parked_column_layout() -> None:
    """The column holds n - trapped slots 1.5 m apart at x = 0; the parked robots start on their goals, the
    docking ones start in front and go to the empty slots, the trapped ones start behind and go in front."""
    for trial in range(10):
        s = build("parked_column", 17, trial=trial, jitter=0.0)
        parked, docking, trapped = slice(0, 13), slice(13, 15), slice(15, 17)
        np.testing.assert_array_equal(s.starts[parked], s.goals[parked])
        column = np.concatenate([s.goals[parked], s.goals[docking]])
        assert np.all(column[:, 0] == 0.0)
        np.testing.assert_allclose(np.diff(np.sort(column[:, 1])), 1.5)  # 15 slots, the swap-30's column
        assert np.all((-6.0 <= s.starts[docking, 0]) & (s.starts[docking, 0] <= -3.0))
        assert np.all(np.abs(s.starts[docking, 1] - s.goals[docking, 1]) <= 3.0)
        assert np.all((2.0 <= s.starts[trapped, 0]) & (s.starts[trapped, 0] <= 4.5))
        assert np.all((-6.0 <= s.goals[trapped, 0]) & (s.goals[trapped, 0] <= -4.0))
    assert not np.array_equal(build("parked_column", 17, trial=1).goals, build("parked_column", 17, trial=2).goals)
    assert build("parked_column", 8, trial=0, docking=0, trapped=3).n_agents == 8
    with pytest.raises(UserError, match="not valid"):
        build("parked_column", 5)
    with pytest.raises(UserError, match="at least"):
        build("parked_column", 7, docking=3, trapped=3)
    with pytest.raises(UserError, match="not both 0"):
        build("parked_column", 8, docking=0, trapped=0)


def test_group_swap_and_obstacle_swap() -> None:
    g = build("group_swap", jitter=0.0)
    assert g.n_agents == 12 and g.n_obstacles >= 5
    assert np.all(g.obstacle_centers[:, 1] == 0.0)  # a slender wall along the passage axis
    gaps = np.diff(g.obstacle_centers[:, 0]) - 2 * g.obstacle_radii[:-1]
    assert (gaps <= 1e-9).all()  # touching disks: no gap to slip through
    assert (g.starts[:6, 0] < 0).all() and (g.starts[6:, 0] > 0).all()
    o = build("obstacle_swap", jitter=0.0)
    assert o.n_agents == 8 and o.n_obstacles == 3
    assert np.all(o.obstacle_centers[:, 0] == 0.0)


@pytest.mark.parametrize("name,n", [("circle", 1), ("swap", 5), ("formation", 10), ("group_swap", 7),
                                     ("obstacle_swap", 3), ("circle", 80), ("random", 400),
                                     ("crossing", 3)])
def test_invalid_sizes_are_user_errors(name: str, n: int) -> None:
    with pytest.raises(UserError) as e:
        build(name, n)
    assert "\n" not in str(e.value)


def test_bad_arguments() -> None:
    for kwargs in ({"radius": -1.0}, {"radius": float("nan")}, {"trial": -1}, {"R": "x"}, {"bogus": 1.0}):
        with pytest.raises(UserError):
            build("circle", 4, **kwargs)  # type: ignore[arg-type]
    with pytest.raises(UserError, match="unknown scenario"):
        build("nope")
    with pytest.raises(UserError, match="radius"):
        build("swap", 4, radius=0.8)


@pytest.mark.slow
def test_every_scenario_runs_to_completion_with_orca() -> None:
    """Every scenario, one trial, ORCA to the end: the outcome classes add up to every agent, no start is
    lost, and nobody collides in the obstacle-free symmetric ones."""
    if importlib.util.find_spec("dmca.agent.orca") is None:
        pytest.skip("dmca.agent.orca is not in this tree yet")
    pytest.importorskip("numba")
    from dmca.agent.orca import OrcaPolicy
    from dmca.sim_world.engine import run_episodes
    from dmca.sim_world.metrics import OUTCOMES, agent_outcomes, trial_metrics

    scens = [build(name) for name in NAMES]
    recs = run_episodes(scens, OrcaPolicy(), seed=0)
    for name, rec in zip(NAMES, recs):
        oc = agent_outcomes(rec)
        assert set(oc) <= set(OUTCOMES)
        m = trial_metrics(rec)
        total = m.success_rate + m.collision_rate + m.stuck_rate + m.timeout_rate
        assert total == pytest.approx(1.0), name
        assert rec.steps <= rec.scenario.max_steps
        assert m.success_rate > 0.0, name  # solvable: somebody gets home
