"""The DMCA network (paper §IV, DESIGN §4) in PyTorch, and the GA3C-CADRL-style LSTM baseline.

Inputs are the RAW features of :mod:`dmca.agent.features` (ego frame, SI units); normalisation is a fixed
per-feature affine map ``(x - offset) / scale`` held in buffers, so it is exported with the ONNX graphs and
the runtime feeds raw features.

Pieces:

* link selection ``link_logits(cand)``: MLP 7 -> 64 -> 64 -> 2 (relu, relu); ``p_link = softmax(.)[..., 1]``.
* observation encoder: multi-head self-attention over ``[s_obs_ego, s_obs_1 .. s_obs_K]`` (masked); only the
  ego query (row 0) is computed, which equals row 0 of full self-attention, and its output is ``e_o``.
  ``encoder="lstm"`` instead runs an LSTM over the observed neighbours (rows 1..K), farthest first so the
  nearest is last, and ``e_o`` is its final hidden state (GA3C-CADRL).
* aggregation: an LSTM over the ``C`` communication slots, nearest LAST (inputs are nearest first, so the
  slots are iterated in reverse), unrolled, each slot blended in with its weight ``w`` in [0, 1]
  (``h = w h_new + (1 - w) h_old``, the same for ``c``): ``w = 0`` skips a slot, ``w = 1`` takes it, and a
  straight-through Gumbel link passes gradients through ``w``. ``e_c`` is the final ``h`` (zeros when
  nothing is linked).
* navigation: ``[ego_norm, e_o, e_c]`` -> 1024 -> 512 -> 512 -> 256 (relu) -> 11 logits and a value.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from dmca.agent.features import COMM_DIM, COMM_GOAL_DIM, EGO_DIM, OBS_DIM, comm_dim
from dmca.sim_world.dynamics import N_ACTIONS

CHECKPOINT_FORMAT = 1

# Fixed normalisation, (x - offset) / scale, chosen from the feature ranges (DESIGN §3 features, SI units):
# distances and positions span the 10 m sensing radius -> /10; velocities are ~ v_pref = 1 m/s -> /1;
# radii lie in [0.2, 0.5] m -> /0.5; summed radii in [0.4, 1.0] m -> /1; angles in (-pi, pi] -> /pi;
# v_pref is ~1 m/s -> (v - 1) / 0.5; a v_pref difference -> /0.5.
#                 dist_to_goal, v_pref, psi_rel, r
EGO_OFFSET = (0.0, 1.0, 0.0, 0.0)
EGO_SCALE = (10.0, 0.5, math.pi, 0.5)
#                 px,   py,   vx,  vy,  r_j, d_a,  r_i + r_j
OBS_OFFSET = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
OBS_SCALE = (10.0, 10.0, 1.0, 1.0, 0.5, 10.0, 1.0)
#                 s_obs (7) ..., |g_j - p_i|, v_pref_j - v_pref_i, wrap(psi_j - psi_i)
COMM_OFFSET = OBS_OFFSET + (0.0, 0.0, 0.0)
COMM_SCALE = OBS_SCALE + (10.0, 0.5, math.pi)
#                 ... and with comm_goal: the neighbour's goal, ego frame (x, y), in metres -> /1. Not /10 like the
# other positions: the goal columns start at zero weight in a fine-tune (widen_for_comm_goal), and Adam moves a
# weight by about lr per step whatever its input's size, so the input's size sets how fast the new input can
# come into use; at /10 and lr 3e-5 the columns reached 1 % of the others' size in 30 iterations (stage 8b).
COMM_GOAL_OFFSET = (0.0, 0.0)
COMM_GOAL_SCALE = (1.0, 1.0)
assert len(COMM_SCALE) == COMM_DIM and len(COMM_GOAL_SCALE) == COMM_GOAL_DIM  # one width, from the feature builder

ENCODERS = ("attention", "lstm")


def _round_up(x: int, m: int) -> int:
    return ((x + m - 1) // m) * m


@dataclass
class NetConfig:
    """Network sizes (DESIGN §4); saved in every checkpoint and model card."""

    heads: int = 20
    """Attention heads."""
    kq_dim: int = 128
    """TOTAL key/query width across all heads, padded up to a multiple of ``heads`` (128 -> 140)."""
    v_dim: int = 256
    """TOTAL value width across all heads, padded up to a multiple of ``heads`` (256 -> 260)."""
    att_out: int = 256
    """Width of the attention output projection, i.e. of ``e_o`` for the attention encoder."""
    link_hidden: int = 64
    """Hidden width of the link-selection MLP (7 -> h -> h -> 2)."""
    lstm_hidden: int = 64
    """Hidden width of the aggregation LSTM (``e_c``) and of the ``"lstm"`` encoder (``e_o``)."""
    nav_layers: tuple[int, ...] = field(default_factory=lambda: (1024, 512, 512, 256))
    """Hidden widths of the navigation MLP (relu)."""
    encoder: str = "attention"
    """``"attention"`` (DMCA) or ``"lstm"`` (GA3C-CADRL-style LSTM over neighbours, nearest last)."""
    communicate: bool = True
    """Whether ``e_c`` is part of the navigation input (False: no aggregation LSTM, comm inputs ignored)."""
    k_obs: int = 10
    """Observed neighbours per agent (sequence length is ``1 + k_obs``)."""
    k_comm: int = 3
    """Communication candidate slots per agent."""
    comm_goal: bool = False
    """The communicated state also holds the neighbour's goal in the ego frame (12 values, not 10;
    DESIGN §3 experiment, ``FeatureSpec.comm_goal``)."""

    def __post_init__(self) -> None:
        self.nav_layers = tuple(int(x) for x in self.nav_layers)
        if self.encoder not in ENCODERS:
            raise ValueError(f"NetConfig.encoder must be one of {ENCODERS}, got {self.encoder!r}")
        for name in ("heads", "kq_dim", "v_dim", "att_out", "link_hidden", "lstm_hidden", "k_obs", "k_comm"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"NetConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if not self.nav_layers:
            raise ValueError("NetConfig.nav_layers must not be empty")

    @property
    def kq_total(self) -> int:
        return _round_up(self.kq_dim, self.heads)

    @property
    def v_total(self) -> int:
        return _round_up(self.v_dim, self.heads)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["nav_layers"] = list(self.nav_layers)
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> NetConfig:
        known = set(NetConfig.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown NetConfig fields: {sorted(unknown)}")
        return NetConfig(**d)


def _unrolled_lstm(
    cell: nn.LSTMCell, xs: list[torch.Tensor], ws: list[torch.Tensor], hidden: int
) -> torch.Tensor:
    """Run ``cell`` over ``xs`` in the given order, blending each step by its weight (B, 1); final h."""
    B = xs[0].shape[0]
    h = xs[0].new_zeros(B, hidden)
    c = xs[0].new_zeros(B, hidden)
    for x, w in zip(xs, ws):
        h_new, c_new = cell(x, (h, c))
        h = w * h_new + (1.0 - w) * h
        c = w * c_new + (1.0 - w) * c
    return h


class DMCANet(nn.Module):
    """Link selection, observation encoder, communication aggregation and navigation heads."""

    def __init__(self, config: NetConfig | None = None):
        super().__init__()
        cfg = config if config is not None else NetConfig()
        self.config = cfg
        self.register_buffer("ego_offset", torch.tensor(EGO_OFFSET, dtype=torch.float32))
        self.register_buffer("ego_scale", torch.tensor(EGO_SCALE, dtype=torch.float32))
        self.register_buffer("obs_offset", torch.tensor(OBS_OFFSET, dtype=torch.float32))
        self.register_buffer("obs_scale", torch.tensor(OBS_SCALE, dtype=torch.float32))
        goal_off, goal_scale = (COMM_GOAL_OFFSET, COMM_GOAL_SCALE) if cfg.comm_goal else ((), ())
        self.register_buffer("comm_offset", torch.tensor(COMM_OFFSET + goal_off, dtype=torch.float32))
        self.register_buffer("comm_scale", torch.tensor(COMM_SCALE + goal_scale, dtype=torch.float32))

        lh = cfg.link_hidden
        self.link_mlp = nn.Sequential(
            nn.Linear(OBS_DIM, lh), nn.ReLU(), nn.Linear(lh, lh), nn.ReLU(), nn.Linear(lh, 2)
        )

        if cfg.encoder == "attention":
            H = cfg.heads
            self.dk = cfg.kq_total // H
            self.dv = cfg.v_total // H
            self.w_q = nn.Linear(OBS_DIM, cfg.kq_total)
            self.w_k = nn.Linear(OBS_DIM, cfg.kq_total)
            self.w_v = nn.Linear(OBS_DIM, cfg.v_total)
            self.w_o = nn.Linear(cfg.v_total, cfg.att_out)
            e_o_dim = cfg.att_out
        else:
            self.obs_lstm = nn.LSTMCell(OBS_DIM, cfg.lstm_hidden)
            e_o_dim = cfg.lstm_hidden
        if cfg.communicate:
            self.comm_lstm = nn.LSTMCell(comm_dim(cfg.comm_goal), cfg.lstm_hidden)
        e_c_dim = cfg.lstm_hidden if cfg.communicate else 0

        layers: list[nn.Module] = []
        width = EGO_DIM + e_o_dim + e_c_dim
        for w in cfg.nav_layers:
            layers += [nn.Linear(width, w), nn.ReLU()]
            width = w
        self.nav = nn.Sequential(*layers)
        self.policy_head = nn.Linear(width, N_ACTIONS)
        self.value_head = nn.Linear(width, 1)

    # -- pieces ----------------------------------------------------------------------------------------
    def link_logits(self, cand: torch.Tensor) -> torch.Tensor:
        """(B, C, 7) raw candidate ``s_obs`` -> (B, C, 2) logits; ``p_link = softmax(.)[..., 1]``."""
        return self.link_mlp((cand - self.obs_offset) / self.obs_scale)

    def p_link(self, cand: torch.Tensor) -> torch.Tensor:
        """(B, C) probability of a link per candidate slot."""
        return torch.softmax(self.link_logits(cand), dim=-1)[..., 1]

    def encode_obs(self, obs: torch.Tensor, obs_mask: torch.Tensor) -> torch.Tensor:
        """(B, 1+K, 7) raw sequence and (B, 1+K) mask (bool, or float > 0.5) -> ``e_o``."""
        mask = obs_mask if obs_mask.dtype == torch.bool else obs_mask > 0.5
        x = (obs - self.obs_offset) / self.obs_scale
        if self.config.encoder == "attention":
            B, L, _ = x.shape
            H = self.config.heads
            q = self.w_q(x[:, 0]).reshape(B, 1, H, self.dk)  # ego query only
            k = self.w_k(x).reshape(B, L, H, self.dk)
            v = self.w_v(x).reshape(B, L, H, self.dv)
            # One broadcast multiply-and-sum instead of many tiny matmuls (notes/onnx.md).
            scores = (q * k).sum(-1) * (1.0 / math.sqrt(self.dk))  # (B, L, H)
            scores = scores.masked_fill(~mask[:, :, None], -1e9)
            att = torch.softmax(scores, dim=1)  # over the sequence
            out = (att[..., None] * v).sum(1).reshape(B, H * self.dv)
            return self.w_o(out)
        # GA3C-CADRL LSTM over the neighbours (rows 1..K, nearest first): farthest first, nearest last.
        w = mask[:, 1:].to(x.dtype)
        xs = list(x[:, 1:].unbind(1))[::-1]
        ws = [wi[:, None] for wi in w.unbind(1)][::-1]
        return _unrolled_lstm(self.obs_lstm, xs, ws, self.config.lstm_hidden)

    def aggregate(self, comm: torch.Tensor, comm_weight: torch.Tensor) -> torch.Tensor:
        """(B, C, 10 or 12) raw comm states (nearest first) and (B, C) weights in [0, 1] -> ``e_c`` (B, hidden)."""
        x = (comm - self.comm_offset) / self.comm_scale
        w = comm_weight.to(x.dtype)
        xs = list(x.unbind(1))[::-1]  # nearest last
        ws = [wi[:, None] for wi in w.unbind(1)][::-1]
        return _unrolled_lstm(self.comm_lstm, xs, ws, self.config.lstm_hidden)

    def forward(
        self,
        ego: torch.Tensor,
        obs: torch.Tensor,
        obs_mask: torch.Tensor,
        comm: torch.Tensor,
        comm_weight: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (action logits (B, 11), value (B,)). ``comm`` is ignored when ``communicate`` is False."""
        e_c = self.aggregate(comm, comm_weight) if self.config.communicate else None
        return self.heads(ego, self.encode_obs(obs, obs_mask), e_c)

    def heads(
        self, ego: torch.Tensor, e_o: torch.Tensor, e_c: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw ego (B, 4), ``e_o`` and ``e_c`` (None without communication) -> (logits (B, 11), value (B,))."""
        parts = [(ego - self.ego_offset) / self.ego_scale, e_o] + ([] if e_c is None else [e_c])
        z = self.nav(torch.cat(parts, dim=-1))
        return self.policy_head(z), self.value_head(z).squeeze(-1)


def widen_for_comm_goal(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A state dict of a paper-width net (10 communicated values) for a ``comm_goal`` net (12).

    The aggregation LSTM's input weights for the two new values are zero and the normalisation buffers gain
    the goal's, so the widened net computes exactly what the original did until training moves those
    weights: a fine-tune with the richer state starts from the model it sets out to improve. A state that
    is already wide (or has no aggregation LSTM) is returned unchanged.
    """
    w = state.get("comm_lstm.weight_ih")
    if w is None or w.shape[1] != COMM_DIM:
        return dict(state)
    out = dict(state)
    out["comm_lstm.weight_ih"] = torch.cat([w, w.new_zeros(w.shape[0], COMM_GOAL_DIM)], dim=1)
    out["comm_offset"] = torch.cat([state["comm_offset"], torch.tensor(COMM_GOAL_OFFSET, dtype=w.dtype)])
    out["comm_scale"] = torch.cat([state["comm_scale"], torch.tensor(COMM_GOAL_SCALE, dtype=w.dtype)])
    return out


# -- links as stochastic choices ---------------------------------------------------------------------------
def gumbel_links(
    logits: torch.Tensor, tau: float = 1.0, hard: bool = True, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Sample links from (..., 2) logits with Gumbel-Softmax; returns (...) link weights in [0, 1].

    ``hard=True`` is straight-through: the forward value is exactly 0 or 1, the gradient is that of the
    soft sample. Feed the result as ``comm_weight`` (times the candidate mask).
    """
    u = torch.rand(logits.shape, dtype=logits.dtype, device=logits.device, generator=generator)
    g = -torch.log(-torch.log(u.clamp(1e-10, 1.0 - 1e-7)))
    y = torch.softmax((logits + g) / tau, dim=-1)[..., 1]
    if not hard:
        return y
    y_hard = (y > 0.5).to(y.dtype)
    return y_hard + (y - y.detach())  # exactly y_hard forward, d/dy = 1 backward


def link_log_prob(logits: torch.Tensor, links: torch.Tensor) -> torch.Tensor:
    """Bernoulli log-probability of the chosen ``links`` (..., bool or 0/1) under (..., 2) logits."""
    logp = F.log_softmax(logits, dim=-1)
    chosen = links.to(torch.bool)
    return torch.where(chosen, logp[..., 1], logp[..., 0])


# -- checkpoints -------------------------------------------------------------------------------------------
def save_checkpoint(path: str | Path, net: DMCANet, metadata: dict[str, Any] | None = None) -> Path:
    """Write config + state dict + metadata (plain data: dicts, lists, str, numbers, bool, None, tensors)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "config": net.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "metadata": dict(metadata or {}),
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path: str | Path) -> tuple[DMCANet, dict[str, Any]]:
    """Read a checkpoint -> (net in eval mode, metadata).

    Accepts the format of :func:`save_checkpoint` (``config``, ``state_dict``, ``metadata``) and the
    trainer's resumable one (``net_config``, ``model``, plus ``train_config``, ``wall_s``, ``iteration``,
    ...): there the metadata is every other entry except the optimizer and generator states.
    """
    payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(payload, dict):
        raise ValueError(f"{path}: not a DMCA checkpoint")
    if "config" in payload and "state_dict" in payload:
        config, state = payload["config"], payload["state_dict"]
        metadata = dict(payload.get("metadata") or {})
    elif "net_config" in payload and "model" in payload:
        config, state = payload["net_config"], payload["model"]
        skip = {"net_config", "model", "optimizer", "generator"}
        metadata = {k: v for k, v in payload.items() if k not in skip}
    else:
        raise ValueError(f"{path}: not a DMCA checkpoint (no config/state_dict or net_config/model)")
    net = DMCANet(NetConfig.from_dict(dict(config)))
    net.load_state_dict(state)
    net.eval()
    return net, metadata


__all__ = [
    "NetConfig",
    "DMCANet",
    "gumbel_links",
    "link_log_prob",
    "save_checkpoint",
    "load_checkpoint",
    "widen_for_comm_goal",
]
