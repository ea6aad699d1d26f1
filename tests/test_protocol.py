"""Wire contract: key expressions, message round trips, and decoder fuzzing (DESIGN.md §7).

The fuzz tests throw well over 10 000 payloads (random bytes, random msgpack objects, schema-shaped maps with
junk in them, valid messages with one field mutated, byte-level mutations of valid encodings) at every
decoder. The oracle is an independent re-statement of the schema (``SCHEMA`` / ``oracle_valid`` below):
the decoders must accept exactly what it accepts, and must never raise anything but ProtocolError.
"""

from __future__ import annotations

import logging
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dmca.protocol import keys
from dmca.protocol.messages import (
    KINDS,
    MAX_NEIGHBOURS,
    MAX_PAYLOAD,
    PROTOCOL_VERSION,
    Bcast,
    Cmd,
    DropCounter,
    IntentQuery,
    IntentReply,
    Mission,
    ProtocolError,
    Sense,
    State,
    Stats,
    decode,
    decode_any,
    decode_bcast,
    decode_cmd,
    decode_intent_query,
    decode_intent_reply,
    decode_mission,
    decode_sense,
    decode_state,
    decode_stats,
    encode,
)

# ------------------------------------------------------------------------------------------------------------
# keys


def test_keys_layout():
    k = keys.FleetKeys("demo-1_x")
    assert k.prefix == "dmca/demo-1_x"
    assert keys.sense_key("f", 3) == "dmca/f/agent/3/sense"
    assert keys.mission_key("f", 0) == "dmca/f/agent/0/mission"
    assert keys.intent_key("f", 12) == "dmca/f/agent/12/intent"
    assert keys.cmd_key("f", 7) == "dmca/f/agent/7/cmd"
    assert keys.bcast_key("f", 7) == "dmca/f/agent/7/intent/bcast"
    assert keys.alive_key("f", 7) == "dmca/f/alive/7"
    assert keys.state_key("f", 7) == "dmca/f/agent/7/state"
    assert keys.stats_key("f", 7) == "dmca/f/agent/7/stats"
    assert keys.all_state("f") == "dmca/f/agent/*/state"
    assert keys.all_stats("f") == "dmca/f/agent/*/stats"
    assert k.state(2) == "dmca/demo-1_x/agent/2/state" and k.all_stats == "dmca/demo-1_x/agent/*/stats"
    assert keys.all_cmd("f") == "dmca/f/agent/*/cmd"
    assert keys.all_alive("f") == "dmca/f/alive/*"
    assert keys.all_bcast("f") == "dmca/f/agent/*/intent/bcast"
    assert keys.all_sense("f") == "dmca/f/agent/*/sense"
    assert keys.all_intent("f") == "dmca/f/agent/*/intent"
    assert keys.all_mission("f") == "dmca/f/agent/*/mission"
    assert keys.all_keys("f") == "dmca/f/**"
    assert k.cmd(np.int64(5)) == "dmca/demo-1_x/agent/5/cmd"
    assert k.all_cmd == "dmca/demo-1_x/agent/*/cmd"
    assert not any(key.startswith("/") for key in (k.cmd(1), k.all, k.alive(2)))


@pytest.mark.parametrize("kind", ["sense", "mission", "intent", "cmd", "bcast", "state", "stats", "alive"])
@pytest.mark.parametrize("agent_id", [0, 1, 42, keys.MAX_ID])
def test_keys_parse_roundtrip(kind, agent_id):
    builder = {
        "sense": keys.sense_key,
        "mission": keys.mission_key,
        "intent": keys.intent_key,
        "cmd": keys.cmd_key,
        "bcast": keys.bcast_key,
        "state": keys.state_key,
        "stats": keys.stats_key,
        "alive": keys.alive_key,
    }[kind]
    key = builder("fleet", agent_id)
    parsed = keys.parse_key(key)
    assert parsed == keys.ParsedKey("fleet", kind, agent_id)
    assert keys.id_from_key(key, kind=kind, fleet="fleet") == agent_id
    assert keys.FleetKeys("fleet").parse(key, kind) == agent_id
    with pytest.raises(ValueError, match="expected a"):
        keys.id_from_key(key, kind="cmd" if kind != "cmd" else "sense")
    with pytest.raises(ValueError, match="fleet"):
        keys.id_from_key(key, fleet="other")


@pytest.mark.parametrize("fleet", ["", "a/b", "a*", "a b", "é", "x" * 65, None, 3, "a.b", "**"])
def test_keys_bad_fleet(fleet):
    with pytest.raises(ValueError, match="fleet"):
        keys.cmd_key(fleet, 1)
    with pytest.raises(ValueError, match="fleet"):
        keys.FleetKeys(fleet)


@pytest.mark.parametrize("agent_id", [-1, True, False, 1.0, "1", None, 2**31, np.float64(1.0)])
def test_keys_bad_id(agent_id):
    with pytest.raises(ValueError, match="id"):
        keys.cmd_key("f", agent_id)


@pytest.mark.parametrize(
    "key",
    [
        "/dmca/f/agent/1/cmd",
        "dmca/f/agent/01/cmd",
        "dmca/f/agent/-1/cmd",
        "dmca/f/agent/+1/cmd",
        "dmca/f/agent/x/cmd",
        "dmca/f/agent/*/cmd",
        "dmca/f/agent/1/foo",
        "dmca/f/agent/1/cmd/extra",
        "dmca/f/agent/1/intent/other",
        "dmca/f/agent/1/state/x",
        "dmca/f/agent/1/stats/x",
        "dmca/f/agent/1/State",
        "dmca/f/alive",
        "dmca/f/alive/1/2",
        "dmca/f/alive/99999999999",
        "other/f/agent/1/cmd",
        "dmca/f*/agent/1/cmd",
        "",
        "dmca",
    ],
)
def test_keys_parse_rejects(key):
    with pytest.raises(ValueError):
        keys.parse_key(key)


# ------------------------------------------------------------------------------------------------------------
# explicit round trips


def _sense(k: int = 3, seed: int = 0) -> Sense:
    rng = np.random.default_rng(seed)
    return Sense(
        id=4,
        tick=17,
        time=1.7,
        pos=(1.0, -2.0),
        vel=np.array([0.5, 0.25]),
        heading=-0.3,
        radius=0.5,
        n_id=np.arange(k) + 10,
        n_kind=["agent" if i % 3 else "obstacle" for i in range(k)],
        n_pos=rng.normal(size=(k, 2)),
        n_vel=rng.normal(size=(k, 2)).astype(np.float32),
        n_heading=rng.uniform(-math.pi, math.pi, size=k),
        n_radius=rng.uniform(0.2, 0.5, size=k),
        active=True,
    )


EXAMPLES = [
    _sense(0),
    _sense(3),
    _sense(64),
    Sense(id=0, tick=0, time=0.0, pos=(0, 0), vel=(0, 0), heading=0, radius=10.0, active=False),
    Mission(goal=(3.0, 4.0), v_pref=1.0, radius=0.5),
    Mission(goal=[-1, 2], v_pref=10.0, radius=0.2, heading=math.pi, scenario_id="circle-20/trial-3"),
    IntentQuery(tick=5, asker=2),
    IntentReply(id=3, tick=5, goal=(1.0, 2.0), v_pref=1.0, heading=0.1),
    Bcast(id=3, tick=5, goal=(1.0, 2.0), v_pref=1.0, heading=0.1),
    State(
        id=2, tick=17_971_684_599, time=1.7971684599e9, pos=(1.0, -2.0), vel=(0.5, 0), heading=3.0, radius=0.3
    ),
    Stats(id=0),
    Stats(
        id=3,
        has_mission=True,
        peers=[0, 1, 2],
        tick=12,
        decisions=10,
        served=5,
        served_bytes=430,
        refused=1,
        sensing="peers",
        sensed=(2, 0),
        states_sent=12,
        states_received=20,
        states_expired=1,
        dropped={"sense": 1, "intent_query": 2},
        policy="dmca",
        comm="learned",
        model="untrained",
    ),
    Cmd(id=1, tick=5, action=3, speed=1.0, dpsi=-math.pi / 12),
    Cmd(
        id=1,
        tick=5,
        action=-1,
        speed=0.0,
        dpsi=math.pi / 6,
        links=(4, 2, 9),
        queries_sent=3,
        replies_received=2,
        queries_failed=1,
        bytes_sent=54,
        bytes_received=237,
        compute_ms=1.25,
        decision_ms=2.5,
    ),
]

DECODERS = {
    Sense: decode_sense,
    Mission: decode_mission,
    IntentQuery: decode_intent_query,
    IntentReply: decode_intent_reply,
    Cmd: decode_cmd,
    Bcast: decode_bcast,
    State: decode_state,
    Stats: decode_stats,
}
ALL_DECODERS = [*DECODERS.values(), decode_any]


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_roundtrip_examples(msg):
    data = encode(msg)
    assert isinstance(data, bytes)
    back = DECODERS[type(msg)](data)
    assert type(back) is type(msg) and back == msg
    assert decode(data, type(msg)) == msg
    assert decode_any(data) == msg
    assert decode_any(bytearray(data)) == msg
    assert decode_any(memoryview(data)) == msg
    assert encode(back) == data  # canonical: same message, same bytes
    wire = msgpack.unpackb(data)
    assert wire["v"] == PROTOCOL_VERSION and wire["t"] == type(msg).TAG
    for other_cls, other in DECODERS.items():
        if other_cls is not type(msg):
            with pytest.raises(ProtocolError) as e:
                other(data)
            assert e.value.field == "t"


def test_sense_normalised_and_frozen():
    s = _sense(5)
    assert s.k == 5
    assert s.n_pos.shape == (5, 2) and s.n_pos.dtype == np.float64
    assert s.n_vel.dtype == np.float64 and s.n_id.dtype == np.int64
    assert s.n_is_agent.tolist() == [k == "agent" for k in s.n_kind]
    assert isinstance(s.pos, tuple) and type(s.pos[0]) is float
    with pytest.raises(ValueError):
        s.n_pos[0, 0] = 1.0  # read-only
    with pytest.raises(AttributeError):
        s.tick = 3  # frozen
    flat = Sense(**{**_fields(s), "n_pos": s.n_pos.reshape(-1)})
    assert flat == s
    assert s != _sense(5, seed=1)
    c = Cmd(id=np.int32(1), tick=np.int64(2), action=np.int8(-1), speed=np.float32(0.5), dpsi=0)
    assert type(c.id) is int and type(c.speed) is float and type(c.dpsi) is float
    assert decode_cmd(encode(c)) == c


def _fields(s: Sense) -> dict:
    return {name: getattr(s, name) for name in Sense.WIRE}


def test_sense_sizes():
    big = _sense(MAX_NEIGHBOURS)
    data = encode(big)
    assert len(data) < MAX_PAYLOAD
    assert decode_sense(data) == big
    assert len(encode(_sense(64))) < 5000
    with pytest.raises(ProtocolError, match="n_id"):
        _sense(MAX_NEIGHBOURS + 1)
    wire = big.to_wire()
    wire["n_id"].append(5000)
    with pytest.raises(ProtocolError) as e:
        decode_sense(msgpack.packb(wire))
    assert e.value.field == "n_id"


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: Cmd(id=1, tick=0, action=0, speed=1.0, dpsi=0.0, links=(2, 2)), "links"),
        (lambda: Cmd(id=1, tick=0, action=0, speed=1.0, dpsi=0.0, links=(1,)), "links"),
        (lambda: Cmd(id=1, tick=0, action=0, speed=-1.0, dpsi=0.0), "speed"),
        (lambda: Cmd(id=1, tick=0, action=True, speed=1.0, dpsi=0.0), "action"),
        (lambda: Mission(goal=(0, 0), v_pref=0.0, radius=0.5), "v_pref"),
        (lambda: Mission(goal=(0, 0), v_pref=1.0, radius=0.5, scenario_id=3), "scenario_id"),
        (lambda: Mission(goal=(0, 0, 0), v_pref=1.0, radius=0.5), "goal"),
        (lambda: Mission(goal=("a", 0), v_pref=1.0, radius=0.5), "goal"),
        (lambda: Mission(goal=np.array(["1", "2"]), v_pref=1.0, radius=0.5), "goal"),
        (lambda: Mission(goal=(float("nan"), 0), v_pref=1.0, radius=0.5), "goal"),
        (lambda: IntentQuery(tick=-1, asker=0), "tick"),
        (lambda: IntentReply(id=0, tick=0, goal=(0, 0), v_pref=1.0, heading=float("inf")), "heading"),
        (lambda: Sense(**{**_fields(_sense(2)), "n_kind": ["agent", "robot"]}), "n_kind"),
        (lambda: Sense(**{**_fields(_sense(2)), "n_radius": [0.5, 0.0]}), "n_radius"),
        (lambda: Sense(**{**_fields(_sense(2)), "n_pos": np.zeros((3, 2))}), "n_pos"),
        (lambda: Sense(**{**_fields(_sense(2)), "n_vel": [[0, 0], [0]]}), "n_vel"),
        (lambda: Sense(**{**_fields(_sense(2)), "active": 1}), "active"),
        (lambda: State(id=0, tick=0, time=-1.0, pos=(0, 0), vel=(0, 0), heading=0, radius=0.3), "time"),
        (lambda: State(id=0, tick=0, time=0.0, pos=(0, 0), vel=(0, 0), heading=0, radius=0.0), "radius"),
        (lambda: Stats(id=0, sensing="sim"), "sensing"),
        (lambda: Stats(id=0, peers=[1, -1]), "peers"),
        (lambda: Stats(id=0, dropped={"": 1}), "dropped"),
        (lambda: Stats(id=0, dropped={"x": -1}), "dropped"),
        (lambda: Stats(id=0, dropped={f"k{i}": 1 for i in range(33)}), "dropped"),
        (lambda: Stats(id=0, served=-1), "served"),
        (lambda: Stats(id=0, policy="x" * 257), "policy"),
        (lambda: Stats(id=0, has_mission=1), "has_mission"),
    ],
)
def test_construction_validates(make, field):
    with pytest.raises(ProtocolError) as e:
        make()
    assert e.value.field == field
    assert repr(field) in str(e.value)


def test_encode_rejects_non_messages():
    with pytest.raises(TypeError):
        encode({"v": 1})  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        decode(b"\x80", dict)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1",
        b"\x80",
        b"\x00" * (MAX_PAYLOAD + 1),
        b"\x91" * 200_000 + b"\x00",  # deep nesting
        b"\xdd\xff\xff\xff\xff",  # array32 claiming 4 G elements
        b"\xc7\x01\x05\x00",  # ext type
        b"\xd6\xff\x00\x00\x00\x00",  # timestamp ext
        msgpack.packb({1: 2}),  # non-str key
        msgpack.packb({"v": 1, "t": "cmd"}) + b"\x00",  # extra data
        b"\xa2\xff\xfe",  # invalid utf-8 str
        None,
        5,
        "text",
        [1, 2],
        object(),
    ],
)
def test_decoders_reject_junk(payload):
    for dec in ALL_DECODERS:
        with pytest.raises(ProtocolError) as e:
            dec(payload)
        assert "unexpected decoder failure" not in str(e.value)


def test_decode_accepts_zbytes():
    zenoh = pytest.importorskip("zenoh")
    msg = EXAMPLES[-1]
    assert decode_cmd(zenoh.ZBytes(encode(msg))) == msg


def test_drop_counter(caplog):
    counter = DropCounter(logger=logging.getLogger("test.drop"), node="world")
    good = encode(EXAMPLES[-1])
    with caplog.at_level(logging.WARNING, logger="test.drop"):
        assert counter.decode("cmd", decode_cmd, good) == EXAMPLES[-1]
        for _ in range(5):
            assert counter.decode("cmd", decode_cmd, b"\xc1") is None
        assert counter.decode("sense", decode_sense, good) is None
        counter.drop("cmd", "by hand")
    assert counter["cmd"] == 6 and counter["sense"] == 1 and counter["mission"] == 0
    assert counter.counts == {"cmd": 6, "sense": 1} and counter.total == 7
    records = [r for r in caplog.records if r.name == "test.drop"]
    assert len(records) == 2  # once per kind
    assert "world" in records[0].getMessage() and "cmd" in records[0].getMessage()
    counter.reset()
    assert counter.total == 0

    def buggy(_payload):
        raise RuntimeError("bug")

    with pytest.raises(RuntimeError):  # only ProtocolError is swallowed
        counter.decode("cmd", buggy, good)


# ------------------------------------------------------------------------------------------------------------
# independent schema (the oracle of the fuzz tests)

MAX_ID = 2**31 - 1
MAX_TICK = 2**53
MAX_COUNT = 2**62
TWO_PI = 2 * math.pi


def _is_num(x):
    return type(x) is int or type(x) is float


def _num(lo, hi, lo_open=False):
    def check(x):
        if not _is_num(x):
            return False
        v = float(x)
        return math.isfinite(v) and lo <= v <= hi and not (lo_open and v == lo)

    return check


def _int(lo, hi):
    return lambda x: type(x) is int and lo <= x <= hi


def _opt(check):
    return lambda x: x is None or check(x)


def _list_of(check, n=None, max_len=1024):
    def f(x):
        return type(x) is list and len(x) <= max_len and (n is None or len(x) == n) and all(map(check, x))

    return f


coord = _num(-1e6, 1e6)
vec2 = _list_of(coord, 2)
ident = _int(0, MAX_ID)
tick = _int(0, MAX_TICK)
episode = _int(0, 2**53 - 1)
count = _int(0, MAX_COUNT)
vpref = _num(0, 10, lo_open=True)
short_str = lambda x: type(x) is str and len(x) <= 256  # noqa: E731


def _counts_ok(x) -> bool:
    return (
        type(x) is dict
        and len(x) <= 32
        and all(
            type(a) is str and 1 <= len(a) <= 64 and type(b) is int and 0 <= b <= MAX_COUNT
            for a, b in x.items()
        )
    )


STATS_COUNTERS = ("decisions", "served", "served_bytes", "refused", "bcast_sent", "bcast_received",
                  "bcast_bytes_sent", "bcast_bytes_received", "bcast_missing", "states_sent",
                  "states_received", "states_expired")  # fmt: skip

SCHEMA = {
    "sense": {
        "id": ident,
        "tick": tick,
        "time": _num(0, 1e12),
        "pos": vec2,
        "vel": vec2,
        "heading": coord,
        "radius": _num(0, 10, lo_open=True),
        "n_id": _list_of(ident),
        "n_kind": _list_of(lambda k: type(k) is str and k in KINDS, max_len=10**9),
        "n_pos": _list_of(coord, max_len=10**9),
        "n_vel": _list_of(coord, max_len=10**9),
        "n_heading": _list_of(coord, max_len=10**9),
        "n_radius": _list_of(_num(0, 1e3, lo_open=True), max_len=10**9),
        "active": lambda x: type(x) is bool,
        "episode": episode,
    },
    "mission": {
        "goal": vec2,
        "v_pref": vpref,
        "radius": _num(0, 10, lo_open=True),
        "heading": _opt(coord),
        "scenario_id": _opt(lambda s: type(s) is str and len(s) <= 256),
        "episode": _opt(episode),
    },
    "intent_query": {"tick": tick, "asker": ident},
    "intent_reply": {"id": ident, "tick": tick, "goal": vec2, "v_pref": vpref, "heading": coord},
    "bcast": {"id": ident, "tick": tick, "goal": vec2, "v_pref": vpref, "heading": coord},
    "cmd": {
        "id": ident,
        "tick": tick,
        "action": _int(-1, 255),
        "speed": _num(0, 100),
        "dpsi": _num(-TWO_PI, TWO_PI),
        "links": _list_of(ident),
        "queries_sent": count,
        "replies_received": count,
        "queries_failed": count,
        "bytes_sent": count,
        "bytes_received": count,
        "compute_ms": _num(0, 1e9),
        "decision_ms": _num(0, 1e9),
        "safety_override": lambda x: type(x) is bool,
        "safety_fallback": lambda x: type(x) is bool,
        "episode": episode,
    },
    "state": {
        "id": ident,
        "tick": tick,
        "time": _num(0, 1e12),
        "pos": vec2,
        "vel": vec2,
        "heading": coord,
        "radius": _num(0, 10, lo_open=True),
    },
    "stats": {
        "id": ident,
        "has_mission": lambda x: type(x) is bool,
        "peers": _list_of(ident, max_len=2048),
        "tick": tick,
        **{c: count for c in STATS_COUNTERS},
        "sensing": lambda x: type(x) is str and x in ("world", "peers"),
        "sensed": _list_of(ident),
        "dropped": _counts_ok,
        "policy": short_str,
        "comm": short_str,
        "model": short_str,
        "safety": short_str,
        "episode": episode,
    },
}
CLASSES = {"sense": Sense, "mission": Mission, "intent_query": IntentQuery, "intent_reply": IntentReply,
           "bcast": Bcast, "cmd": Cmd, "state": State, "stats": Stats}  # fmt: skip
TAGS = list(SCHEMA)


def oracle_valid(tag, d) -> bool:
    schema = SCHEMA[tag]
    if type(d) is not dict or set(d) != set(schema) | {"v", "t"}:
        return False
    if type(d["v"]) is not int or d["v"] != PROTOCOL_VERSION or type(d["t"]) is not str or d["t"] != tag:
        return False
    if not all(check(d[name]) for name, check in schema.items()):
        return False
    if tag == "sense":
        k = len(d["n_id"])
        lengths = (len(d["n_kind"]), len(d["n_heading"]), len(d["n_radius"]))
        return lengths == (k, k, k) and len(d["n_pos"]) == 2 * k and len(d["n_vel"]) == 2 * k
    if tag == "cmd":
        return len(set(d["links"])) == len(d["links"]) and d["id"] not in d["links"]
    return True


# ------------------------------------------------------------------------------------------------------------
# strategies


def floats(lo, hi, exclude_min=False):
    return st.floats(lo, hi, exclude_min=exclude_min, allow_nan=False, allow_infinity=False)


def _int_if_even(v: float):
    """Even integral floats travel as msgpack ints (valid on the wire), the others as floats."""
    return int(v) if v.is_integer() and abs(v) < 2**53 and int(v) % 2 == 0 else v


def maybe_int(s):
    return s.map(_int_if_even)


# scalars come from hypothesis (edge-biased); arrays from a numpy generator seeded by hypothesis (cheap)
s_coord = maybe_int(floats(-1e6, 1e6))
s_vec2 = st.tuples(s_coord, s_coord).map(list)
s_id = st.integers(0, MAX_ID)
s_tick = st.integers(0, MAX_TICK)
s_episode = st.integers(0, 2**53 - 1)
s_count = st.integers(0, MAX_COUNT)
s_vpref = maybe_int(floats(0, 10, exclude_min=True))
s_radius = maybe_int(floats(0, 10, exclude_min=True))
s_ms = maybe_int(floats(0, 1e9))
s_seed = st.integers(0, 2**32 - 1)


def _rng_floats(rng, n, lo=-1e6, hi=1e6, exclude_min=False):
    """n valid numbers in [lo, hi]: mostly moderate, some extreme, some exact bounds, some ints."""
    mode = rng.integers(0, 4, size=n)
    a = np.where(mode == 0, rng.uniform(lo, hi, size=n), np.clip(rng.normal(size=n) * 5, lo, hi))
    a = np.where(mode == 3, np.round(a), a)
    edge = rng.random(n) < 0.03
    a[edge] = rng.choice([lo, hi], size=int(edge.sum()))
    if exclude_min:
        a[a <= lo] = hi
    return [_int_if_even(float(v)) for v in a]


VALID_FIELDS = {
    "mission": {
        "goal": s_vec2,
        "v_pref": s_vpref,
        "radius": s_radius,
        "heading": st.none() | s_coord,
        "scenario_id": st.none() | st.text(max_size=256),
        "episode": st.none() | s_episode,
    },
    "intent_query": {"tick": s_tick, "asker": s_id},
    "intent_reply": {"id": s_id, "tick": s_tick, "goal": s_vec2, "v_pref": s_vpref, "heading": s_coord},
    "bcast": {"id": s_id, "tick": s_tick, "goal": s_vec2, "v_pref": s_vpref, "heading": s_coord},
    "state": {
        "id": s_id, "tick": s_tick, "time": maybe_int(floats(0, 1e12)), "pos": s_vec2, "vel": s_vec2,
        "heading": s_coord, "radius": s_radius,
    },
    "stats": {
        "id": s_id, "has_mission": st.booleans(), "peers": st.lists(s_id, max_size=8), "tick": s_tick,
        **{c: s_count for c in STATS_COUNTERS},
        "sensing": st.sampled_from(["world", "peers"]), "sensed": st.lists(s_id, max_size=8),
        "dropped": st.dictionaries(st.text(min_size=1, max_size=64), s_count, max_size=6),
        "policy": st.text(max_size=256), "comm": st.text(max_size=20), "model": st.text(max_size=20),
        "safety": st.text(max_size=20), "episode": s_episode,
    },
}  # fmt: skip


@st.composite
def valid_wire(draw, tag=None):
    """A valid wire map (Python values, before msgpack) of message type ``tag`` (random if None)."""
    tag = tag or draw(st.sampled_from(TAGS))
    rng = np.random.default_rng(draw(s_seed))
    d = {"v": PROTOCOL_VERSION, "t": tag}
    if tag == "sense":
        k = int(rng.choice([0, 1, 2, 3, rng.integers(0, 17), rng.integers(0, 65)]))
        d.update(
            id=draw(s_id),
            tick=draw(s_tick),
            time=draw(maybe_int(floats(0, 1e12))),
            pos=draw(s_vec2),
            vel=draw(s_vec2),
            heading=draw(s_coord),
            radius=draw(s_radius),
            n_id=[int(i) for i in rng.integers(0, [100, MAX_ID + 1][int(rng.integers(0, 2))], size=k)],
            n_kind=[KINDS[int(i)] for i in rng.integers(0, 2, size=k)],
            n_pos=_rng_floats(rng, 2 * k),
            n_vel=_rng_floats(rng, 2 * k),
            n_heading=_rng_floats(rng, k),
            n_radius=_rng_floats(rng, k, 0.0, 1e3, exclude_min=True),
            active=draw(st.booleans()),
            episode=draw(s_episode),
        )
    elif tag == "cmd":
        ident_ = draw(s_id)
        n_links = int(rng.integers(0, 9))
        links = [int(i) for i in rng.permutation(min(64, MAX_ID))[: n_links + 1] if i != ident_][:n_links]
        d.update(
            id=ident_,
            tick=draw(s_tick),
            action=draw(st.integers(-1, 255)),
            speed=draw(maybe_int(floats(0, 100))),
            dpsi=draw(maybe_int(floats(-TWO_PI, TWO_PI))),
            links=links,
            queries_sent=draw(s_count),
            replies_received=int(rng.integers(0, 10)),
            queries_failed=int(rng.integers(0, 10)),
            bytes_sent=draw(s_count),
            bytes_received=int(rng.integers(0, MAX_COUNT + 1)),
            compute_ms=draw(s_ms),
            decision_ms=float(rng.uniform(0, 100)),
            safety_override=bool(rng.integers(0, 2)),
            safety_fallback=bool(rng.integers(0, 2)),
            episode=draw(s_episode),
        )
    else:
        for name, strategy in VALID_FIELDS[tag].items():
            d[name] = draw(strategy)
    if rng.random() < 0.5:  # key order does not matter
        items = list(d.items())
        d = dict(items[i] for i in rng.permutation(len(items)))
    assert oracle_valid(tag, d), d  # the strategy itself must be right
    return d


NAN, INF = float("nan"), float("inf")
EDGE = [0, 1, -1, 0.0, -0.0, 1e-300, -1e-300, 0.5, 10, 10.0, 10.000000001, 100.0, 100.1, 255, 256, -2,
        1e3, 1000.1, 1e6, 1e6 + 1, 1e9, 1e12, 1e13, TWO_PI, TWO_PI + 1e-9, MAX_ID, MAX_ID + 1, MAX_TICK,
        MAX_TICK + 1, MAX_COUNT, MAX_COUNT + 1, 2**63 - 1, 2**64 - 1, -(2**63), 1e300, -1e300, NAN, INF,
        -INF, True, False, None, "", "agent", "obstacle", "robot", "x" * 256, "x" * 257, b"", b"agent",
        [], [0.0], [0.0, 0.0], [1, 2], [0.0, 0.0, 0.0], [True, 0.0], [NAN, 0.0], [0.0, INF], [None, 1],
        ["agent"], ["robot"], [[0.0, 0.0]], [-1], [MAX_ID + 1], [1, 1], [1.0], {}, {"v": 1}]  # fmt: skip

s_leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(),
    st.text(max_size=12),
    st.binary(max_size=12),
    st.sampled_from(EDGE),
)
ALL_NAMES = sorted({name for schema in SCHEMA.values() for name in schema} | {"v", "t"})
s_obj = st.recursive(
    s_leaf,
    lambda c: (
        st.lists(c, max_size=6)
        | st.dictionaries(
            st.sampled_from(ALL_NAMES) | st.text(max_size=6) | st.binary(max_size=4), c, max_size=6
        )
    ),
    max_leaves=12,
)
s_junk = st.one_of(st.sampled_from(EDGE), s_obj)


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def check_all_decoders(data: bytes, expect_valid_tag: str | None = None) -> None:
    """Every decoder either rejects with ProtocolError or returns a message that round-trips.

    If ``expect_valid_tag`` is given the payload is known valid for that type, so that decoder (and
    decode_any) must accept it and every other one must reject it.
    """
    for cls, dec in DECODERS.items():
        try:
            msg = dec(data)
        except ProtocolError as e:
            assert "unexpected decoder failure" not in str(e), e
            assert cls.TAG != expect_valid_tag, f"valid {expect_valid_tag} rejected: {e}"
            continue
        assert type(msg) is cls
        assert expect_valid_tag in (None, cls.TAG)
        assert dec(encode(msg)) == msg
    try:
        msg = decode_any(data)
    except ProtocolError as e:
        assert "unexpected decoder failure" not in str(e), e
        assert expect_valid_tag is None
    else:
        assert decode_any(encode(msg)) == msg


FUZZ = dict(deadline=None, database=None, suppress_health_check=list(HealthCheck))
N_EXAMPLES = {
    "valid": 1500,
    "random_bytes": 2500,
    "random_msgpack": 1000,
    "schema_shaped": 3000,
    "mutated": 2500,
    "byte_mutated": 1000,
}
assert sum(N_EXAMPLES.values()) >= 10_000


@settings(max_examples=N_EXAMPLES["valid"], **FUZZ)
@given(valid_wire())
def test_fuzz_valid_accepted(wire):
    tag = wire["t"]
    data = _pack(wire)
    msg = decode(data, CLASSES[tag])
    check_all_decoders(data, expect_valid_tag=tag)
    # the decoded message is the wire content (ints in float fields become floats, arrays become arrays)
    again = msgpack.unpackb(encode(msg))
    assert set(again) == set(wire)
    for name, value in wire.items():
        if isinstance(value, list):
            assert np.array_equal(np.asarray(again[name]), np.asarray(value)), name
        else:
            assert again[name] == value, name
    # and the same message built by hand encodes to the same bytes
    built = CLASSES[tag](**{k: v for k, v in wire.items() if k not in ("v", "t")})
    assert built == msg and encode(built) == encode(msg)


@settings(max_examples=N_EXAMPLES["random_bytes"], **FUZZ)
@given(st.binary(max_size=400))
def test_fuzz_random_bytes(data):
    check_all_decoders(data)


@settings(max_examples=N_EXAMPLES["random_msgpack"], **FUZZ)
@given(s_obj)
def test_fuzz_random_msgpack(obj):
    check_all_decoders(_pack(obj))


@st.composite
def schema_shaped(draw):
    """A valid wire map where some values are replaced by junk, some keys dropped or added."""
    wire = draw(valid_wire())
    rng = np.random.default_rng(draw(s_seed))

    def junk():  # mostly edge values (cheap), sometimes a random msgpack object
        return EDGE[int(rng.integers(0, len(EDGE)))] if rng.random() < 0.75 else draw(s_obj)

    for name in list(wire):
        roll = int(rng.integers(0, 100))
        if roll < 12:
            wire[name] = junk()
        elif roll < 15:
            del wire[name]
        elif roll < 18 and isinstance(wire[name], list):
            lst = list(wire[name])
            lst.insert(int(rng.integers(0, len(lst) + 1)), junk())
            wire[name] = lst
        elif roll < 21 and isinstance(wire[name], list) and wire[name]:
            lst = list(wire[name])
            lst[int(rng.integers(0, len(lst)))] = junk()
            wire[name] = lst
    if rng.random() < 0.05:
        wire[draw(st.sampled_from(ALL_NAMES) | st.text(max_size=5))] = junk()
    return wire


@settings(max_examples=N_EXAMPLES["schema_shaped"], **FUZZ)
@given(schema_shaped(), st.sampled_from(TAGS))
def test_fuzz_schema_shaped(wire, as_tag):
    data = _pack(wire)
    own = wire.get("t")
    for tag in {as_tag, own if isinstance(own, str) and own in SCHEMA else as_tag}:
        expected = oracle_valid(tag, wire)
        try:
            msg = decode(data, CLASSES[tag])
        except ProtocolError as e:
            assert "unexpected decoder failure" not in str(e), e
            assert not expected, f"valid {tag} rejected: {e}"
        else:
            assert expected, f"invalid {tag} accepted: {wire!r}"
            assert decode(encode(msg), CLASSES[tag]) == msg
    check_all_decoders(data)


# valid messages with exactly one thing wrong: the decoder must reject them and name the field
WRONG_TYPE = {
    "int": [1.0, 0.5, True, False, None, "1", b"1", [1], {"a": 1}],
    "float": [True, False, None, "1.0", b"\x00", [1.0], {}],
    "float?": [True, "x", b"", [0.0], {}],
    "int?": [1.0, 0.5, True, "1", b"1", [1], {}],
    "bool": [0, 1, None, "true", 1.0, []],
    "str?": [1, 1.0, True, b"abc", [], {}],
    "str": [None, 1, 1.0, True, b"abc", [], {}],
    "counts": [None, 0, "x", b"", [], [["a", 1]], True, {"a": 1.0}, {"a": True}, {"a": None}, {b"a": 1}],
    "floats": [0.0, 1, None, "ab", b"ab", {}, True],
    "ints": [0, None, "1", b"\x01", {}, True],
    "strs": ["agent", None, 0, b"agent", {}],
}
BAD_ELEMENT = {
    "floats": [True, None, "1", [0.0], {}, b"", NAN, INF, -INF, 1e300, 2**64 - 1],
    "ints": [1.0, True, None, "1", [1], -1, MAX_ID + 1, 2**63],
    "strs": [0, None, b"agent", "robot", "", ["agent"]],
}
BAD_VALUE = {
    "id": [-1, MAX_ID + 1, 2**63, -(2**63), 2**64 - 1],
    "asker": [-1, MAX_ID + 1, 2**64 - 1],
    "tick": [-1, MAX_TICK + 1, 2**63, 2**64 - 1],
    "episode": [-1, 2**53, 2**63, 2**64 - 1],
    "time": [-1.0, -1e-300, 1e13, NAN, INF, -INF, 1e300, -1],
    "heading": [NAN, INF, -INF, 1e300, -1e300, 1e7, 2**64 - 1],
    "radius": [0, 0.0, -0.0, -0.5, 10.000001, 11, 1e300, NAN, INF],
    "v_pref": [0, 0.0, -1.0, 10.5, NAN, INF],
    "scenario_id": ["x" * 257],
    "action": [-2, 256, 2**63],
    "speed": [-0.1, -1e-300, 100.5, NAN, INF],
    "dpsi": [7.0, -7.0, NAN, INF, -INF],
    "compute_ms": [-1.0, NAN, INF, 1e10],
    "decision_ms": [-1e-9, NAN, -INF],
    "sensing": ["robot", "", "World", "x" * 300],
    "policy": ["x" * 257], "comm": ["x" * 257], "model": ["x" * 257],
    "dropped": [{"": 1}, {"a": -1}, {"a": MAX_COUNT + 1}, {"x" * 65: 1}, {f"k{i}": 0 for i in range(33)}],
    **{c: [-1, MAX_COUNT + 1, 2**63, 2**64 - 1] for c in STATS_COUNTERS},
    **{c: [-1, MAX_COUNT + 1, 2**63, 2**64 - 1] for c in
       ("queries_sent", "replies_received", "queries_failed", "bytes_sent", "bytes_received")},
}  # fmt: skip
WIRE_TYPES = {tag: CLASSES[tag].WIRE for tag in TAGS}


@st.composite
def mutated(draw):
    """(wire, tag, fields the error may name): a valid map with exactly one defect."""
    wire = draw(valid_wire())
    tag = wire["t"]
    names = [n for n in wire if n not in ("v", "t")]
    how = draw(st.sampled_from(["delete", "extra", "version", "tag", "retype", "value", "element", "length",
                                "cross"]))  # fmt: skip
    name = draw(st.sampled_from(names))
    wt = WIRE_TYPES[tag][name]
    if how == "delete":
        name = draw(st.sampled_from([*names, "v", "t"]))
        del wire[name]
        return wire, tag, {name}
    if how == "extra":
        extra = draw(st.sampled_from(["extra", "V", "ids", "x" * 40]) | st.text(min_size=1, max_size=8))
        if extra in wire:
            extra = extra + "_"
        wire[extra] = draw(s_junk)
        return wire, tag, {extra}
    if how == "version":
        wire["v"] = draw(st.sampled_from([0, PROTOCOL_VERSION - 1, PROTOCOL_VERSION + 1, -1, str(PROTOCOL_VERSION),
                                          float(PROTOCOL_VERSION), True, None, 2**64 - 1, [PROTOCOL_VERSION]]))
        return wire, tag, {"v"}
    if how == "tag":
        wire["t"] = draw(st.sampled_from([t for t in TAGS if t != tag] + ["", "Sense", None, 1, b"cmd"]))
        return wire, tag, {"t"}
    if how == "value" and name in BAD_VALUE:
        wire[name] = draw(st.sampled_from(BAD_VALUE[name]))
        return wire, tag, {name}
    if how == "element" and wt in BAD_ELEMENT and wire[name]:
        lst = list(wire[name])
        lst[draw(st.integers(0, len(lst) - 1))] = draw(st.sampled_from(BAD_ELEMENT[wt]))
        wire[name] = lst
        return wire, tag, {name}
    if how == "length" and wt in ("floats", "ints", "strs"):
        lst = list(wire[name])
        if lst and draw(st.booleans()):
            lst.pop()
        else:
            lst.append(lst[0] if lst else {"floats": 0.0, "ints": 0, "strs": "agent"}[wt])
        wire[name] = lst
        if name in ("pos", "vel", "goal") or name.startswith("n_") and name != "n_id":
            return wire, tag, {name}
        if name == "n_id":
            return wire, tag, {"n_kind"}  # n_id itself is fine; the arrays that follow no longer match
        if name == "links":  # the duplicate or shorter list is only invalid when it duplicates
            if len(lst) > len(set(lst)):
                return wire, tag, {"links"}
    if how == "cross" and tag == "cmd":
        lst = list(wire["links"])
        lst.append(wire["id"] if not lst or draw(st.booleans()) else lst[0])
        wire["links"] = lst
        return wire, tag, {"links"}
    if how == "cross" and tag == "sense" and wire["n_kind"]:
        wire["n_kind"] = list(wire["n_kind"])
        wire["n_kind"][0] = draw(st.sampled_from(["robot", "Agent", "agents", "", "obstacle "]))
        return wire, tag, {"n_kind"}
    # fall back: a value of the wrong type
    wire[name] = draw(st.sampled_from(WRONG_TYPE[wt]))
    return wire, tag, {name}


@settings(max_examples=N_EXAMPLES["mutated"], **FUZZ)
@given(mutated())
def test_fuzz_mutated_rejected(case):
    wire, tag, fields = case
    assert not oracle_valid(tag, wire), wire  # the mutation really is a defect
    data = _pack(wire)
    with pytest.raises(ProtocolError) as e:
        decode(data, CLASSES[tag])
    assert "unexpected decoder failure" not in str(e.value)
    assert e.value.field in fields, (str(e.value), fields)
    assert e.value.kind == tag
    check_all_decoders(data)


@settings(max_examples=N_EXAMPLES["byte_mutated"], **FUZZ)
@given(valid_wire(), st.data())
def test_fuzz_byte_mutations(wire, data):
    raw = bytearray(_pack(wire))
    how = data.draw(st.sampled_from(["flip", "truncate", "insert", "overwrite"]))
    i = data.draw(st.integers(0, len(raw) - 1))
    if how == "flip":
        raw[i] ^= 1 << data.draw(st.integers(0, 7))
    elif how == "truncate":
        del raw[i:]
    elif how == "insert":
        raw[i:i] = data.draw(st.binary(min_size=1, max_size=8))
    else:
        raw[i] = data.draw(st.integers(0, 255))
    check_all_decoders(bytes(raw))
