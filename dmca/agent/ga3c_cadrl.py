"""The published GA3C-CADRL policy (name ``"ga3c-cadrl"``): its own observation and its network, via onnxruntime.

The network is the IROS18 checkpoint (``GA3C-CADRL-10``) that ships in the PyPI package gym-collision-avoidance
0.0.3 (MIT licence), converted once by ``scripts/convert_ga3c_cadrl.py`` to ``models/ga3c-cadrl.onnx``; its card
``models/ga3c-cadrl.json`` names the source, the licence, the checkpoint and the input layout. No TensorFlow or
torch at run time.

GA3C-CADRL sees the world as gym-collision-avoidance builds it (``Agent.get_ref``, ``Dynamics.update_ego_frame``,
``OtherAgentsStatesSensor`` with ``agent_sorting_method="closest_last"``, ``max_num_other_agents_observed=19``,
the settings of its ``GA3C-CADRL-10`` entry in ``experiments/src/env_utils.py``). :func:`ga3c_observation` builds
that 138-vector from our :class:`~dmca.agent.observation.Observation`:

* ``x[0]``: ``n``, the number of other agents in the sequence (at most 19), the LSTM's sequence length;
* ``x[1:5]``: ``[dist_to_goal, heading_ego_frame, pref_speed, radius]``; the ego frame has its x-axis from the
  agent to its goal, ``heading_ego_frame`` is wrapped to [-pi, pi) as the package's ``util.wrap`` does;
* ``x[5 + 7k : 12 + 7k]`` for ``k < n``: ``[p_par, p_orth, v_par, v_orth, r_j, r_i + r_j, |p_j - p_i| - r_i - r_j]``
  in the ego frame; zeros beyond ``n``. The 19 nearest by ``(round(gap, 2), p_orth)`` are kept, then ordered
  farthest first, closest last, by ``(-round(gap, 2), p_orth)`` (the LSTM's last input is the nearest).

Static obstacles are observed like agents with zero velocity (gym-collision-avoidance models them as agents
with its ``StaticPolicy``). Whom the policy sees is whatever the sensing put in the observation; the
package's evaluation sees every agent (``SENSING_HORIZON = inf``), at most 19.

Actions: the network's 11 outputs are gym-collision-avoidance's ``network.Actions`` table, which equals
:data:`dmca.sim_world.dynamics.ACTIONS` row for row (``[speed fraction of v_pref, heading change]``; the unicycle
turns then moves, as the package's ``UnicycleDynamics`` does). The policy takes the arg-max, as
``GA3CCADRLPolicy.find_next_action`` does.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

import dmca
from dmca.agent.observation import Observation
from dmca.agent.policy import IntentLookup, Policy, PolicyOutput
from dmca.errors import UserError
from dmca.sim_world.dynamics import N_ACTIONS, discrete_to_command

MODEL_PATH = Path(dmca.__file__).resolve().parents[1] / "models" / "ga3c-cadrl.onnx"
"""The converted checkpoint; its card is ``ga3c-cadrl.json`` beside it."""
MAX_OTHERS = 19
"""Other agents in the network's input (its graph reshapes x[5:] to (19, 7); GA3C-CADRL-10 sensor_args)."""
OBS_LENGTH = 1 + 4 + 7 * MAX_OTHERS
"""138: the length of the network's input ``X``."""
GAP_DECIMALS = 2
"""OtherAgentsStatesSensor sorts by ``round(dist_2_other, 2)``, then by ``p_orthog_ego_frame``."""


def _wrap_gym(a: np.ndarray) -> np.ndarray:
    """gym-collision-avoidance ``util.wrap``: angles to [-pi, pi)."""
    return np.mod(a + np.pi, 2.0 * np.pi) - np.pi


def ga3c_observation(obs: Observation, max_others: int = MAX_OTHERS) -> np.ndarray:
    """The (A, 138) float64 GA3C-CADRL input for every row of ``obs`` (see the module docstring)."""
    A, K = obs.n, obs.k
    x = np.zeros((A, 1 + 4 + 7 * max_others))
    to_goal = obs.goal - obs.pos
    dist = np.hypot(to_goal[:, 0], to_goal[:, 1])
    # Agent.get_ref: the unit vector to the goal, or the raw (tiny) difference at the goal itself
    prll = to_goal / np.where(dist > 1e-8, dist, 1.0)[:, None]
    x[:, 1] = dist
    x[:, 2] = _wrap_gym(obs.heading - np.arctan2(prll[:, 1], prll[:, 0]))
    x[:, 3] = obs.v_pref
    x[:, 4] = obs.radius
    if A == 0 or K == 0:
        return x
    # Ego-frame projections as complex products: (a + ib) * conj(prll) = (a.prll) + i (a.orth), orth = prll
    # rotated by +90 degrees (Agent.get_ref)
    to_ego = (prll[:, 0] - 1j * prll[:, 1])[:, None]
    rel = (obs.nb_pos - obs.pos[:, None, :]).view(np.complex128)[..., 0]
    p = rel * to_ego
    v = np.ascontiguousarray(obs.nb_vel, dtype=np.float64).view(np.complex128)[..., 0] * to_ego
    feats = np.empty((A, K, 7))
    feats[..., 0] = p.real
    feats[..., 1] = p.imag
    feats[..., 2] = v.real
    feats[..., 3] = v.imag
    feats[..., 4] = obs.nb_radius
    feats[..., 5] = obs.radius[:, None] + obs.nb_radius
    feats[..., 6] = np.abs(rel) - feats[..., 5]
    gap = np.round(feats[..., 6], GAP_DECIMALS)
    lateral = feats[..., 1]
    mask = obs.nb_mask
    rows = np.arange(A)[:, None]
    if K > max_others:
        # the max_others nearest by (rounded gap, p_orth); stable, like Python's sorted
        nearest = np.lexsort((lateral, np.where(mask, gap, np.inf)), axis=-1)[:, :max_others]
        feats, gap, mask = feats[rows, nearest], gap[rows, nearest], mask[rows, nearest]
        lateral = feats[..., 1]
    # then closest last: by (-rounded gap, p_orth), padding at the end
    order = np.lexsort((lateral, np.where(mask, -gap, np.inf)), axis=-1)
    feats = feats[rows, order]
    valid = mask[rows, order]
    feats[~valid] = 0.0
    m = feats.shape[1]
    x[:, 0] = valid.sum(axis=1)
    x[:, 5:5 + 7 * m] = feats.reshape(A, 7 * m)
    return x


def load_card(model_path: Path, verify_sha256: bool = True) -> dict[str, Any]:
    """The model card beside ``model_path`` (``NAME.json``), checked against the graph's sha256."""
    card_path = model_path.with_suffix(".json")
    if not model_path.is_file():
        raise UserError(f"GA3C-CADRL model {model_path} not found; convert it with scripts/convert_ga3c_cadrl.py")
    try:
        card = json.loads(card_path.read_text())
        digest = card["graph"]["sha256"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UserError(f"cannot read the GA3C-CADRL model card {card_path}: {exc}") from None
    if verify_sha256 and hashlib.sha256(model_path.read_bytes()).hexdigest() != digest:
        raise UserError(f"{model_path} does not match the sha256 in {card_path.name}; re-run the conversion")
    return card


class Ga3cCadrlPolicy(Policy):
    """The published GA3C-CADRL network, batched over agents, one onnxruntime call per decision. Deterministic
    (arg-max); it needs no messages.

    Args:
        model: path of the ONNX graph (default: the shipped ``models/ga3c-cadrl.onnx``).
        threads: onnxruntime intra-op threads (default 1).
        verify_sha256: check the graph against its card.
    """

    name = "ga3c-cadrl"
    communicates = False

    def __init__(self, model: str | Path = MODEL_PATH, threads: int = 1, verify_sha256: bool = True) -> None:
        self.model_path = Path(model)
        self.card = load_card(self.model_path, verify_sha256)
        self.model_name = str(self.card.get("name", "ga3c-cadrl"))
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(str(self.model_path), so, providers=["CPUExecutionProvider"])

    def logits(self, obs: Observation) -> np.ndarray:
        """(A, 11) action logits."""
        if obs.n == 0:
            return np.zeros((0, N_ACTIONS), dtype=np.float32)
        x = ga3c_observation(obs).astype(np.float32)
        return self.session.run(["logits"], {"x": x})[0]

    def act(self, obs: Observation, lookup: IntentLookup | None = None) -> PolicyOutput:
        action = np.argmax(self.logits(obs), axis=1).astype(np.int64)
        speed, dpsi = discrete_to_command(action, obs.v_pref)
        return PolicyOutput(speed=speed, dpsi=dpsi, action=action)


__all__ = ["Ga3cCadrlPolicy", "ga3c_observation", "MAX_OTHERS", "OBS_LENGTH", "MODEL_PATH"]
