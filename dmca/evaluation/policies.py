"""Policies by name, for ``dmca eval --policies`` (imported lazily: only the policies asked for load).

Syntax: ``BASE[+RULE][+safe]``.

* ``BASE``: ``orca``, ``bvc``, ``straight`` (model-based); ``dmca``, ``dmca-lc``, ``ga3c`` (the shipped ONNX
  models ``models/NAME``) or any other model name in ``models/``; or the path of a model (an
  ``.onnx``/``.json`` file or a model directory).
* ``RULE`` (learned policies only), the link rule: ``learned`` (default: the model's link selection),
  ``none`` (never link), ``broadcast`` (link every candidate), ``distance:D`` (link every candidate within
  D metres, D > 0). Examples: ``dmca+none``, ``dmca+broadcast``, ``dmca-lc+distance:6``.
* ``+safe`` (any policy, last): the safety layer (:mod:`dmca.agent.safety`) under the policy, e.g.
  ``dmca+safe``, ``dmca+none+safe``, ``ga3c+safe``. The paper's tables run without it.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass
from pathlib import Path

import dmca
from dmca.agent.policy import Policy
from dmca.agent.safety import SafePolicy
from dmca.errors import UserError

MODEL_BASED: dict[str, tuple[str, str]] = {
    "orca": ("dmca.agent.orca", "OrcaPolicy"),
    "bvc": ("dmca.agent.bvc", "BvcPolicy"),
    "straight": ("dmca.agent.straight", "StraightPolicy"),
    # The published GA3C-CADRL network (models/ga3c-cadrl.onnx): learned elsewhere, but it takes no link rule
    # and no model argument, so it is built like the planners above.
    "ga3c-cadrl": ("dmca.agent.ga3c_cadrl", "Ga3cCadrlPolicy"),
}
LEARNED = ("dmca", "dmca-lc", "ga3c")
ONNX_POLICY = ("dmca.agent.onnx_policy", "OnnxDmcaPolicy")
LINK_RULES = ("learned", "none", "broadcast", "distance:D")
SAFE_SUFFIX = "safe"
"""``BASE+safe``: the policy with the safety layer under it."""
MODELS_DIR = Path(dmca.__file__).resolve().parents[1] / "models"
"""The repository's shipped models (``NAME.json`` cards); any name found there is a learned policy."""


@dataclass(frozen=True)
class PolicySpec:
    """A parsed ``--policies`` entry."""

    label: str
    """The text as given, used in tables and file names."""
    base: str
    """A model-based name, a learned model name, or a model path."""
    link_rule: str | None
    """None: the policy's default."""
    safety: bool = False
    """The safety layer runs under the policy (``+safe``)."""

    @property
    def learned(self) -> bool:
        return self.base not in MODEL_BASED


def _parse_rule(rule: str, label: str) -> str:
    if rule in ("learned", "none", "broadcast"):
        return rule
    if rule.startswith("distance:"):
        try:
            d = float(rule.split(":", 1)[1])
        except ValueError:
            d = float("nan")
        if math.isfinite(d) and d > 0.0:
            return f"distance:{d:g}"
        raise UserError(f"policy {label!r}: distance link rule needs a positive number of metres, e.g. "
                        "dmca+distance:6")
    raise UserError(f"policy {label!r}: unknown link rule {rule!r}; choose one of: {', '.join(LINK_RULES)} "
                    f"(and +{SAFE_SUFFIX} last for the safety layer)")


def parse_policy(text: str) -> PolicySpec:
    """Parse ``BASE[+RULE]``; raises :class:`UserError` for anything unknown."""
    label = text.strip()
    if not label:
        raise UserError("empty policy name; choose from: " + ", ".join([*MODEL_BASED, *LEARNED]))
    base, rule, safety = label, None, False
    if base.endswith(f"+{SAFE_SUFFIX}"):
        base, safety = base[: -len(SAFE_SUFFIX) - 1], True
    if "+" in base:
        head, tail = base.rsplit("+", 1)
        base, rule = head, _parse_rule(tail, label)
    if base in MODEL_BASED:
        if rule is not None:
            raise UserError(f"policy {label!r}: {base} does not communicate, so it takes no link rule; "
                            f"link rules apply to {', '.join(LEARNED)} or a model path")
        return PolicySpec(label, base, None, safety)
    if base in LEARNED:
        return PolicySpec(label, base, rule, safety)
    if (MODELS_DIR / f"{base}.json").is_file():
        return PolicySpec(label, base, rule, safety)
    p = Path(base)
    if p.suffix in (".onnx", ".json") or p.is_dir() or p.exists():
        if not p.exists():
            raise UserError(f"policy {label!r}: model {base} does not exist")
        return PolicySpec(label, base, rule, safety)
    raise UserError(f"unknown policy {base!r}; choose from: {', '.join([*MODEL_BASED, *LEARNED])} "
                    "(optionally +none, +broadcast, +distance:D), or a model path")


def parse_policies(text: str) -> list[PolicySpec]:
    """A comma-separated list, duplicates rejected."""
    specs = [parse_policy(t) for t in text.split(",")]
    labels = [s.label for s in specs]
    dup = {x for x in labels if labels.count(x) > 1}
    if dup:
        raise UserError(f"policy {sorted(dup)[0]!r} is listed twice in --policies")
    return specs


def _load(module: str, cls: str, label: str) -> type:
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        what = "is not in this tree yet" if exc.name == module else f"needs the missing package {exc.name!r}"
        raise UserError(f"policy {label!r} is not available: {module} {what}") from None
    try:
        return getattr(mod, cls)
    except AttributeError:
        raise UserError(f"policy {label!r} is not available: {module} has no {cls}") from None


def make_policy(spec: PolicySpec | str) -> Policy:
    """Instantiate a policy from its spec (or spec text); ``+safe`` wraps it in the safety layer."""
    if isinstance(spec, str):
        spec = parse_policy(spec)
    policy = _make_bare(spec)
    return SafePolicy(policy) if spec.safety else policy


def _make_bare(spec: PolicySpec) -> Policy:
    if not spec.learned:
        return _load(*MODEL_BASED[spec.base], spec.label)()
    cls = _load(*ONNX_POLICY, spec.label)
    try:
        if spec.link_rule is None:
            return cls(spec.base)
        return cls(spec.base, link_rule=spec.link_rule)
    except FileNotFoundError as exc:
        raise UserError(f"policy {spec.label!r}: model not found ({exc.filename or exc}); train or export "
                        "it first, or give the path of a model") from None


__all__ = ["PolicySpec", "parse_policy", "parse_policies", "make_policy", "MODEL_BASED", "LEARNED",
           "LINK_RULES", "SAFE_SUFFIX"]
