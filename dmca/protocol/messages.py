"""Message schemas of the distributed runtime (DESIGN.md §7), msgpack encoding and strict decoding.

Every message is a msgpack map holding exactly its schema's keys, plus ``v`` (the protocol version) and
``t`` (the message type tag). Types: :class:`Sense`, :class:`Mission`, :class:`IntentQuery`,
:class:`IntentReply`, :class:`Cmd`, :class:`Bcast`, :class:`State` (peer sensing) and :class:`Stats` (what an
agent reports about itself). Floats travel as float64, so values round-trip bit for bit. Neighbour arrays
of a :class:`Sense` travel as parallel flat lists (``n_pos`` = ``[x0, y0, x1, y1, ...]``).

Constructing a message validates and normalises it (numpy scalars and arrays are accepted); decoding a
payload checks the wire types strictly (no bool for an int, no nested list for a flat one, no extra or
missing key) and then runs the same validation. Every failure raises :class:`ProtocolError` (a
``ValueError``) whose message names the message type and the field; nothing else escapes a decoder.

Nodes receiving messages should "count, log once, drop" with :class:`DropCounter`.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

from .keys import MAX_ID

__all__ = [
    "PROTOCOL_VERSION",
    "ProtocolError",
    "Message",
    "Sense",
    "Mission",
    "IntentQuery",
    "IntentReply",
    "Cmd",
    "Bcast",
    "State",
    "Stats",
    "SENSING_MODES",
    "MESSAGE_TYPES",
    "KINDS",
    "encode",
    "decode",
    "decode_any",
    "decode_sense",
    "decode_mission",
    "decode_intent_query",
    "decode_intent_reply",
    "decode_cmd",
    "decode_bcast",
    "decode_state",
    "decode_stats",
    "DropCounter",
    "MSGPACK_ENCODING",
]

PROTOCOL_VERSION = 3
MSGPACK_ENCODING = "application/msgpack"  # for zenoh.Encoding(...)

# --- limits ----------------------------------------------------------------------------------------------
MAX_PAYLOAD = 1 << 20  # bytes
MAX_NEIGHBOURS = 1024
MAX_LINKS = 1024
MAX_STR = 256  # scenario_id
MAX_TICK = 2**53  # exact as a float
MAX_EPISODE = 2**53 - 1
"""Episode ids: a run's id, drawn by its world, carried by every sense, mission, cmd and stats of the run."""
MAX_COUNT = 2**62  # message and byte counters
MAX_ACTION = 255  # action index; -1 = continuous planner
MAX_ABS = 1e6  # |coordinate|, |velocity|, |heading| (m, m/s, rad): keeps squares finite downstream
MAX_TIME = 1e12  # s
MAX_MS = 1e9  # compute/decision time
MAX_SPEED = 100.0  # m/s, commanded speed
MAX_DPSI = 2 * math.pi  # rad, commanded heading change
MAX_VPREF = 10.0  # m/s
MAX_RADIUS = 10.0  # m, robot radius
MAX_OBS_RADIUS = 1e3  # m, neighbour (obstacle) radius
KINDS: tuple[str, ...] = ("agent", "obstacle")
MAX_PEERS = 2048  # ids in a Stats peer list
MAX_DROP_KINDS = 32  # entries of Stats.dropped
MAX_KIND_LEN = 64  # characters of a Stats.dropped key
SENSING_MODES: tuple[str, ...] = ("world", "peers")

_MAX_MAP = 64
_MAX_ARRAY = 2 * MAX_NEIGHBOURS + 16  # so that too-long arrays get a named error


class ProtocolError(ValueError):
    """A message that does not follow the wire contract. ``kind`` is the message type, ``field`` the key."""

    def __init__(self, message: str, *, kind: str | None = None, field: str | None = None) -> None:
        self.kind = kind
        self.field = field
        self.reason = message
        where = kind or "message"
        if field is not None:
            where += f": field {field!r}"
        super().__init__(f"{where}: {message}")


# --- value validators (construction path; accept Python and numpy values) ---------------------------------


def _err(kind: str, name: str, message: str) -> ProtocolError:
    return ProtocolError(message, kind=kind, field=name)


def _tname(x: object) -> str:
    return type(x).__name__


def _is_bool(x: object) -> bool:
    return isinstance(x, (bool, np.bool_))


def _int(kind: str, name: str, x: object, lo: int, hi: int) -> int:
    if _is_bool(x) or not isinstance(x, (int, np.integer)):
        raise _err(kind, name, f"expected an int, got {_tname(x)}")
    v = int(x)
    if not lo <= v <= hi:
        raise _err(kind, name, f"{v} out of range [{lo}, {hi}]")
    return v


def _float(kind: str, name: str, x: object, lo: float, hi: float, *, lo_open: bool = False) -> float:
    if _is_bool(x) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise _err(kind, name, f"expected a number, got {_tname(x)}")
    try:
        v = float(x)
    except (OverflowError, ValueError, TypeError):
        raise _err(kind, name, "number out of range") from None
    if not math.isfinite(v):
        raise _err(kind, name, f"expected a finite number, got {v}")
    if v < lo or v > hi or (lo_open and v == lo):
        lb = "(" if lo_open else "["
        raise _err(kind, name, f"{v} out of range {lb}{lo}, {hi}]")
    return v


def _opt_int(kind: str, name: str, x: object, lo: int, hi: int) -> int | None:
    return None if x is None else _int(kind, name, x, lo, hi)


def _opt_float(kind: str, name: str, x: object, lo: float, hi: float) -> float | None:
    return None if x is None else _float(kind, name, x, lo, hi)


def _bool(kind: str, name: str, x: object) -> bool:
    if not _is_bool(x):
        raise _err(kind, name, f"expected a bool, got {_tname(x)}")
    return bool(x)


def _opt_str(kind: str, name: str, x: object, max_len: int) -> str | None:
    if x is None:
        return None
    if not isinstance(x, str):
        raise _err(kind, name, f"expected a str or None, got {_tname(x)}")
    if len(x) > max_len:
        raise _err(kind, name, f"string longer than {max_len}")
    return str(x)


_PLAIN_NUMBERS = frozenset((float, int))
_PLAIN_INT = frozenset((int,))


def _float_array(kind: str, name: str, x: object, max_len: int) -> np.ndarray:
    """Any array-like of real numbers (no bools, no strings) -> new float64 ndarray (any shape)."""
    try:
        return _float_array_unchecked(kind, name, x, max_len)
    except ProtocolError:
        raise
    except (TypeError, ValueError, OverflowError):  # e.g. len() of a 0-d array, ragged nesting
        raise _err(kind, name, "expected a regular array of numbers") from None


def _float_array_unchecked(kind: str, name: str, x: object, max_len: int) -> np.ndarray:
    if isinstance(x, np.ndarray):
        if x.dtype.kind not in "iuf":
            raise _err(kind, name, f"expected real numbers, got dtype {x.dtype}")
        if x.size > max_len:
            raise _err(kind, name, f"more than {max_len} values")
        a = np.array(x, dtype=np.float64)
    elif isinstance(x, (list, tuple)):
        if len(x) > max_len:
            raise _err(kind, name, f"more than {max_len} values")
        if set(map(type, x)) <= _PLAIN_NUMBERS:  # fast path: flat list of Python floats / ints
            return np.array(x, dtype=np.float64)
        flat: list[object] = []
        for e in x:
            if isinstance(e, (list, tuple, np.ndarray)):
                if len(e) > max_len:
                    raise _err(kind, name, f"more than {max_len} values")
                flat.extend(e)
            else:
                flat.append(e)
        if len(flat) > max_len:
            raise _err(kind, name, f"more than {max_len} values")
        for e in flat:
            if _is_bool(e) or not isinstance(e, (int, float, np.integer, np.floating)):
                raise _err(kind, name, f"expected real numbers, got an element of type {_tname(e)}")
        a = np.array(x, dtype=np.float64)
    else:
        raise _err(kind, name, f"expected a list or array of numbers, got {_tname(x)}")
    return a


def _check_finite(kind: str, name: str, a: np.ndarray, lo: float, hi: float, lo_open: bool = False) -> None:
    if a.size == 0:
        return
    if not np.isfinite(a).all():
        raise _err(kind, name, "expected finite numbers (found NaN or inf)")
    amin, amax = float(a.min()), float(a.max())
    if amin < lo or amax > hi or (lo_open and amin == lo):
        lb = "(" if lo_open else "["
        raise _err(kind, name, f"values out of range {lb}{lo}, {hi}]")


def _vec2(kind: str, name: str, x: object, bound: float = MAX_ABS) -> tuple[float, float]:
    a = _float_array(kind, name, x, 2)
    if a.shape != (2,):
        raise _err(kind, name, f"expected 2 numbers, got shape {a.shape}")
    _check_finite(kind, name, a, -bound, bound)
    return (float(a[0]), float(a[1]))


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _vec_k(
    kind: str, name: str, x: object, k: int, lo: float, hi: float, lo_open: bool = False
) -> np.ndarray:
    a = _float_array(kind, name, x, MAX_NEIGHBOURS)
    if a.shape != (k,):
        raise _err(kind, name, f"expected {k} numbers (one per neighbour), got shape {a.shape}")
    _check_finite(kind, name, a, lo, hi, lo_open)
    return _frozen(a)


def _pairs_k(kind: str, name: str, x: object, k: int) -> np.ndarray:
    """(k, 2) float64; accepts shape (k, 2) or flat (2k,)."""
    a = _float_array(kind, name, x, 2 * MAX_NEIGHBOURS)
    if a.ndim == 1 and a.shape[0] == 2 * k:
        a = a.reshape(k, 2)
    if a.shape != (k, 2):
        raise _err(kind, name, f"expected {k} (x, y) pairs, got shape {a.shape}")
    _check_finite(kind, name, a, -MAX_ABS, MAX_ABS)
    return _frozen(a)


def _id_list(kind: str, name: str, x: object, max_len: int) -> list[int]:
    if isinstance(x, np.ndarray):
        if x.ndim != 1:
            raise _err(kind, name, f"expected a flat list of ids, got shape {x.shape}")
        if x.dtype.kind not in "iu":
            raise _err(kind, name, f"expected ints, got dtype {x.dtype}")
        x = x.tolist()
    if not isinstance(x, (list, tuple)):
        raise _err(kind, name, f"expected a list of ids, got {_tname(x)}")
    if len(x) > max_len:
        raise _err(kind, name, f"more than {max_len} ids")
    if set(map(type, x)) <= _PLAIN_INT:  # fast path: Python ints
        if x and (min(x) < 0 or max(x) > MAX_ID):
            raise _err(kind, name, f"ids out of range [0, {MAX_ID}]")
        return list(x)
    out = []
    for e in x:
        if _is_bool(e) or not isinstance(e, (int, np.integer)):
            raise _err(kind, name, f"expected int ids, got an element of type {_tname(e)}")
        v = int(e)
        if not 0 <= v <= MAX_ID:
            raise _err(kind, name, f"id {v} out of range [0, {MAX_ID}]")
        out.append(v)
    return out


# --- wire type checks (decode path; values straight out of msgpack) ---------------------------------------
# "int": int (not bool); "int?": int or nil; "float": int or float; "bool"; "str": str; "str?": str or nil;
# "float?": number or nil; "floats" / "ints" / "strs": flat list of those; "counts": map of str -> int.


def _wire_ok(wt: str, x: object) -> str | None:
    """None if ``x`` has wire type ``wt``, else a reason."""
    t = type(x)
    if wt == "int":
        return None if t is int else f"expected an int, got {t.__name__}"
    if wt == "float":
        return None if t is float or t is int else f"expected a number, got {t.__name__}"
    if wt == "float?":
        return None if x is None or t is float or t is int else f"expected a number or nil, got {t.__name__}"
    if wt == "int?":
        return None if x is None or t is int else f"expected an int or nil, got {t.__name__}"
    if wt == "bool":
        return None if t is bool else f"expected a bool, got {t.__name__}"
    if wt == "str":
        return None if t is str else f"expected a str, got {t.__name__}"
    if wt == "str?":
        return None if x is None or t is str else f"expected a str or nil, got {t.__name__}"
    if wt == "counts":
        if t is not dict:
            return f"expected a map, got {t.__name__}"
        for a, b in x.items():  # type: ignore[attr-defined]
            if type(a) is not str or type(b) is not int:
                return f"expected a map of str -> int, got an entry {type(a).__name__} -> {type(b).__name__}"
        return None
    if t is not list:
        return f"expected an array, got {t.__name__}"
    if wt == "floats":
        for e in x:  # type: ignore[attr-defined]
            te = type(e)
            if te is not float and te is not int:
                return f"expected an array of numbers, got an element of type {te.__name__}"
        return None
    if wt == "ints":
        for e in x:  # type: ignore[attr-defined]
            if type(e) is not int:
                return f"expected an array of ints, got an element of type {type(e).__name__}"
        return None
    if wt == "strs":
        for e in x:  # type: ignore[attr-defined]
            if type(e) is not str:
                return f"expected an array of str, got an element of type {type(e).__name__}"
        return None
    raise AssertionError(wt)  # pragma: no cover - schema bug


# --- messages --------------------------------------------------------------------------------------------


class Message:
    """Base class of all messages. ``TAG`` is the wire type tag, ``WIRE`` maps field -> wire type."""

    TAG: ClassVar[str]
    WIRE: ClassVar[dict[str, str]]

    def _set(self, name: str, value: object) -> None:
        object.__setattr__(self, name, value)

    def to_wire(self) -> dict[str, Any]:
        """The msgpack map (Python values) of this message, ``v`` and ``t`` included."""
        d: dict[str, Any] = {"v": PROTOCOL_VERSION, "t": self.TAG}
        for name in self.WIRE:
            value = getattr(self, name)
            if isinstance(value, np.ndarray):
                value = value.reshape(-1).tolist()
            elif isinstance(value, tuple):
                value = list(value)
            d[name] = value
        return d


@dataclass(frozen=True, eq=False)
class Sense(Message):
    """World -> agent ``id`` at ``tick``: own state and neighbours in the world frame.

    Neighbour arrays (K = 0 .. MAX_NEIGHBOURS): ``n_id`` int64 (K,), ``n_kind`` tuple of 'agent' | 'obstacle',
    ``n_pos`` / ``n_vel`` float64 (K, 2), ``n_heading`` / ``n_radius`` float64 (K,). Arrays are read-only.
    ``active`` is False once the agent has reached its goal or collided (it then stands still; the world
    ignores its cmd but it still answers intent queries). ``episode``: the run's id (see :class:`Mission`).
    """

    id: int
    tick: int
    time: float
    pos: tuple[float, float]
    vel: tuple[float, float]
    heading: float
    radius: float
    n_id: Any = ()
    n_kind: Any = ()
    n_pos: Any = ()
    n_vel: Any = ()
    n_heading: Any = ()
    n_radius: Any = ()
    active: bool = True
    episode: int = 0

    TAG: ClassVar[str] = "sense"
    WIRE: ClassVar[dict[str, str]] = {
        "id": "int", "tick": "int", "time": "float", "pos": "floats", "vel": "floats", "heading": "float",
        "radius": "float", "n_id": "ints", "n_kind": "strs", "n_pos": "floats", "n_vel": "floats",
        "n_heading": "floats", "n_radius": "floats", "active": "bool", "episode": "int",
    }  # fmt: skip

    def __post_init__(self) -> None:
        k = "sense"
        self._set("id", _int(k, "id", self.id, 0, MAX_ID))
        self._set("episode", _int(k, "episode", self.episode, 0, MAX_EPISODE))
        self._set("tick", _int(k, "tick", self.tick, 0, MAX_TICK))
        self._set("time", _float(k, "time", self.time, 0.0, MAX_TIME))
        self._set("pos", _vec2(k, "pos", self.pos))
        self._set("vel", _vec2(k, "vel", self.vel))
        self._set("heading", _float(k, "heading", self.heading, -MAX_ABS, MAX_ABS))
        self._set("radius", _float(k, "radius", self.radius, 0.0, MAX_RADIUS, lo_open=True))
        ids = _id_list(k, "n_id", self.n_id, MAX_NEIGHBOURS)
        n = len(ids)
        self._set("n_id", _frozen(np.array(ids, dtype=np.int64)))
        kinds = self.n_kind
        if isinstance(kinds, np.ndarray) and kinds.ndim == 1 and kinds.dtype.kind == "U":
            kinds = kinds.tolist()
        if not isinstance(kinds, (list, tuple)):
            raise _err(k, "n_kind", f"expected a list of kinds, got {_tname(kinds)}")
        if len(kinds) != n:
            raise _err(k, "n_kind", f"expected {n} kinds (one per neighbour), got {len(kinds)}")
        for e in kinds:
            if not isinstance(e, str) or e not in KINDS:
                raise _err(k, "n_kind", f"expected 'agent' or 'obstacle', got {str(e)[:40]!r}")
        self._set("n_kind", tuple(str(e) for e in kinds))
        self._set("n_pos", _pairs_k(k, "n_pos", self.n_pos, n))
        self._set("n_vel", _pairs_k(k, "n_vel", self.n_vel, n))
        self._set("n_heading", _vec_k(k, "n_heading", self.n_heading, n, -MAX_ABS, MAX_ABS))
        self._set("n_radius", _vec_k(k, "n_radius", self.n_radius, n, 0.0, MAX_OBS_RADIUS, lo_open=True))
        self._set("active", _bool(k, "active", self.active))

    @property
    def k(self) -> int:
        """Number of neighbours."""
        return len(self.n_kind)

    @property
    def n_is_agent(self) -> np.ndarray:
        """Bool (K,) mask: which neighbours are agents (the others are obstacles)."""
        return np.array([kind == "agent" for kind in self.n_kind], dtype=bool)

    def __eq__(self, other: object) -> bool:
        if type(other) is not Sense:
            return NotImplemented
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                if a.shape != b.shape or not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class Mission(Message):
    """Operator or world -> agent: where to go. ``heading`` (at start) and ``scenario_id`` may be None.

    ``episode``: a world starts a run with missions carrying the run's id; the agent then follows that
    episode (ticks from 0 again) and ignores senses of any other. None (an operator's new goal) keeps the
    agent's current episode.
    """

    goal: tuple[float, float]
    v_pref: float
    radius: float
    heading: float | None = None
    scenario_id: str | None = None
    episode: int | None = None

    TAG: ClassVar[str] = "mission"
    WIRE: ClassVar[dict[str, str]] = {
        "goal": "floats", "v_pref": "float", "radius": "float", "heading": "float?", "scenario_id": "str?",
        "episode": "int?",
    }  # fmt: skip

    def __post_init__(self) -> None:
        k = "mission"
        self._set("goal", _vec2(k, "goal", self.goal))
        self._set("v_pref", _float(k, "v_pref", self.v_pref, 0.0, MAX_VPREF, lo_open=True))
        self._set("radius", _float(k, "radius", self.radius, 0.0, MAX_RADIUS, lo_open=True))
        self._set("heading", _opt_float(k, "heading", self.heading, -MAX_ABS, MAX_ABS))
        self._set("scenario_id", _opt_str(k, "scenario_id", self.scenario_id, MAX_STR))
        self._set("episode", _opt_int(k, "episode", self.episode, 0, MAX_EPISODE))


@dataclass(frozen=True)
class IntentQuery(Message):
    """Payload (or attachment) of a get on ``agent/<id>/intent``: robot ``asker`` asks for ``tick``."""

    tick: int
    asker: int

    TAG: ClassVar[str] = "intent_query"
    WIRE: ClassVar[dict[str, str]] = {"tick": "int", "asker": "int"}

    def __post_init__(self) -> None:
        k = "intent_query"
        self._set("tick", _int(k, "tick", self.tick, 0, MAX_TICK))
        self._set("asker", _int(k, "asker", self.asker, 0, MAX_ID))


def _hidden_state(self: Message, k: str) -> None:
    self._set("id", _int(k, "id", self.id, 0, MAX_ID))  # type: ignore[attr-defined]
    self._set("tick", _int(k, "tick", self.tick, 0, MAX_TICK))  # type: ignore[attr-defined]
    self._set("goal", _vec2(k, "goal", self.goal))  # type: ignore[attr-defined]
    self._set("v_pref", _float(k, "v_pref", self.v_pref, 0.0, MAX_VPREF, lo_open=True))  # type: ignore[attr-defined]
    self._set("heading", _float(k, "heading", self.heading, -MAX_ABS, MAX_ABS))  # type: ignore[attr-defined]


_HIDDEN_WIRE = {"id": "int", "tick": "int", "goal": "floats", "v_pref": "float", "heading": "float"}


@dataclass(frozen=True)
class _HiddenState(Message):
    """Robot ``id``'s hidden state at ``tick``: goal, ``v_pref`` and heading (shared by reply and broadcast)."""

    id: int
    tick: int
    goal: tuple[float, float]
    v_pref: float
    heading: float

    WIRE: ClassVar[dict[str, str]] = dict(_HIDDEN_WIRE)

    def __post_init__(self) -> None:
        _hidden_state(self, self.TAG)


@dataclass(frozen=True)
class IntentReply(_HiddenState):
    """Reply of the goal endpoint of robot ``id``: its goal, ``v_pref`` and heading at ``tick``."""

    TAG: ClassVar[str] = "intent_reply"


@dataclass(frozen=True)
class Bcast(_HiddenState):
    """Broadcast mode: robot ``id`` publishes the same hidden state as :class:`IntentReply` every tick."""

    TAG: ClassVar[str] = "bcast"


@dataclass(frozen=True)
class Cmd(Message):
    """Agent ``id`` -> world: the decision for ``tick`` and the telemetry of that decision.

    ``action``: index into the action table, -1 for continuous planners (then ``speed`` / ``dpsi`` rule).
    ``links``: the links made for this decision: ids of the peers asked *and* answered (whose hidden state
    reached the policy; in broadcast mode, whose broadcast of the tick was used), unique, not ``id``.
    Counters and bytes are for this decision only (the world sums them); ``compute_ms`` is policy time,
    ``decision_ms`` the whole decision (features, queries, policy). ``safety_override``: the robot's safety
    layer replaced the policy's command (``action``/``speed``/``dpsi`` are what it drives);
    ``safety_fallback``: and ORCA's command drove it.
    """

    id: int
    tick: int
    action: int
    speed: float
    dpsi: float
    links: tuple[int, ...] = ()
    queries_sent: int = 0
    replies_received: int = 0
    queries_failed: int = 0
    bytes_sent: int = 0
    bytes_received: int = 0
    compute_ms: float = 0.0
    decision_ms: float = 0.0
    safety_override: bool = False
    safety_fallback: bool = False
    episode: int = 0

    TAG: ClassVar[str] = "cmd"
    WIRE: ClassVar[dict[str, str]] = {
        "id": "int", "tick": "int", "action": "int", "speed": "float", "dpsi": "float", "links": "ints",
        "queries_sent": "int", "replies_received": "int", "queries_failed": "int", "bytes_sent": "int",
        "bytes_received": "int", "compute_ms": "float", "decision_ms": "float", "safety_override": "bool",
        "safety_fallback": "bool", "episode": "int",
    }  # fmt: skip

    def __post_init__(self) -> None:
        k = "cmd"
        self._set("id", _int(k, "id", self.id, 0, MAX_ID))
        self._set("tick", _int(k, "tick", self.tick, 0, MAX_TICK))
        self._set("action", _int(k, "action", self.action, -1, MAX_ACTION))
        self._set("speed", _float(k, "speed", self.speed, 0.0, MAX_SPEED))
        self._set("dpsi", _float(k, "dpsi", self.dpsi, -MAX_DPSI, MAX_DPSI))
        links = _id_list(k, "links", self.links, MAX_LINKS)
        if len(set(links)) != len(links):
            raise _err(k, "links", "duplicate peer ids")
        if self.id in links:
            raise _err(k, "links", "an agent cannot link to itself")
        self._set("links", tuple(links))
        for name in ("queries_sent", "replies_received", "queries_failed", "bytes_sent", "bytes_received"):
            self._set(name, _int(k, name, getattr(self, name), 0, MAX_COUNT))
        self._set("compute_ms", _float(k, "compute_ms", self.compute_ms, 0.0, MAX_MS))
        self._set("decision_ms", _float(k, "decision_ms", self.decision_ms, 0.0, MAX_MS))
        self._set("safety_override", _bool(k, "safety_override", self.safety_override))
        self._set("safety_fallback", _bool(k, "safety_fallback", self.safety_fallback))
        self._set("episode", _int(k, "episode", self.episode, 0, MAX_EPISODE))


def _str(kind: str, name: str, x: object, max_len: int) -> str:
    if not isinstance(x, str):
        raise _err(kind, name, f"expected a str, got {_tname(x)}")
    if len(x) > max_len:
        raise _err(kind, name, f"string longer than {max_len}")
    return str(x)


@dataclass(frozen=True)
class State(Message):
    """Robot ``id`` -> everyone (``--sensing peers``): its own observable state at its decision ``tick``.

    ``time`` is the sender's wall clock (s since the epoch) when the pose was read; ``pos`` / ``vel`` are in
    the world (odometry) frame, ``heading`` in rad, ``radius`` in m. Receivers expire a state by their own
    clock (``--stale-ms``), not by ``time``, so clock offsets between robots do not matter for that.
    """

    id: int
    tick: int
    time: float
    pos: tuple[float, float]
    vel: tuple[float, float]
    heading: float
    radius: float

    TAG: ClassVar[str] = "state"
    WIRE: ClassVar[dict[str, str]] = {
        "id": "int", "tick": "int", "time": "float", "pos": "floats", "vel": "floats", "heading": "float",
        "radius": "float",
    }  # fmt: skip

    def __post_init__(self) -> None:
        k = "state"
        self._set("id", _int(k, "id", self.id, 0, MAX_ID))
        self._set("tick", _int(k, "tick", self.tick, 0, MAX_TICK))
        self._set("time", _float(k, "time", self.time, 0.0, MAX_TIME))
        self._set("pos", _vec2(k, "pos", self.pos))
        self._set("vel", _vec2(k, "vel", self.vel))
        self._set("heading", _float(k, "heading", self.heading, -MAX_ABS, MAX_ABS))
        self._set("radius", _float(k, "radius", self.radius, 0.0, MAX_RADIUS, lo_open=True))


_STATS_COUNTERS = (
    "tick", "decisions", "served", "served_bytes", "refused", "bcast_sent", "bcast_received",
    "bcast_bytes_sent", "bcast_bytes_received", "bcast_missing", "states_sent", "states_received",
    "states_expired",
)  # fmt: skip


@dataclass(frozen=True)
class Stats(Message):
    """What agent ``id`` reports about itself: the reply of its ``agent/<id>/stats`` queryable.

    ``peers``: robot ids whose liveliness tokens it sees (its own excluded). ``tick``: the last tick it
    sensed. ``served`` / ``served_bytes``: intent replies sent; ``refused``: intent queries not answered (bad
    payload, tick too old, no mission, wait expired). ``bcast_*``: broadcast mode (``bcast_missing``:
    candidates whose broadcast of the tick did not arrive in time). ``sensing``: ``world`` (sense from a
    world process) or ``peers`` (built from the other robots' :class:`State`); ``sensed``: the robots in its
    last sense; ``states_*``: peer sensing (states published, received, expired as stale). ``dropped``: bad
    messages dropped, per kind. ``policy`` / ``comm`` / ``model`` / ``safety``: what it runs.
    """

    id: int
    has_mission: bool = False
    peers: tuple[int, ...] = ()
    tick: int = 0
    decisions: int = 0
    served: int = 0
    served_bytes: int = 0
    refused: int = 0
    bcast_sent: int = 0
    bcast_received: int = 0
    bcast_bytes_sent: int = 0
    bcast_bytes_received: int = 0
    bcast_missing: int = 0
    sensing: str = "world"
    sensed: tuple[int, ...] = ()
    states_sent: int = 0
    states_received: int = 0
    states_expired: int = 0
    dropped: Any = field(default_factory=dict)
    policy: str = ""
    comm: str = ""
    model: str = ""
    safety: str = ""
    episode: int = 0

    TAG: ClassVar[str] = "stats"
    WIRE: ClassVar[dict[str, str]] = {
        "id": "int", "has_mission": "bool", "peers": "ints", **{c: "int" for c in _STATS_COUNTERS},
        "sensing": "str", "sensed": "ints", "dropped": "counts", "policy": "str", "comm": "str",
        "model": "str", "safety": "str", "episode": "int",
    }  # fmt: skip

    def __post_init__(self) -> None:
        k = "stats"
        self._set("id", _int(k, "id", self.id, 0, MAX_ID))
        self._set("has_mission", _bool(k, "has_mission", self.has_mission))
        self._set("peers", tuple(_id_list(k, "peers", self.peers, MAX_PEERS)))
        self._set("tick", _int(k, "tick", self.tick, 0, MAX_TICK))
        for name in _STATS_COUNTERS[1:]:
            self._set(name, _int(k, name, getattr(self, name), 0, MAX_COUNT))
        if not isinstance(self.sensing, str) or self.sensing not in SENSING_MODES:
            modes = ", ".join(SENSING_MODES)
            raise _err(k, "sensing", f"expected one of {modes}, got {str(self.sensing)[:40]!r}")
        self._set("sensing", str(self.sensing))
        self._set("sensed", tuple(_id_list(k, "sensed", self.sensed, MAX_NEIGHBOURS)))
        d = self.dropped
        if not isinstance(d, Mapping):
            raise _err(k, "dropped", f"expected a map of kind -> count, got {_tname(d)}")
        if len(d) > MAX_DROP_KINDS:
            raise _err(k, "dropped", f"more than {MAX_DROP_KINDS} kinds")
        out: dict[str, int] = {}
        for a, b in d.items():
            if not isinstance(a, str) or not 0 < len(a) <= MAX_KIND_LEN:
                what = f"expected kinds of 1-{MAX_KIND_LEN} characters, got {str(a)[:40]!r}"
                raise _err(k, "dropped", what)
            out[str(a)] = _int(k, "dropped", b, 0, MAX_COUNT)
        self._set("dropped", out)
        for name in ("policy", "comm", "model", "safety"):
            self._set(name, _str(k, name, getattr(self, name), MAX_STR))
        self._set("episode", _int(k, "episode", self.episode, 0, MAX_EPISODE))

    __hash__ = None  # type: ignore[assignment]


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TAG: cls for cls in (Sense, Mission, IntentQuery, IntentReply, Cmd, Bcast, State, Stats)
}

# --- encode / decode -------------------------------------------------------------------------------------


def encode(msg: Message) -> bytes:
    """msgpack bytes of a message (validated at construction)."""
    if not isinstance(msg, Message) or type(msg).TAG not in MESSAGE_TYPES:
        raise TypeError(f"not a dmca message: {type(msg).__name__}")
    data = msgpack.packb(msg.to_wire(), use_bin_type=True)
    if len(data) > MAX_PAYLOAD:
        raise ProtocolError(f"encoded size {len(data)} exceeds {MAX_PAYLOAD} bytes", kind=msg.TAG)
    return data


def _payload_bytes(payload: object, kind: str) -> bytes | bytearray | memoryview:
    if isinstance(payload, (bytes, bytearray, memoryview)):
        return payload
    to_bytes = None if isinstance(payload, int) else getattr(payload, "to_bytes", None)  # zenoh.ZBytes
    if callable(to_bytes):
        data = to_bytes()
        if isinstance(data, (bytes, bytearray, memoryview)):
            return data
    raise ProtocolError(f"expected bytes, got {type(payload).__name__}", kind=kind)


def _unpack(payload: object, kind: str) -> object:
    data = _payload_bytes(payload, kind)
    size = data.nbytes if isinstance(data, memoryview) else len(data)
    if size > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {size} bytes exceeds {MAX_PAYLOAD}", kind=kind)
    if size == 0:
        raise ProtocolError("empty payload", kind=kind)
    try:
        return msgpack.unpackb(
            data, raw=False, use_list=True, strict_map_key=True, timestamp=0,
            max_str_len=MAX_PAYLOAD, max_bin_len=MAX_PAYLOAD, max_array_len=_MAX_ARRAY,
            max_map_len=_MAX_MAP, max_ext_len=0,
        )  # fmt: skip
    except Exception as e:  # msgpack raises ExtraData, FormatError, StackError, UnicodeDecodeError, ...
        raise ProtocolError(f"malformed msgpack ({type(e).__name__}: {str(e)[:100]})", kind=kind) from None


def _short(keys: object) -> str:
    items = sorted(repr(x)[:40] for x in keys)  # type: ignore[attr-defined]
    more = f" (+{len(items) - 5} more)" if len(items) > 5 else ""
    return ", ".join(items[:5]) + more


_M = TypeVar("_M", bound=Message)


def _decode_map(obj: object, cls: type[_M]) -> _M:
    kind = cls.TAG
    if type(obj) is not dict:
        raise ProtocolError(f"expected a map, got {type(obj).__name__}", kind=kind)
    if "v" not in obj:
        raise ProtocolError("missing protocol version", kind=kind, field="v")
    v = obj["v"]
    if type(v) is not int or v != PROTOCOL_VERSION:
        raise ProtocolError(
            f"unsupported protocol version {str(v)[:40]!r} (expected {PROTOCOL_VERSION})",
            kind=kind,
            field="v",
        )
    if "t" not in obj:
        raise ProtocolError("missing message type", kind=kind, field="t")
    if obj["t"] != kind:
        raise ProtocolError(
            f"expected message type {kind!r}, got {str(obj['t'])[:40]!r}", kind=kind, field="t"
        )
    wire = cls.WIRE
    if len(obj) != len(wire) + 2 or any(name not in obj for name in wire):
        missing = [name for name in wire if name not in obj]
        extra = [x for x in obj if x not in wire and x not in ("v", "t")]
        parts = []
        if missing:
            parts.append(f"missing {_short(missing)}")
        if extra:
            parts.append(f"unexpected {_short(extra)}")
        name = missing[0] if missing else (extra[0] if isinstance(extra[0], str) else repr(extra[0]))
        raise ProtocolError("; ".join(parts), kind=kind, field=name)
    kwargs = {}
    for name, wt in wire.items():
        value = obj[name]
        reason = _wire_ok(wt, value)
        if reason is not None:
            raise ProtocolError(reason, kind=kind, field=name)
        kwargs[name] = value
    return cls(**kwargs)


def decode(payload: object, cls: type[_M]) -> _M:
    """Decode and validate ``payload`` (bytes-like or ``zenoh.ZBytes``) as a message of type ``cls``.

    Raises :class:`ProtocolError` (and nothing else) on any bad input.
    """
    kind = getattr(cls, "TAG", None)
    if kind not in MESSAGE_TYPES or MESSAGE_TYPES[kind] is not cls:
        raise TypeError(f"not a dmca message type: {cls!r}")
    try:
        return _decode_map(_unpack(payload, kind), cls)
    except ProtocolError:
        raise
    except Exception as e:  # a validator bug must not crash a node; the tests assert this never happens
        raise ProtocolError(
            f"unexpected decoder failure ({type(e).__name__}: {str(e)[:100]})", kind=kind
        ) from None


def decode_any(payload: object) -> Message:
    """Decode a message of any type, chosen by its ``t`` tag."""
    try:
        obj = _unpack(payload, "message")
        tag = obj.get("t") if type(obj) is dict else None
        if type(tag) is not str or tag not in MESSAGE_TYPES:
            raise ProtocolError("missing or unknown message type", kind="message", field="t")
        return _decode_map(obj, MESSAGE_TYPES[tag])
    except ProtocolError:
        raise
    except Exception as e:
        raise ProtocolError(f"unexpected decoder failure ({type(e).__name__}: {str(e)[:100]})") from None


def decode_sense(payload: object) -> Sense:
    return decode(payload, Sense)


def decode_mission(payload: object) -> Mission:
    return decode(payload, Mission)


def decode_intent_query(payload: object) -> IntentQuery:
    return decode(payload, IntentQuery)


def decode_intent_reply(payload: object) -> IntentReply:
    return decode(payload, IntentReply)


def decode_cmd(payload: object) -> Cmd:
    return decode(payload, Cmd)


def decode_bcast(payload: object) -> Bcast:
    return decode(payload, Bcast)


def decode_state(payload: object) -> State:
    return decode(payload, State)


def decode_stats(payload: object) -> Stats:
    return decode(payload, Stats)


# --- count, log once, drop -------------------------------------------------------------------------------

_T = TypeVar("_T")
_log = logging.getLogger("dmca.protocol")


class DropCounter:
    """Counts bad messages per kind and logs the first one of each kind (thread-safe).

    ``counter.decode("cmd", decode_cmd, sample.payload)`` returns the message, or None after counting and
    (the first time for that kind) logging a warning.
    """

    def __init__(self, logger: logging.Logger | None = None, node: str = "") -> None:
        self._logger = logger or _log
        self._node = node
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def drop(self, kind: str, error: BaseException | str) -> int:
        """Count one bad ``kind`` message; log it if it is the first of its kind. Returns the new count."""
        with self._lock:
            n = self._counts.get(kind, 0) + 1
            self._counts[kind] = n
        if n == 1:
            who = f"{self._node}: " if self._node else ""
            self._logger.warning(
                "%sdropping bad %s message: %s (further ones are counted, not logged)", who, kind, error
            )
        return n

    def decode(self, kind: str, decoder: Callable[[object], _T], payload: object) -> _T | None:
        """``decoder(payload)``, or None (counted, logged once) if it raises :class:`ProtocolError`."""
        try:
            return decoder(payload)
        except ProtocolError as e:
            self.drop(kind, e)
            return None

    def __getitem__(self, kind: str) -> int:
        with self._lock:
            return self._counts.get(kind, 0)

    @property
    def counts(self) -> dict[str, int]:
        """A copy of the per-kind counts."""
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def reset(self) -> None:
        """Forget counts; the next bad message of each kind is logged again."""
        with self._lock:
            self._counts.clear()
