"""The DMCA policy on a robot: the two exported ONNX graphs run with onnxruntime (no torch).

A decision (DESIGN §7) is: features -> link selection -> intent queries to the selected peers -> comm states
from the replies -> policy graph -> action. :meth:`OnnxDmcaPolicy.act` does all of it with an in-process
lookup; a Zenoh agent node uses the two stages around its own queries::

    feat = policy.features(obs)
    asked = policy.select_links(feat)
    replies = ...  # concurrent gets to feat.cand_ids[asked]; missing answers have ok = False
    out = policy.decide(obs, feat, replies, asked)

Models are found by name in the repository's ``models/`` folder (``NAME.json`` with ``NAME.links.onnx`` and
``NAME.policy.onnx`` beside it), or by the path of a card or of either graph.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

import dmca
from dmca.agent.features import FEATURE_SPEC_VERSION, Features, FeatureSpec, build_features, comm_states
from dmca.agent.links import LinkRule, parse_link_rule, select_links
from dmca.agent.observation import Observation
from dmca.agent.policy import IntentLookup, IntentReplies, Policy, PolicyOutput
from dmca.errors import UserError
from dmca.sim_world.dynamics import N_ACTIONS, discrete_to_command

MODELS_DIR = Path(dmca.__file__).resolve().parents[1] / "models"
"""The repository's shipped models."""


def resolve_card(model: str | Path, models_dir: str | Path | None = None) -> Path:
    """The card path for a model name (looked up in ``models_dir``), a card path, a graph path, or a folder
    holding exactly one card."""
    folder = Path(models_dir) if models_dir is not None else MODELS_DIR
    text = str(model)
    p = Path(model)
    if text.endswith(".links.onnx") or text.endswith(".policy.onnx"):
        card = p.with_name(p.name.rsplit(".", 2)[0] + ".json")
    elif text.endswith(".json"):
        card = p
    elif "/" not in text and "\\" not in text and (folder / f"{text}.json").is_file():
        # A bare name means a shipped model even when a folder of that name exists here (e.g. the
        # package folder ``dmca/`` at the repository root).
        card = folder / f"{text}.json"
    elif p.is_dir():
        cards = sorted(c for c in p.glob("*.json") if c.with_suffix(".policy.onnx").is_file())
        if len(cards) != 1:
            found = ", ".join(c.name for c in cards) or "none"
            raise UserError(f"model folder {p} must hold exactly one model card NAME.json (found: {found})")
        card = cards[0]
    elif "/" in text or "\\" in text:
        card = Path(text + ".json")
    elif p.suffix == ".onnx":
        raise UserError(f"model {text!r}: give a model name, a card NAME.json, or NAME.links/policy.onnx")
    else:
        card = folder / f"{text}.json"
    if not card.is_file():
        known = sorted(c.stem for c in folder.glob("*.json")) if folder.is_dir() else []
        hint = f" (models in {folder}: {', '.join(known)})" if known else f" (no models in {folder})"
        raise UserError(f"model card {card} not found{hint}; export one with `dmca export`")
    return card


def load_card(card_path: Path, verify_sha256: bool = True) -> dict[str, Any]:
    """Read and check a model card: format, feature spec version, both graph files and their sha256."""
    try:
        card = json.loads(card_path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"cannot read model card {card_path}: {exc}") from exc
    try:
        graphs = card["graphs"]
        spec = card["feature_spec"]
        for key in ("links", "policy"):
            graphs[key]["file"]
    except (KeyError, TypeError) as exc:
        raise UserError(f"model card {card_path} lacks {exc}; re-export it with `dmca export`") from exc
    versions = {int(card.get("feature_spec_version", -1)), int(spec.get("version", -1))}
    if versions != {FEATURE_SPEC_VERSION}:
        raise UserError(
            f"model {card_path.name} uses feature spec version {card.get('feature_spec_version')}, this "
            f"build uses {FEATURE_SPEC_VERSION}; re-export the model"
        )
    for key in ("links", "policy"):
        f = card_path.parent / graphs[key]["file"]
        if not f.is_file():
            raise UserError(f"model card {card_path} names {f}, which does not exist")
        if verify_sha256 and graphs[key].get("sha256"):
            digest = hashlib.sha256(f.read_bytes()).hexdigest()
            if digest != graphs[key]["sha256"]:
                raise UserError(f"{f} does not match the sha256 in {card_path.name}; re-export the model")
    return card


def _session(path: Path, threads: int) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own Fail / InvalidGraph / InvalidProtobuf types
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
        raise UserError(f"{path} is not a graph onnxruntime can load ({first}); re-export the model") from None


def _np_type(ort_type: str) -> type:
    return {"tensor(bool)": np.bool_, "tensor(float)": np.float32, "tensor(double)": np.float64}.get(
        ort_type, np.float32
    )


def no_replies(n: int, c: int) -> IntentReplies:
    """Replies for A x C slots where nothing was asked."""
    return IntentReplies(
        goal=np.zeros((n, c, 2)), v_pref=np.zeros((n, c)), heading=np.zeros((n, c)), ok=np.zeros((n, c), bool)
    )


class OnnxDmcaPolicy(Policy):
    """DMCA (or the GA3C-style baseline) from exported ONNX graphs; batched over agents, one ORT call each."""

    name = "dmca"
    communicates = True

    def __init__(
        self,
        model: str | Path = "dmca",
        link_rule: str | LinkRule = "learned",
        stochastic: bool = False,
        seed: int = 0,
        models_dir: str | Path | None = None,
        threads: int = 1,
        verify_sha256: bool = True,
    ):
        """``model``: a name in ``models_dir`` (default: the repo's ``models/``), a card or a graph path.

        ``link_rule``: ``learned`` (p_link > 0.5), ``none``, ``broadcast`` or ``distance:D``.
        ``stochastic``: sample actions from the softmax with a seeded generator instead of the argmax.
        """
        self.rule = parse_link_rule(link_rule)
        self.card_path = resolve_card(model, models_dir)
        self.card = load_card(self.card_path, verify_sha256)
        self.model_name = str(self.card.get("name", self.card_path.stem))
        fs = self.card["feature_spec"]
        self.spec = FeatureSpec(
            k_obs=int(fs["k_obs"]), k_comm=int(fs["k_comm"]), sense_radius=float(fs["sense_radius"]),
            neighbor_radius=float(fs["neighbor_radius"]), version=int(fs["version"]),
            comm_goal=bool(fs.get("comm_goal", False)),
        )
        net = self.card.get("net_config") or {}
        if not bool(net.get("communicate", True)):
            self.communicates = False  # a silent model: no link is ever selected
            self.rule = LinkRule("none")
        self.stochastic = bool(stochastic)
        self._seed = int(seed)
        self._rng = np.random.default_rng(self._seed)
        g = self.card["graphs"]
        self._links = _session(self.card_path.parent / g["links"]["file"], threads)
        self._policy = _session(self.card_path.parent / g["policy"]["file"], threads)
        self._links_in = self._links.get_inputs()[0].name
        self._policy_in = [(i.name, _np_type(i.type)) for i in self._policy.get_inputs()]
        names = [n for n, _ in self._policy_in]
        if names != ["ego", "obs", "obs_mask", "comm", "comm_mask"]:
            raise UserError(f"{g['policy']['file']}: unexpected policy inputs {names}")
        self.last_p_link: np.ndarray | None = None
        """(A, C) p_link of the last learned selection (None for other rules)."""
        self.last_logits: np.ndarray | None = None
        """(A, 11) action logits of the last decision."""
        self.last_value: np.ndarray | None = None
        """(A,) value estimate of the last decision."""

    # -- Policy ------------------------------------------------------------------------------------------
    def reset(self, seed: int) -> None:
        self._seed = int(seed)
        self._rng = np.random.default_rng(self._seed)

    def act(self, obs: Observation, lookup: IntentLookup | None = None) -> PolicyOutput:
        feat = self.features(obs)
        asked = self.select_links(feat) if lookup is not None else np.zeros_like(feat.cand_mask)
        if asked.any():
            replies = lookup(feat.cand_ids, asked)  # type: ignore[misc]
        else:
            replies = no_replies(obs.n, self.spec.k_comm)
        return self.decide(obs, feat, replies, asked)

    # -- the two stages ----------------------------------------------------------------------------------
    def features(self, obs: Observation) -> Features:
        """The raw network inputs under this model's feature spec."""
        return build_features(obs, self.spec)

    def p_link(self, feat: Features) -> np.ndarray:
        """(A, C) link probabilities from the links graph."""
        if feat.cand.shape[0] == 0:
            return np.zeros(feat.cand_mask.shape, dtype=np.float32)
        (p,) = self._links.run(None, {self._links_in: np.ascontiguousarray(feat.cand, dtype=np.float32)})
        return p

    def select_links(self, features: Features) -> np.ndarray:
        """(A, C) bool: candidates to query. The links graph runs only for the ``learned`` rule."""
        p = self.p_link(features) if self.rule.needs_model else None
        self.last_p_link = p
        return select_links(self.rule, features, p)

    def decide(self, obs: Observation, features: Features, replies: IntentReplies, links: np.ndarray) -> (
        PolicyOutput
    ):
        """Comm states from the ``replies`` to the queries ``links`` (A, C), then the policy graph."""
        feat = features
        A, C = feat.cand_mask.shape
        asked = np.asarray(links, dtype=bool) & feat.cand_mask
        comm, made = comm_states(obs, feat, replies, asked, self.spec.comm_goal)
        if A == 0:
            logits = np.zeros((0, N_ACTIONS), dtype=np.float32)
            value = np.zeros((0,), dtype=np.float32)
        else:
            arrays = {"ego": feat.ego, "obs": feat.obs, "obs_mask": feat.obs_mask, "comm": comm,
                      "comm_mask": made}
            feed = {n: np.ascontiguousarray(arrays[n], dtype=t) for n, t in self._policy_in}
            logits, value = self._policy.run(None, feed)
        self.last_logits, self.last_value = logits, value
        action = self._choose(logits)
        speed, dpsi = discrete_to_command(action, obs.v_pref)
        return PolicyOutput(speed=speed, dpsi=dpsi, action=action, links=made, link_ids=feat.cand_ids,
                            asked=asked)

    def _choose(self, logits: np.ndarray) -> np.ndarray:
        if not self.stochastic or logits.shape[0] == 0:
            return np.argmax(logits, axis=1).astype(np.int64)
        z = logits.astype(np.float64)
        z = np.exp(z - z.max(axis=1, keepdims=True))
        cdf = np.cumsum(z / z.sum(axis=1, keepdims=True), axis=1)
        u = self._rng.random(logits.shape[0])[:, None]
        return np.minimum((cdf < u).sum(axis=1), N_ACTIONS - 1).astype(np.int64)


__all__ = ["OnnxDmcaPolicy", "MODELS_DIR", "resolve_card", "load_card", "no_replies"]
