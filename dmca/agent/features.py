"""The feature builder of DESIGN §3: the single implementation used by training, evaluation and the runtime.

Input is an :class:`Observation` (world frame, any neighbour order); output is the network's raw input in
the ego frame (origin at the agent, x-axis towards its goal). Normalisation lives inside the model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dmca.agent.observation import Observation
from dmca.agent.policy import IntentReplies
from dmca.sim_world.dynamics import wrap_angle

FEATURE_SPEC_VERSION = 1
EGO_DIM = 4
OBS_DIM = 7
COMM_DIM = 10
COMM_GOAL_DIM = 2
"""Extra communicated values of the richer variant: the neighbour's goal position in the ego frame."""


def comm_dim(comm_goal: bool) -> int:
    """Width of one communicated state: 10 (paper), 12 with the neighbour's goal (DESIGN §3 experiment)."""
    return COMM_DIM + (COMM_GOAL_DIM if comm_goal else 0)


@dataclass(frozen=True)
class FeatureSpec:
    """Feature-builder settings; they travel with every exported model (its card)."""

    k_obs: int = 10
    """Observed neighbours kept, nearest first, >= 1 (DESIGN §3)."""
    k_comm: int = 3
    """Communication candidates, nearest first, >= 1 (DESIGN §3)."""
    sense_radius: float = 10.0
    """Neighbours farther than this (to their edge), in metres, are not observed."""
    neighbor_radius: float = 6.0
    """Communication candidates lie within this centre distance, metres (DESIGN §3 r_neighbor)."""
    version: int = FEATURE_SPEC_VERSION
    comm_goal: bool = False
    """Append the linked neighbour's goal position, in the ego frame (m), to its communicated state
    (DESIGN §3's richer variant, an experiment; the paper's 10 values when False)."""

    def to_dict(self) -> dict:
        return {
            "k_obs": self.k_obs,
            "k_comm": self.k_comm,
            "sense_radius": self.sense_radius,
            "neighbor_radius": self.neighbor_radius,
            "version": self.version,
            "comm_goal": self.comm_goal,
        }


@dataclass
class Features:
    """Raw network inputs for A agents."""

    ego: np.ndarray
    """(A, 4) ``[dist_to_goal, v_pref, psi_rel, r]``."""
    obs: np.ndarray
    """(A, 1 + k_obs, 7): row 0 is ``s_obs_ego``, then neighbours nearest first."""
    obs_mask: np.ndarray
    """(A, 1 + k_obs) bool; row 0 is always True."""
    cand: np.ndarray
    """(A, k_comm, 7) ``s_obs`` of the communication candidates, nearest first."""
    cand_mask: np.ndarray
    """(A, k_comm) bool: a real candidate in the slot."""
    cand_ids: np.ndarray
    """(A, k_comm) int64 peer ids for the intent lookup, -1 empty."""
    goal_angle: np.ndarray
    """(A,) world-frame angle of the ego x-axis (towards the goal)."""


def build_features(obs: Observation, spec: FeatureSpec = FeatureSpec()) -> Features:
    """Ego-frame features for every row of ``obs`` (vectorised, no per-agent loop)."""
    A = obs.n
    to_goal = obs.goal - obs.pos
    dist = np.hypot(to_goal[:, 0], to_goal[:, 1])
    # At the goal the direction is undefined; the heading is the natural x-axis then.
    theta = np.where(dist > 1e-9, np.arctan2(to_goal[:, 1], to_goal[:, 0]), obs.heading)
    c, s = np.cos(theta), np.sin(theta)
    ego = np.empty((A, EGO_DIM))
    ego[:, 0], ego[:, 1], ego[:, 2], ego[:, 3] = dist, obs.v_pref, wrap_angle(obs.heading - theta), obs.radius

    # Every slot's features are computed in the sensing order and the rows are sorted once at the end: the
    # arithmetic is per slot, so this equals sorting first (bit for bit), and a decision at one agent is
    # bound by the number of numpy calls, not by their size.
    K = obs.k
    rel = obs.nb_pos - obs.pos[:, None, :]
    centre = np.hypot(rel[..., 0], rel[..., 1])
    edge = centre - obs.nb_radius
    seen = obs.nb_mask & (edge <= spec.sense_radius)
    r_j, r_i = obs.nb_radius, obs.radius[:, None]
    cs, ss = c[:, None, None], s[:, None, None]
    pv = np.empty((A, K, 4))  # [p_rel, v_rel], world frame
    pv[..., :2], pv[..., 2:] = rel, obs.nb_vel
    slot = np.empty((A, K, OBS_DIM))
    slot[..., 0:4:2] = cs * pv[..., 0::2] + ss * pv[..., 1::2]  # p_rel and v_rel rotated into the ego frame
    slot[..., 1:4:2] = -ss * pv[..., 0::2] + cs * pv[..., 1::2]
    slot[..., 4] = r_j
    slot[..., 5] = centre - r_i - r_j  # gap between the edges
    slot[..., 6] = r_i + r_j
    slot[~seen] = 0.0
    # Candidates: the nearest k_comm agents among all sensed neighbours (not only the k_obs kept ones), within
    # neighbor_radius (centre distance); obstacles never (DESIGN §3).
    cand_slot = seen & obs.nb_is_agent & (centre <= spec.neighbor_radius)

    # Every sensed slot, nearest first (stable: ties keep the sensing order). Row-wise gathers by plain fancy
    # indexing: np.take_along_axis costs ~10 us of Python per call.
    order = np.argsort(np.where(seen, edge, np.inf), axis=1, kind="stable")
    rows = np.arange(A)[:, None]
    all_feat, seen_s, is_cand = slot[rows, order], seen[rows, order], cand_slot[rows, order]
    # The attention sequence: the ego row, then the k_obs nearest (zero-padded when fewer slots exist).
    kept = min(K, spec.k_obs)
    seq = np.zeros((A, 1 + spec.k_obs, OBS_DIM))
    seq[:, 0, 2] = c * obs.vel[:, 0] + s * obs.vel[:, 1]  # own velocity, ego frame
    seq[:, 0, 3] = -s * obs.vel[:, 0] + c * obs.vel[:, 1]
    seq[:, 0, 4] = obs.radius
    seq[:, 0, 6] = 2 * obs.radius
    seq[:, 1 : 1 + kept] = all_feat[:, :kept]
    seq_mask = np.zeros((A, 1 + spec.k_obs), dtype=bool)
    seq_mask[:, 0] = True
    seq_mask[:, 1 : 1 + kept] = seen_s[:, :kept]

    # Stable partition: candidate slots first, in their (nearest-first) order; padded when fewer slots exist.
    corder = np.argsort(~is_cand, axis=1, kind="stable")[:, : spec.k_comm]
    taken = corder.shape[1]
    cand_mask = np.zeros((A, spec.k_comm), dtype=bool)
    cand_mask[:, :taken] = is_cand[rows, corder]
    cand = np.zeros((A, spec.k_comm, OBS_DIM))
    cand[:, :taken] = all_feat[rows, corder]
    cand[~cand_mask] = 0.0
    cand_ids = np.full((A, spec.k_comm), -1, dtype=np.int64)
    cand_ids[:, :taken] = obs.nb_id[rows, order[rows, corder]]
    cand_ids[~cand_mask] = -1
    return Features(ego, seq, seq_mask, cand, cand_mask, cand_ids, theta)


def comm_states(
    obs: Observation, feat: Features, replies: IntentReplies, links: np.ndarray, comm_goal: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Communicated states ``[s_obs_j, |g_j - p_i|, v_pref_j - v_pref_i, wrap(psi_j - psi_i)]`` (paper eq.),
    followed with ``comm_goal`` by ``g_j - p_i`` in the ego frame (x towards the own goal).

    Returns ``(comm (A, k_comm, 10 or 12), comm_mask (A, k_comm))`` in candidate order (nearest first); a
    slot counts only if it was linked *and* answered. Unlinked slots are zero.
    """
    mask = links & replies.ok & feat.cand_mask
    to_goal = replies.goal - obs.pos[:, None, :]
    comm = np.empty(feat.cand.shape[:2] + (comm_dim(comm_goal),))  # filled in place, as in build_features
    comm[..., :OBS_DIM] = feat.cand
    comm[..., OBS_DIM] = np.hypot(to_goal[..., 0], to_goal[..., 1])
    comm[..., OBS_DIM + 1] = replies.v_pref - obs.v_pref[:, None]
    comm[..., OBS_DIM + 2] = wrap_angle(replies.heading - obs.heading[:, None])
    if comm_goal:
        c, s = np.cos(feat.goal_angle)[:, None], np.sin(feat.goal_angle)[:, None]
        comm[..., COMM_DIM] = c * to_goal[..., 0] + s * to_goal[..., 1]
        comm[..., COMM_DIM + 1] = -s * to_goal[..., 0] + c * to_goal[..., 1]
    comm = np.where(mask[..., None], comm, 0.0)
    return comm, mask
