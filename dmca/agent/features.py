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

    rel = obs.nb_pos - obs.pos[:, None, :]
    centre = np.hypot(rel[..., 0], rel[..., 1])
    edge = centre - obs.nb_radius
    seen = obs.nb_mask & (edge <= spec.sense_radius)
    key = np.where(seen, edge, np.inf)
    # Every sensed slot, nearest first (stable: ties keep the sensing order).
    order = np.argsort(key, axis=1, kind="stable")
    # Row-wise gathers by plain fancy indexing: np.take_along_axis costs ~10 us of Python per call, and one
    # decision makes ten of them.
    rows = np.arange(A)[:, None]
    g = lambda a: a[rows, order]  # noqa: E731
    seen_s = g(seen)
    # Filled column by column into preallocated arrays: each np.stack / np.concatenate costs ~5 us of
    # Python at one agent, more than the arithmetic (same operations, bit-identical results).
    cs, ss = c[:, None], s[:, None]
    rel_s, vel_s = g(rel), g(obs.nb_vel)
    r_j = g(obs.nb_radius)
    r_i = obs.radius[:, None]
    centre_s = g(centre)
    all_feat = np.empty(rel_s.shape[:2] + (OBS_DIM,))
    all_feat[..., 0] = cs * rel_s[..., 0] + ss * rel_s[..., 1]  # p_rel, rotated into the ego frame
    all_feat[..., 1] = -ss * rel_s[..., 0] + cs * rel_s[..., 1]
    all_feat[..., 2] = cs * vel_s[..., 0] + ss * vel_s[..., 1]  # v_rel, ego frame
    all_feat[..., 3] = -ss * vel_s[..., 0] + cs * vel_s[..., 1]
    all_feat[..., 4] = r_j
    all_feat[..., 5] = centre_s - r_i - r_j  # gap between the edges
    all_feat[..., 6] = r_i + r_j
    all_feat = np.where(seen_s[..., None], all_feat, 0.0)
    # The attention sequence: the ego row, then the k_obs nearest (zero-padded when fewer slots exist).
    kept = min(obs.k, spec.k_obs)
    seq = np.zeros((A, 1 + spec.k_obs, OBS_DIM))
    seq[:, 0, 2] = c * obs.vel[:, 0] + s * obs.vel[:, 1]  # own velocity, ego frame
    seq[:, 0, 3] = -s * obs.vel[:, 0] + c * obs.vel[:, 1]
    seq[:, 0, 4] = obs.radius
    seq[:, 0, 6] = 2 * obs.radius
    seq[:, 1 : 1 + kept] = all_feat[:, :kept]
    seq_mask = np.zeros((A, 1 + spec.k_obs), dtype=bool)
    seq_mask[:, 0] = True
    seq_mask[:, 1 : 1 + kept] = seen_s[:, :kept]

    # Candidates: the nearest k_comm agents among all sensed neighbours (not only the k_obs kept ones), within
    # neighbor_radius (centre distance); obstacles never (DESIGN §3).
    is_cand = seen_s & g(obs.nb_is_agent) & (centre_s <= spec.neighbor_radius)
    # Stable partition: candidate slots first, in their (nearest-first) order.
    corder = np.argsort(~is_cand, axis=1, kind="stable")[:, : spec.k_comm]
    cand_mask = is_cand[rows, corder]
    cand = np.where(cand_mask[..., None], all_feat[rows, corder], 0.0)
    ids = g(obs.nb_id)[rows, corder]
    cand_ids = np.where(cand_mask, ids, -1).astype(np.int64)
    if cand.shape[1] < spec.k_comm:  # fewer sensed slots than candidate slots
        pad = spec.k_comm - cand.shape[1]
        cand = np.concatenate([cand, np.zeros((A, pad, OBS_DIM))], axis=1)
        cand_mask = np.concatenate([cand_mask, np.zeros((A, pad), dtype=bool)], axis=1)
        cand_ids = np.concatenate([cand_ids, -np.ones((A, pad), dtype=np.int64)], axis=1)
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
