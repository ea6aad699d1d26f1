"""The feature builder (DESIGN §3) on hand-computed cases: ego frame, s_ego, s_obs_j, s_obs_ego, candidates,
communicated states."""

from __future__ import annotations

import numpy as np
import pytest

from dmca.agent.features import COMM_DIM, EGO_DIM, OBS_DIM, FeatureSpec, build_features, comm_dim, comm_states
from dmca.agent.observation import Observation
from dmca.agent.policy import IntentReplies
from dmca.sim_world.sensing import sense

PI = np.pi


def make_obs(
    pos: tuple[float, float],
    goal: tuple[float, float],
    heading: float,
    vel: tuple[float, float],
    radius: float,
    v_pref: float,
    neighbours: list[tuple],
    k: int | None = None,
) -> Observation:
    """One deciding agent; neighbours are (x, y, vx, vy, r, is_agent, id) in any order."""
    k = len(neighbours) if k is None else k
    nb = np.zeros((1, k, 7))
    mask = np.zeros((1, k), dtype=bool)
    for q, row in enumerate(neighbours):
        nb[0, q] = row
        mask[0, q] = True
    return Observation(
        pos=np.array([pos], dtype=np.float64),
        vel=np.array([vel], dtype=np.float64),
        heading=np.array([heading]),
        radius=np.array([radius]),
        v_pref=np.array([v_pref]),
        goal=np.array([goal], dtype=np.float64),
        nb_pos=nb[..., 0:2].copy(),
        nb_vel=nb[..., 2:4].copy(),
        nb_radius=nb[..., 4].copy(),
        nb_is_agent=nb[..., 5].astype(bool),
        nb_id=np.where(mask, nb[..., 6], -1).astype(np.int64),
        nb_mask=mask,
    )


# Ego agent at (1, 1), goal (1, 5): the ego x-axis is world +y, the ego y-axis is world -x.
# A world vector (x, y) is (y, -x) in the ego frame.
EGO = dict(pos=(1.0, 1.0), goal=(1.0, 5.0), heading=0.0, vel=(0.5, 0.0), radius=0.5, v_pref=1.2)
NEIGHBOURS = [
    # x, y, vx, vy, r, is_agent, id
    (1.0, -2.0, 0.0, 0.0, 1.0, 0, 7),  # obstacle: rel (0, -3), edge 2.0, gap 1.5
    (3.0, 1.0, 0.0, -1.0, 0.3, 1, 11),  # agent: rel (2, 0), edge 1.7, gap 1.2
    (1.0, 2.5, 0.2, 0.1, 0.3, 1, 12),  # agent: rel (0, 1.5), edge 1.2, gap 0.7
    (8.0, 1.0, 0.0, 0.0, 0.5, 1, 13),  # agent: rel (7, 0), edge 6.5, gap 6.0 (observed, not a candidate)
]


def test_dimensions() -> None:
    assert (EGO_DIM, OBS_DIM, COMM_DIM) == (4, 7, 10)


def test_hand_computed_features() -> None:
    obs = make_obs(**EGO, neighbours=NEIGHBOURS)
    f = build_features(obs, FeatureSpec(k_obs=5, k_comm=3))
    assert f.goal_angle[0] == pytest.approx(PI / 2)
    # s_ego = [dist_to_goal, v_pref, psi_rel, r]: heading world +x is -pi/2 relative to the goal direction.
    np.testing.assert_allclose(f.ego, [[4.0, 1.2, -PI / 2, 0.5]], atol=1e-12)
    assert f.obs.shape == (1, 6, 7) and f.obs_mask.shape == (1, 6)
    expected = np.array([
        [0.0, 0.0, 0.0, -0.5, 0.5, 0.0, 1.0],  # s_obs_ego: own velocity (0.5, 0) world is (0, -0.5) ego
        [1.5, 0.0, 0.1, -0.2, 0.3, 0.7, 0.8],  # agent 12 (edge 1.2)
        [0.0, -2.0, -1.0, 0.0, 0.3, 1.2, 0.8],  # agent 11 (edge 1.7)
        [-3.0, 0.0, 0.0, 0.0, 1.0, 1.5, 1.5],  # obstacle 7 (edge 2.0)
        [0.0, -7.0, 0.0, 0.0, 0.5, 6.0, 1.0],  # agent 13 (edge 6.5)
        [0.0] * 7,  # padding
    ])
    np.testing.assert_allclose(f.obs[0], expected, atol=1e-12)
    assert f.obs_mask[0].tolist() == [True, True, True, True, True, False]
    # Candidates: agents within 6 m centre distance, nearest first; obstacles never.
    assert f.cand_ids[0].tolist() == [12, 11, -1]
    assert f.cand_mask[0].tolist() == [True, True, False]
    np.testing.assert_allclose(f.cand[0, :2], expected[1:3], atol=1e-12)
    np.testing.assert_array_equal(f.cand[0, 2], 0.0)


def test_ego_frame_rotation_general_angle() -> None:
    # Goal direction 30 degrees; a neighbour straight ahead along it is at ego (d, 0).
    th = PI / 6
    d = np.array([np.cos(th), np.sin(th)])
    nb_pos = 2.0 * d
    perp_v = np.array([-np.sin(th), np.cos(th)])  # world velocity towards the ego +y axis
    obs = make_obs((0.0, 0.0), tuple(10 * d), heading=th + 0.3, vel=tuple(0.7 * d), radius=0.2, v_pref=1.0,
                   neighbours=[(*nb_pos, *perp_v, 0.4, 1, 3)])
    f = build_features(obs)
    np.testing.assert_allclose(f.ego[0], [10.0, 1.0, 0.3, 0.2], atol=1e-12)
    np.testing.assert_allclose(f.obs[0, 0], [0, 0, 0.7, 0, 0.2, 0, 0.4], atol=1e-12)
    np.testing.assert_allclose(f.obs[0, 1], [2.0, 0.0, 0.0, 1.0, 0.4, 1.4, 0.6], atol=1e-12)


def test_psi_rel_is_wrapped() -> None:
    # Goal direction -170 deg, heading +170 deg: relative heading is -20 deg, not 340.
    g = np.deg2rad(-170.0)
    obs = make_obs((0.0, 0.0), (np.cos(g), np.sin(g)), heading=np.deg2rad(170.0), vel=(0.0, 0.0), radius=0.3,
                   v_pref=1.0, neighbours=[], k=2)
    f = build_features(obs)
    assert f.ego[0, 2] == pytest.approx(np.deg2rad(-20.0))


def test_at_goal_the_heading_is_the_x_axis() -> None:
    obs = make_obs((2.0, 3.0), (2.0, 3.0), heading=PI / 2, vel=(0.0, 0.0), radius=0.3, v_pref=1.0,
                   neighbours=[(2.0, 5.0, 0.0, 0.0, 0.3, 1, 1)])
    f = build_features(obs)
    assert f.goal_angle[0] == pytest.approx(PI / 2)
    np.testing.assert_allclose(f.ego[0], [0.0, 1.0, 0.0, 0.3], atol=1e-12)
    np.testing.assert_allclose(f.obs[0, 1, :2], [2.0, 0.0], atol=1e-12)


def test_k_obs_truncation_keeps_the_nearest() -> None:
    obs = make_obs(**EGO, neighbours=NEIGHBOURS)
    f = build_features(obs, FeatureSpec(k_obs=2, k_comm=3))
    assert f.obs.shape == (1, 3, 7)
    assert f.obs_mask[0].tolist() == [True, True, True]
    np.testing.assert_allclose(f.obs[0, 1:, 5], [0.7, 1.2], atol=1e-12)  # gaps of agents 12 and 11


def test_sense_radius_cut_in_the_feature_builder() -> None:
    obs = make_obs(**EGO, neighbours=NEIGHBOURS)
    f = build_features(obs, FeatureSpec(k_obs=10, sense_radius=1.8))
    assert f.obs_mask[0].tolist() == [True, True, True] + [False] * 8  # edges 1.2 and 1.7 only
    np.testing.assert_array_equal(f.obs[0, 3:], 0.0)


def test_candidates_nearest_k_comm_agents_within_neighbor_radius() -> None:
    # Five agents at centre distances 1..5 m plus one at 6.5 m and obstacles in between.
    nbs = [(0.0, float(d), 0.0, 0.0, 0.2, 1, 100 + d) for d in (5, 3, 1, 4, 2)]
    nbs += [(0.0, 6.5, 0.0, 0.0, 0.2, 1, 106), (0.5, 0.0, 0.0, 0.0, 0.1, 0, 0),
            (0.0, -2.5, 0.0, 0.0, 0.1, 0, 1)]
    obs = make_obs((0.0, 0.0), (10.0, 0.0), 0.0, (0.0, 0.0), 0.2, 1.0, nbs)
    f = build_features(obs, FeatureSpec(k_obs=10, k_comm=3))
    assert f.cand_ids[0].tolist() == [101, 102, 103]
    assert f.cand_mask[0].all()
    f = build_features(obs, FeatureSpec(k_obs=10, k_comm=7))
    assert f.cand_ids[0].tolist() == [101, 102, 103, 104, 105, -1, -1]  # 6.5 m is out, obstacles never
    assert f.cand_mask[0].tolist() == [True] * 5 + [False] * 2
    np.testing.assert_array_equal(f.cand[0, 5:], 0.0)
    f = build_features(obs, FeatureSpec(k_obs=10, k_comm=3, neighbor_radius=6.5))
    assert f.cand_ids[0].tolist() == [101, 102, 103]
    # Candidate rows are the candidates' s_obs rows.
    f = build_features(obs, FeatureSpec(k_obs=10, k_comm=2))
    expected = [[0, 1, 0, 0, 0.2, 0.6, 0.4], [0, 2, 0, 0, 0.2, 1.6, 0.4]]
    np.testing.assert_allclose(f.cand[0], expected, atol=1e-12)


def test_candidates_are_not_limited_to_the_kept_k_obs_slots() -> None:
    # The two nearest are obstacles; with k_obs = 2 the agents are not in the attention sequence, but they are
    # still the nearest agents within 6 m and so the communication candidates (DESIGN §3).
    nbs = [(0.0, 1.0, 0, 0, 0.1, 0, 0), (0.0, -1.0, 0, 0, 0.1, 0, 1), (3.0, 0.0, 0, 0, 0.2, 1, 9),
           (0.0, 4.0, 0, 0, 0.2, 1, 8)]
    obs = make_obs((0.0, 0.0), (10.0, 0.0), 0.0, (0.0, 0.0), 0.2, 1.0, nbs)
    f = build_features(obs, FeatureSpec(k_obs=2, k_comm=3))
    assert f.obs_mask[0].tolist() == [True, True, True]
    assert f.cand_ids[0].tolist() == [9, 8, -1]
    np.testing.assert_allclose(f.cand[0, 0], [3, 0, 0, 0, 0.2, 2.6, 0.4], atol=1e-12)


def test_tiny_k_obs_still_fills_k_comm_slots() -> None:
    obs = make_obs(**EGO, neighbours=NEIGHBOURS)
    f = build_features(obs, FeatureSpec(k_obs=1, k_comm=3))
    assert f.cand.shape == (1, 3, 7) and f.cand_ids.shape == (1, 3)
    assert f.cand_ids[0].tolist() == [12, 11, -1]


def test_batch_of_rows_matches_single_rows() -> None:
    rng = np.random.default_rng(3)
    B, N = 2, 12
    pos = rng.uniform(0, 8, size=(B, N, 2))
    obs = sense(pos, rng.normal(size=(B, N, 2)), rng.uniform(-PI, PI, size=(B, N)),
                rng.uniform(0.2, 0.5, (B, N)), np.ones((B, N)), rng.uniform(0, 8, size=(B, N, 2)),
                np.ones((B, N), dtype=bool), rng.uniform(0, 8, size=(B, 3, 2)), np.full((B, 3), 0.4),
                np.ones((B, 3), dtype=bool))
    full = build_features(obs)
    for row in (0, 5, 13, 23):
        one = build_features(obs.take(np.array([row])))
        for name in full.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(full, name)[row], getattr(one, name)[0], err_msg=name)


def test_comm_states_values_and_masks() -> None:
    obs = make_obs(**EGO, neighbours=NEIGHBOURS)
    f = build_features(obs, FeatureSpec(k_obs=10, k_comm=3))
    assert f.cand_ids[0].tolist() == [12, 11, -1]
    replies = IntentReplies(
        goal=np.array([[[4.0, 5.0], [1.0, -2.0], [0.0, 0.0]]]),
        v_pref=np.array([[1.0, 1.5, 0.0]]),
        heading=np.array([[3.0, -3.0, 0.0]]),
        ok=np.array([[True, True, False]]),
    )
    links = np.array([[True, True, True]])
    comm, mask = comm_states(obs, f, replies, links)
    assert comm.shape == (1, 3, 10)
    assert mask[0].tolist() == [True, True, False]
    # [s_obs_j, |g_j - p_i|, v_pref_j - v_pref_i, wrap(psi_j - psi_i)] with p_i = (1, 1), v_pref 1.2, psi_i 0.
    np.testing.assert_allclose(comm[0, 0], [1.5, 0, 0.1, -0.2, 0.3, 0.7, 0.8, 5.0, -0.2, 3.0], atol=1e-12)
    np.testing.assert_allclose(comm[0, 1], [0, -2, -1, 0, 0.3, 1.2, 0.8, 3.0, 0.3, -3.0], atol=1e-12)
    np.testing.assert_array_equal(comm[0, 2], 0.0)
    # Not linked, or linked but unanswered: zero and masked.
    comm, mask = comm_states(obs, f, replies, np.array([[False, True, False]]))
    assert mask[0].tolist() == [False, True, False]
    np.testing.assert_array_equal(comm[0, 0], 0.0)
    replies.ok[0, 1] = False
    comm, mask = comm_states(obs, f, replies, links)
    assert mask[0].tolist() == [True, False, False]
    np.testing.assert_array_equal(comm[0, 1], 0.0)


def test_comm_states_heading_difference_is_wrapped() -> None:
    obs = make_obs((0.0, 0.0), (5.0, 0.0), heading=3.0, vel=(0.0, 0.0), radius=0.3, v_pref=1.0,
                   neighbours=[(2.0, 0.0, 0, 0, 0.3, 1, 4)])
    f = build_features(obs, FeatureSpec(k_comm=1))
    replies = IntentReplies(goal=np.array([[[0.0, 0.0]]]), v_pref=np.array([[1.0]]),
                            heading=np.array([[-3.0]]), ok=np.array([[True]]))
    comm, _ = comm_states(obs, f, replies, np.array([[True]]))
    assert comm[0, 0, 9] == pytest.approx(2 * PI - 6.0)
    assert comm[0, 0, 7] == pytest.approx(0.0)


def test_comm_goal_appends_the_neighbours_goal_in_the_ego_frame() -> None:
    # Ego at the origin heading for (0, 5): the ego x-axis is world +y, its y-axis world -x.
    obs = make_obs((0.0, 0.0), (0.0, 5.0), heading=1.0, vel=(0.0, 0.0), radius=0.3, v_pref=1.0,
                   neighbours=[(2.0, 0.0, 0, 0, 0.3, 1, 4), (0.0, 3.0, 0, 0, 0.3, 1, 5)])
    f = build_features(obs, FeatureSpec(k_comm=2))
    replies = IntentReplies(goal=np.array([[[3.0, 4.0], [-1.0, 0.0]]]), v_pref=np.array([[1.0, 1.0]]),
                            heading=np.array([[0.0, 0.0]]), ok=np.array([[True, True]]))
    links = np.array([[True, False]])
    paper, mask = comm_states(obs, f, replies, links)
    rich, rich_mask = comm_states(obs, f, replies, links, comm_goal=True)
    assert paper.shape == (1, 2, COMM_DIM) and rich.shape == (1, 2, comm_dim(True)) == (1, 2, 12)
    np.testing.assert_array_equal(rich_mask, mask)
    np.testing.assert_array_equal(rich[..., :COMM_DIM], paper)  # the paper's 10 values are unchanged
    np.testing.assert_allclose(rich[0, 0, COMM_DIM:], [4.0, -3.0], atol=1e-12)  # g_j - p_i = (3, 4) world
    np.testing.assert_array_equal(rich[0, 1], 0.0)  # not linked: nothing, the goal included
    assert FeatureSpec(comm_goal=True).to_dict()["comm_goal"] is True
