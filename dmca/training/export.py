"""Export a :class:`DMCANet` to the two ONNX graphs of DESIGN §4 and write its model card.

* ``NAME.links.onnx``: ``cand (B, C, 7) float32 -> p_link (B, C)``.
* ``NAME.policy.onnx``: ``ego (B, 4), obs (B, 1+K, 7), obs_mask (B, 1+K) bool, comm (B, C, 10),
  comm_mask (B, C) float32 (0 or 1) -> logits (B, 11), value (B,)``.
* ``NAME.json``: the model card (feature spec, sizes, training recipe, evaluation summary, sha256 of files).

Both graphs take raw features (normalisation is inside), have a dynamic batch axis, opset 18, and hold their
weights inline (no ``.onnx.data`` file). The policy graph is the network's function rewritten for inference
(:class:`_PolicyGraph`: normalisations and the attention's value path folded into other weights), so it holds
fewer weights than the network has parameters (paper widths: 1.16 M against 1.35 M). The dynamo exporter is
tried first and the legacy (TorchScript) exporter is the fallback; either result is checked against torch with
onnxruntime before the card is written.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import logging
import math
import re
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager, redirect_stdout
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dmca.agent.features import EGO_DIM, FEATURE_SPEC_VERSION, OBS_DIM, FeatureSpec, comm_dim
from dmca.training.model import DMCANet

CARD_FORMAT = 1
OPSET = 18
PARITY_TOL = 1e-4
LINKS_INPUTS = ["cand"]
LINKS_OUTPUTS = ["p_link"]
POLICY_INPUTS = ["ego", "obs", "obs_mask", "comm", "comm_mask"]
POLICY_OUTPUTS = ["logits", "value"]
_TRAINING_KEYS = ("recipe", "seed", "wall_time_s")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclass
class ExportResult:
    """Where the files went and how well onnxruntime matched torch."""

    links: Path
    policy: Path
    card: Path
    exporter: dict[str, str] = field(default_factory=dict)
    """Per graph: ``"dynamo"`` or ``"legacy"``."""
    max_abs_diff: dict[str, float] = field(default_factory=dict)
    """Largest |torch - onnxruntime| over the verification inputs: ``p_link``, ``logits``, ``value``."""

    @property
    def paths(self) -> tuple[Path, Path, Path]:
        return self.links, self.policy, self.card


class _LinksGraph(nn.Module):
    def __init__(self, net: DMCANet):
        super().__init__()
        self.net = net

    def forward(self, cand: torch.Tensor) -> torch.Tensor:
        return self.net.p_link(cand)


def _fold_input_affine(
    weight: torch.Tensor, bias: torch.Tensor, offset: torch.Tensor, scale: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``W (x - offset) / scale + b`` as ``W' x + b'`` (float64): the graph then takes raw features directly."""
    w, b = weight.double(), bias.double()
    off, sc = offset.double(), scale.double()
    return w / sc, b - (w * (off / sc)).sum(1)


_TABLE_STEPS = 6
"""Up to this many LSTM steps the packing order comes from a table with a row per mask (2^T rows)."""


def _lstm_tables(steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per mask code ``sum_t present_t 2^t``: the step order (present steps first, last slot first) and a
    one-hot row picking the output of the last present step (all zeros when none is present)."""
    order = torch.zeros(2**steps, steps, dtype=torch.int64)
    pick = torch.zeros(2**steps, steps)
    for code in range(2**steps):
        present = [t for t in range(steps - 1, -1, -1) if code >> t & 1]
        absent = [t for t in range(steps - 1, -1, -1) if not code >> t & 1]
        order[code] = torch.tensor(present + absent)
        if present:
            pick[code, len(present) - 1] = 1.0
    return order, pick


class _PackedLSTM(nn.Module):
    """An unrolled masked ``LSTMCell`` (:func:`dmca.training.model._unrolled_lstm`) recast for inference.

    With 0/1 weights the unrolled cell is an LSTM over the present steps only, in order. Here the present
    steps are moved to the front (stable) and one ``nn.LSTM`` runs over all of them, which exports as a
    single ONNX ``LSTM`` node instead of ~20 small nodes per step (the GA3C-style policy graph, 10 steps:
    175 -> 104 us at batch 1, BENCHMARKS.md); the hidden state after the last present step is picked out.
    The input normalisation is folded into the input weights, and the steps are taken last slot first, as
    :class:`DMCANet` does (nearest last), without flipping the inputs. The export's parity check compares
    this against the training network itself.
    """

    def __init__(self, cell: nn.LSTMCell, steps: int, offset: torch.Tensor, scale: torch.Tensor):
        super().__init__()
        self.hidden = cell.hidden_size
        self.lstm = nn.LSTM(cell.input_size, cell.hidden_size)
        w_ih, b_ih = _fold_input_affine(cell.weight_ih, cell.bias_ih, offset, scale)
        with torch.no_grad():  # LSTMCell and LSTM share the gate layout (i, f, g, o)
            self.lstm.weight_ih_l0.copy_(w_ih)
            self.lstm.weight_hh_l0.copy_(cell.weight_hh)
            self.lstm.bias_ih_l0.copy_(b_ih)
            self.lstm.bias_hh_l0.copy_(cell.bias_hh)
        self.steps = steps
        if steps <= _TABLE_STEPS:
            order, pick = _lstm_tables(steps)
            self.register_buffer("order_table", order)
            self.register_buffer("pick_table", pick)

    def forward(self, x: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """(B, T, D) raw steps in slot order, (B, T) bool -> (B, hidden) h after running the present steps
        from the last slot to the first (0 if none is present)."""
        T = present.shape[1]
        if T != self.steps:
            raise ValueError(f"expected {self.steps} LSTM steps, got {T}")
        if T <= _TABLE_STEPS:  # one row of a precomputed table per mask: far fewer graph nodes than a sort
            code = (present.to(torch.int64) * (2 ** torch.arange(T, device=x.device))[None, :]).sum(1)
            order, pick = self.order_table[code], self.pick_table[code]  # (B, T), (B, T)
        else:
            key = torch.arange(T - 1, -1, -1, device=x.device)[None, :] + T * (~present).to(torch.int64)
            order = torch.argsort(key, dim=1)  # present steps first, last slot first; then the absent ones
            n = present.to(torch.int64).sum(1)
            pick = F.one_hot((n - 1).clamp(min=0), T).to(x.dtype) * (n > 0).to(x.dtype)[:, None]
        xs = torch.gather(x, 1, order[..., None].expand(-1, -1, x.shape[2]))
        y, _ = self.lstm(xs.transpose(0, 1))  # (T, B, hidden)
        return (pick.transpose(0, 1)[..., None] * y).sum(0)  # h after the last present step, 0 if none


class _PolicyGraph(nn.Module):
    """``DMCANet.forward`` for inference, rewritten so the graph reads fewer weights and runs fewer nodes.

    The function is the same (the export's parity check compares it with the training network); three
    identities of the network make it cheaper at batch 1, where the time goes into reading the weights:

    * every fixed input normalisation is folded into the first weights that see it;
    * attention: the softmax weights of each head sum to one, so the head's output is its value projection
      of the attention-weighted mean of the raw rows, ``sum_l a_lh W_v (x_l) = W_v (sum_l a_lh x_l)`` (affine
      ``W_v``). The value projection, the output projection and the navigation MLP's first layer are all
      linear in that mean, so they fold into one matrix from the 20 heads' 7-value means (140 values) to the
      1024 units: 1024 x 140 weights in place of 260 x 7 + 256 x 260 + 1024 x 256 (1.35 M parameters in
      the network, 1.16 M in the graph). Keys still need their projection (the softmax is not linear);
      the per-head sums of ``q * k`` are one matrix product with a 0/1 head-membership matrix;
    * the masked LSTMs run as :class:`_PackedLSTM`, and the policy and value heads are one ``Gemm``.

    The GA3C-style LSTM encoder keeps its LSTM; only the normalisations and heads fold there.
    """

    def __init__(self, net: DMCANet):
        super().__init__()
        cfg = net.config
        self.attention = cfg.encoder == "attention"
        n_ego, n_out = EGO_DIM, net.policy_head.out_features
        e_o_dim = cfg.att_out if self.attention else cfg.lstm_hidden
        w1 = net.nav[0].weight.double()  # columns: [ego, e_o, e_c]
        w1_o, w1_c = w1[:, n_ego : n_ego + e_o_dim], w1[:, n_ego + e_o_dim :]
        w_ego, b = _fold_input_affine(net.nav[0].weight[:, :n_ego], net.nav[0].bias, net.ego_offset, net.ego_scale)
        if self.attention:
            H, dk, dv = cfg.heads, net.dk, net.dv
            self.heads = H
            w_q, b_q = _fold_input_affine(net.w_q.weight, net.w_q.bias, net.obs_offset, net.obs_scale)
            w_k, b_k = _fold_input_affine(net.w_k.weight, net.w_k.bias, net.obs_offset, net.obs_scale)
            w_v, b_v = _fold_input_affine(net.w_v.weight, net.w_v.bias, net.obs_offset, net.obs_scale)
            self.query = nn.Linear(OBS_DIM, H * dk)
            self.key = nn.Linear(OBS_DIM, H * dk)
            inv = 1.0 / math.sqrt(dk)  # the score scale rides on the query
            member = torch.zeros(H * dk, H)
            for h in range(H):
                member[h * dk : (h + 1) * dk, h] = 1.0
            self.register_buffer("head_member", member)
            w_ov = w1_o @ net.w_o.weight.double()  # (1024, H * dv): output projection into the first layer
            w_mean = torch.cat([w_ov[:, h * dv : (h + 1) * dv] @ w_v[h * dv : (h + 1) * dv] for h in range(H)], 1)
            b = b + w1_o @ net.w_o.bias.double() + w_ov @ b_v
            with torch.no_grad():
                self.query.weight.copy_(w_q * inv)
                self.query.bias.copy_(b_q * inv)
                self.key.weight.copy_(w_k)
                self.key.bias.copy_(b_k)
            w_first = torch.cat([w_ego, w_mean, w1_c], 1)
        else:
            self.obs_lstm = _PackedLSTM(net.obs_lstm, cfg.k_obs, net.obs_offset, net.obs_scale)
            w_first = torch.cat([w_ego, w1_o, w1_c], 1)
        self.comm_lstm = (
            _PackedLSTM(net.comm_lstm, cfg.k_comm, net.comm_offset, net.comm_scale) if cfg.communicate else None
        )
        self.first = nn.Linear(w_first.shape[1], w_first.shape[0])
        self.rest = nn.Sequential(*list(net.nav.children())[2:])  # the layers after the first and its relu
        self.head = nn.Linear(net.policy_head.in_features, n_out + 1)
        with torch.no_grad():
            self.first.weight.copy_(w_first)
            self.first.bias.copy_(b)
            self.head.weight.copy_(torch.cat([net.policy_head.weight, net.value_head.weight]))
            self.head.bias.copy_(torch.cat([net.policy_head.bias, net.value_head.bias]))

    def forward(
        self,
        ego: torch.Tensor,
        obs: torch.Tensor,
        obs_mask: torch.Tensor,
        comm: torch.Tensor,
        comm_mask: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        B = obs.shape[0]
        if self.attention:
            scores = (self.query(obs[:, :1]) * self.key(obs)) @ self.head_member  # (B, L, H), ego query only
            scores = torch.where(obs_mask[:, :, None], scores, -1e9)
            att = torch.softmax(scores, dim=1)  # over the sequence
            e_o = (att.transpose(1, 2) @ obs).reshape(B, self.heads * OBS_DIM)  # per-head means of the raw rows
        else:  # neighbours farthest first, nearest last, as in DMCANet.encode_obs
            e_o = self.obs_lstm(obs[:, 1:], obs_mask[:, 1:])
        parts = [ego, e_o]
        if self.comm_lstm is not None:  # slots nearest first in, nearest last into the LSTM, as in aggregate
            parts.append(self.comm_lstm(comm, comm_mask > 0.5))
        out = self.head(self.rest(torch.relu(self.first(torch.cat(parts, dim=-1)))))
        return out[:, :-1], out[:, -1]


def random_inputs(
    batch: int, k_obs: int, k_comm: int, rng: np.random.Generator, mask: str = "random", comm_goal: bool = False
) -> dict[str, np.ndarray]:
    """Plausible raw feature inputs for both graphs; ``mask`` is ``"empty"``, ``"full"`` or ``"random"``;
    ``comm_goal``: communicated states of the richer variant (the neighbour's goal, ego frame, appended)."""
    L = 1 + k_obs
    obs = np.concatenate(
        [
            rng.uniform(-10, 10, (batch, L, 2)),
            rng.uniform(-1, 1, (batch, L, 2)),
            rng.uniform(0.2, 0.5, (batch, L, 1)),
            rng.uniform(0, 10, (batch, L, 1)),
            rng.uniform(0.4, 1.0, (batch, L, 1)),
        ],
        axis=-1,
    )
    comm = np.concatenate(
        [
            obs[:, 1 : 1 + k_comm] if k_comm <= k_obs else rng.uniform(-1, 1, (batch, k_comm, OBS_DIM)),
            rng.uniform(0, 15, (batch, k_comm, 1)),
            rng.uniform(-0.5, 0.5, (batch, k_comm, 1)),
            rng.uniform(-np.pi, np.pi, (batch, k_comm, 1)),
        ]
        + ([rng.uniform(-15, 15, (batch, k_comm, 2))] if comm_goal else []),
        axis=-1,
    )
    ego = np.stack(
        [rng.uniform(0, 20, batch), rng.uniform(0.5, 1.5, batch), rng.uniform(-np.pi, np.pi, batch),
         rng.uniform(0.2, 0.5, batch)],
        axis=-1,
    )
    if mask == "empty":
        om = np.zeros((batch, L), dtype=bool)
        cm = np.zeros((batch, k_comm), dtype=bool)
    elif mask == "full":
        om = np.ones((batch, L), dtype=bool)
        cm = np.ones((batch, k_comm), dtype=bool)
    elif mask == "random":
        om = rng.random((batch, L)) < 0.5
        cm = rng.random((batch, k_comm)) < 0.5
    else:
        raise ValueError(f"mask must be 'empty', 'full' or 'random', got {mask!r}")
    om[:, 0] = True  # the ego row is always present
    obs = np.where(om[..., None], obs, 0.0)
    comm = np.where(cm[..., None], comm, 0.0)
    return {
        "cand": comm[..., :OBS_DIM].astype(np.float32),
        "ego": ego.astype(np.float32),
        "obs": obs.astype(np.float32),
        "obs_mask": om,
        "comm": comm.astype(np.float32),
        "comm_mask": cm.astype(np.float32),
    }


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@contextmanager
def _quiet() -> Iterator[None]:
    """Silence the exporters' progress prints, warnings and log lines (failures still raise)."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def _export_one(
    module: nn.Module,
    example: tuple[torch.Tensor, ...],
    input_names: list[str],
    output_names: list[str],
    path: Path,
    legacy_only: bool = False,
) -> str:
    """Export with dynamo (weights inline), falling back to the legacy exporter; returns which worked."""
    errors: list[str] = []
    module = module.eval()
    batch = torch.export.Dim("batch", min=1, max=1 << 16)
    dynamic_shapes = {name: {0: batch} for name in input_names}
    try:
        if legacy_only:
            raise RuntimeError("legacy exporter requested")
        with _quiet():
            torch.onnx.export(
                module, example, str(path), dynamo=True, opset_version=OPSET, external_data=False,
                input_names=input_names, output_names=output_names, dynamic_shapes=dynamic_shapes,
                verbose=False,
            )
        data = path.with_name(path.name + ".data")
        if data.exists():
            raise RuntimeError(f"dynamo exporter wrote external data {data.name}")
        return "dynamo"
    except Exception as exc:  # noqa: BLE001 - any exporter failure means: try the other one
        errors.append(f"dynamo: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
        path.unlink(missing_ok=True)
        path.with_name(path.name + ".data").unlink(missing_ok=True)
    try:
        dynamic_axes = {name: {0: "batch"} for name in input_names + output_names}
        with _quiet():
            torch.onnx.export(
                module, example, str(path), dynamo=False, opset_version=OPSET, input_names=input_names,
                output_names=output_names, dynamic_axes=dynamic_axes, do_constant_folding=True,
            )
        return "legacy"
    except Exception as exc:  # noqa: BLE001
        errors.append(f"legacy: {type(exc).__name__}: {exc}")
        raise RuntimeError(f"ONNX export of {path.name} failed: " + " | ".join(errors)) from exc


def _session(path: Path):  # -> onnxruntime.InferenceSession
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


@torch.no_grad()
def verify_parity(
    net: DMCANet, links_path: Path, policy_path: Path, batches: tuple[int, ...] = (1, 7, 37), seed: int = 0
) -> dict[str, float]:
    """Max |torch - onnxruntime| of ``p_link``, ``logits`` and ``value`` over empty/full/random masks."""
    cfg = net.config
    rng = np.random.default_rng(seed)
    s_links, s_policy = _session(links_path), _session(policy_path)
    worst = {"p_link": 0.0, "logits": 0.0, "value": 0.0}
    for b in batches:
        for mask in ("empty", "full", "random"):
            x = random_inputs(b, cfg.k_obs, cfg.k_comm, rng, mask, cfg.comm_goal)
            t = {k: torch.from_numpy(v) for k, v in x.items()}
            p_ref = net.p_link(t["cand"]).numpy()
            lg_ref, v_ref = (y.numpy() for y in net(*(t[k] for k in POLICY_INPUTS)))
            (p,) = s_links.run(None, {"cand": x["cand"]})
            lg, v = s_policy.run(None, {k: x[k] for k in POLICY_INPUTS})
            if p.shape != p_ref.shape or lg.shape != lg_ref.shape or v.shape != v_ref.shape:
                raise RuntimeError(
                    f"ONNX output shapes {p.shape}, {lg.shape}, {v.shape} differ from torch "
                    f"{p_ref.shape}, {lg_ref.shape}, {v_ref.shape}"
                )
            for key, a, r in (("p_link", p, p_ref), ("logits", lg, lg_ref), ("value", v, v_ref)):
                worst[key] = max(worst[key], float(np.max(np.abs(a - r))) if a.size else 0.0)
    return worst


_RESERVED = frozenset({
    "card_format", "name", "created_utc", "feature_spec_version", "feature_spec", "k_obs", "k_comm",
    "net_config", "n_parameters", "graphs", "opset", "parity_max_abs_diff", "torch_version", "training",
    "evaluation", "export_seconds",
})


def _split_extra(card_extra: dict[str, Any] | None) -> tuple[dict[str, Any], Any, dict[str, Any]]:
    """card_extra -> (training section, evaluation summary, other top-level keys); ValueError on a clash."""
    extra = dict(card_extra or {})
    training: dict[str, Any] = {k: None for k in _TRAINING_KEYS}
    training.update(dict(extra.pop("training", None) or {}))
    for k in _TRAINING_KEYS:
        if k in extra:
            training[k] = extra.pop(k)
    evaluation = extra.pop("evaluation", None)
    clash = set(extra) & _RESERVED
    if clash:
        raise ValueError(f"card_extra keys {sorted(clash)} clash with reserved model-card keys")
    json.dumps([training, evaluation, extra])  # the card is JSON: fail before exporting, not after
    return training, evaluation, extra


def _build_card(
    net: DMCANet,
    name: str,
    spec: FeatureSpec,
    links: Path,
    policy: Path,
    exporter: dict[str, str],
    diff: dict[str, float],
    card_extra: dict[str, Any] | None,
) -> dict[str, Any]:
    cfg = net.config
    training, evaluation, extra = _split_extra(card_extra)
    card: dict[str, Any] = {
        "card_format": CARD_FORMAT,
        "name": name,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "feature_spec_version": spec.version,
        "feature_spec": spec.to_dict(),
        "k_obs": cfg.k_obs,
        "k_comm": cfg.k_comm,
        "net_config": cfg.to_dict(),
        "n_parameters": int(sum(p.numel() for p in net.parameters())),
        "graphs": {
            "links": {
                "file": links.name, "sha256": _sha256(links), "bytes": links.stat().st_size,
                "inputs": LINKS_INPUTS, "outputs": LINKS_OUTPUTS, "exporter": exporter["links"],
            },
            "policy": {
                "file": policy.name, "sha256": _sha256(policy), "bytes": policy.stat().st_size,
                "inputs": POLICY_INPUTS, "outputs": POLICY_OUTPUTS, "exporter": exporter["policy"],
            },
        },
        "opset": OPSET,
        "parity_max_abs_diff": diff,
        "torch_version": torch.__version__,
        "training": training,
        "evaluation": evaluation,
    }
    assert set(card) <= _RESERVED
    card.update(extra)
    return card


def export_onnx(
    net: DMCANet,
    out_dir: str | Path,
    name: str,
    card_extra: dict[str, Any] | None = None,
    *,
    feature_spec: FeatureSpec | None = None,
    verify: bool = True,
) -> ExportResult:
    """Write ``out_dir/NAME.links.onnx``, ``NAME.policy.onnx`` and the card ``NAME.json``.

    ``card_extra``: ``recipe``, ``seed``, ``wall_time_s`` (or a ``training`` dict) go to the card's
    ``training`` section, ``evaluation`` to its evaluation summary, any other key to the card's top level.
    ``feature_spec`` defaults to :class:`FeatureSpec` with the net's ``k_obs``/``k_comm``; it must agree with
    them. Raises ``RuntimeError`` when export fails or onnxruntime differs from torch by more than 1e-4.
    """
    if not _NAME_RE.match(name):
        raise ValueError(f"model name {name!r} must be letters, digits, '_', '.', '-' (no path)")
    _split_extra(card_extra)
    cfg = net.config
    spec = feature_spec if feature_spec is not None else FeatureSpec(
        k_obs=cfg.k_obs, k_comm=cfg.k_comm, comm_goal=cfg.comm_goal
    )
    if (spec.k_obs, spec.k_comm, spec.comm_goal) != (cfg.k_obs, cfg.k_comm, cfg.comm_goal):
        raise ValueError(
            f"feature spec k_obs/k_comm/comm_goal {spec.k_obs}/{spec.k_comm}/{spec.comm_goal} differ from the "
            f"net's {cfg.k_obs}/{cfg.k_comm}/{cfg.comm_goal}"
        )
    if spec.version != FEATURE_SPEC_VERSION:
        raise ValueError(f"feature spec version {spec.version} is not the builder's {FEATURE_SPEC_VERSION}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    links_path, policy_path, card_path = (
        out / f"{name}.links.onnx", out / f"{name}.policy.onnx", out / f"{name}.json"
    )
    was_training = net.training
    net = net.cpu().float().eval()
    t0 = time.perf_counter()
    try:
        B = 3  # an example batch > 1 so the batch axis is not specialised
        ex = random_inputs(B, cfg.k_obs, cfg.k_comm, np.random.default_rng(0), "random", cfg.comm_goal)
        t = {k: torch.from_numpy(v) for k, v in ex.items()}
        assert t["ego"].shape == (B, EGO_DIM) and t["comm"].shape[-1] == comm_dim(cfg.comm_goal)
        policy_args = tuple(t[k] for k in POLICY_INPUTS)
        diff: dict[str, float] = {}
        for legacy_only in (False, True):
            exporter = {
                "links": _export_one(
                    _LinksGraph(net), (t["cand"],), LINKS_INPUTS, LINKS_OUTPUTS, links_path, legacy_only
                ),
                "policy": _export_one(
                    _PolicyGraph(net), policy_args, POLICY_INPUTS, POLICY_OUTPUTS, policy_path, legacy_only
                ),
            }
            if not verify:
                break
            diff = verify_parity(net, links_path, policy_path)
            if max(diff.values()) <= PARITY_TOL or "dynamo" not in exporter.values():
                break  # good, or nothing left to try
    finally:
        net.train(was_training)
    if verify and max(diff.values()) > PARITY_TOL:
        raise RuntimeError(f"onnxruntime differs from torch beyond {PARITY_TOL}: {diff}")
    card = _build_card(net, name, spec, links_path, policy_path, exporter, diff, card_extra)
    card["export_seconds"] = round(time.perf_counter() - t0, 2)
    tmp = card_path.with_name(card_path.name + ".tmp")
    tmp.write_text(json.dumps(card, indent=2, sort_keys=False) + "\n")
    tmp.replace(card_path)
    return ExportResult(links_path, policy_path, card_path, exporter, diff)


__all__ = ["ExportResult", "export_onnx", "verify_parity", "random_inputs", "OPSET", "PARITY_TOL"]
