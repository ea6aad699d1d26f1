"""MCAP recordings of a run (issue 35): what the world saw, tick by tick, in formats robotics viewers read.

A recording is one MCAP file (``run.mcap``) of JSON messages, each channel with a JSON schema. Poses and the
scene use Foxglove's well-known schema names (``foxglove.PoseInFrame``, ``foxglove.SceneUpdate``,
``foxglove.Log``), which Foxglove (or Lichtblick) shows in its 3D and Log panels without a plug-in (not tried
in either app here: neither installs on this project's machines); the schemas written here describe the
fields we use, and the tests validate every message against them. Our own messages (``dmca.*``)
carry everything else. Topics (robot ``i``):

=====================  ========================  ====================================================
topic                  schema                    what, when
=====================  ========================  ====================================================
``/robot/i/pose``      foxglove.PoseInFrame      robot i's pose at every tick 0..T (the state sensed
                                                 at tick k; tick T is the final state)
``/world/state``       dmca.FleetState           the same ticks, every robot: position, velocity,
                                                 heading, goal, radius, v_pref, active, alive
``/world/cmds``        dmca.Cmds                 every command the world accepted, in arrival order,
                                                 one message per tick (those received since the last):
                                                 all fields of :class:`~dmca.protocol.Cmd` (so new
                                                 fields flow in), plus how the world received it
``/robot/i/stats``     dmca.Stats                the stats replies the world took (each one that differs
                                                 from the robot's previous; the last one counts)
``/world/tick``        dmca.WorldTick            per tick: robots deciding, deadline misses, links
``/world/events``      foxglove.Log (+ fields)   goal, collision, robot out of touch, back (reconnect)
                                                 or lost, deadline miss, watchdog stop, safety
                                                 override / fallback
``/scene``             foxglove.SceneUpdate      per tick: robots as disks with a heading arrow and a
                                                 goal marker, links as lines, colour by outcome
=====================  ========================  ====================================================

(Per-tick messages rather than one per robot, except the poses, keep the recording's cost low: the MCAP
writer costs about as much per message as encoding one.)

Two metadata records: ``run`` (written at the start: the run's options and the scenario, exactly) and
``final`` (at the end: what only the world's process knows then, e.g. its wall time and drop counts).
``dmca replay`` rebuilds ``summary.json`` from these alone (:mod:`dmca.sim_world.replay`).

Timestamps (the message's ``log_time``): simulation time (tick x dt) in lockstep, wall time (Unix ns) in
realtime; ``publish_time`` is always wall time; ``sequence`` numbers every message of a file in write order.

:class:`McapLog` is the generic writer (also used by ``dmca agent --record``); it can forward every message
to a live view (:mod:`dmca.sim_world.live_view`). :class:`WorldRecorder` is the world's recorder.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import queue
import threading
import time
from pathlib import Path
from typing import Any, Protocol

import numpy as np

PROFILE = "dmca"
RECORDING_VERSION = 1

# --- JSON schemas ------------------------------------------------------------------------------------------
# Written for the fields we emit; the names are Foxglove's well-known schema names.

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}


def _obj(props: dict[str, Any], title: str | None = None, required: bool = False) -> dict[str, Any]:
    d: dict[str, Any] = {"type": "object", "properties": props}
    if title:
        d["title"] = title
    if required:
        d["required"] = list(props)
    return d


_TIME = _obj({"sec": _INT, "nsec": _INT}, required=True)
_VEC3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM}, required=True)
_QUAT = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}, required=True)
_POSE = _obj({"position": _VEC3, "orientation": _QUAT}, required=True)
_COLOR = _obj({"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}, required=True)
_ARR = lambda item: {"type": "array", "items": item}  # noqa: E731

POSE_IN_FRAME = _obj({"timestamp": _TIME, "frame_id": _STR, "pose": _POSE}, "foxglove.PoseInFrame", True)

_CYLINDER = _obj({"pose": _POSE, "size": _VEC3, "bottom_scale": _NUM, "top_scale": _NUM, "color": _COLOR})
_SPHERE = _obj({"pose": _POSE, "size": _VEC3, "color": _COLOR})
_ARROW = _obj({"pose": _POSE, "shaft_length": _NUM, "shaft_diameter": _NUM, "head_length": _NUM,
               "head_diameter": _NUM, "color": _COLOR})  # fmt: skip
_LINE = _obj({"type": {"type": "integer", "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
              "pose": _POSE, "thickness": _NUM, "scale_invariant": _BOOL, "points": _ARR(_VEC3),
              "color": _COLOR, "colors": _ARR(_COLOR), "indices": _ARR(_INT)})  # fmt: skip
_TEXT = _obj({"pose": _POSE, "billboard": _BOOL, "font_size": _NUM, "scale_invariant": _BOOL, "color": _COLOR,
              "text": _STR})  # fmt: skip
_ENTITY = _obj({
    "timestamp": _TIME, "frame_id": _STR, "id": _STR, "lifetime": _TIME, "frame_locked": _BOOL,
    "metadata": _ARR(_obj({"key": _STR, "value": _STR})), "arrows": _ARR(_ARROW), "cubes": _ARR(_obj({})),
    "spheres": _ARR(_SPHERE), "cylinders": _ARR(_CYLINDER), "lines": _ARR(_LINE), "triangles": _ARR(_obj({})),
    "texts": _ARR(_TEXT), "models": _ARR(_obj({})),
})  # fmt: skip
SCENE_UPDATE = _obj(
    {"deletions": _ARR(_obj({"timestamp": _TIME, "type": _INT, "id": _STR})), "entities": _ARR(_ENTITY)},
    "foxglove.SceneUpdate",
)
LOG = _obj(
    {"timestamp": _TIME, "level": {"type": "integer", "description": "1 DEBUG 2 INFO 3 WARNING 4 ERROR 5 FATAL"},
     "message": _STR, "name": _STR, "file": _STR, "line": _INT,
     "kind": _STR, "robot": _INT, "tick": _INT, "step": _INT},
    "foxglove.Log",
)  # fmt: skip
_XY = {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2}
ROBOT_STATE = _obj({
    "tick": _INT, "time": _NUM, "id": _INT, "position": _XY, "velocity": _XY, "heading": _NUM, "goal": _XY,
    "radius": _NUM, "v_pref": _NUM, "active": _BOOL, "alive": _BOOL, "at_goal": _BOOL, "collided": _BOOL,
}, "dmca.RobotState", True)  # fmt: skip
FLEET_STATE = _obj({"tick": _INT, "time": _NUM, "robots": _ARR(ROBOT_STATE)}, "dmca.FleetState", True)
WORLD_TICK = _obj({
    "tick": _INT, "time": _NUM, "deciding": _ARR(_INT), "misses": _ARR(_INT), "links_made": _INT,
    "links": _ARR(_ARR(_INT)),
}, "dmca.WorldTick", True)  # fmt: skip

_WIRE_JSON = {"int": _INT, "float": _NUM, "ints": _ARR(_INT), "bool": _BOOL, "str": _STR,
              "floats": {"type": "array", "description": "numbers, or rows of numbers for a 2-D field"}}


def message_schema(cls: type, title: str, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """A JSON schema of a protocol message class, from its fields (and ``WIRE`` types where known)."""
    wire = getattr(cls, "WIRE", {})
    props: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        props[f.name] = dict(_WIRE_JSON.get(wire.get(f.name, ""), {}))
    props.update(extra or {})
    return _obj(props, title)


def fields_json(msg: Any) -> dict[str, Any]:
    """Every dataclass field of a protocol message as JSON values (tuples and arrays become lists)."""
    return {f.name: _plain(getattr(msg, f.name)) for f in dataclasses.fields(msg)}


def _plain(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (tuple, list)):
        return [_plain(v) for v in x]
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


# --- the generic writer ------------------------------------------------------------------------------------


class LiveSink(Protocol):
    """Where :class:`McapLog` forwards messages as well (a live viewer)."""

    def add_channel(self, topic: str, schema_name: str, schema: dict[str, Any]) -> None: ...
    def log(self, topic: str, data: bytes, log_time_ns: int) -> None: ...
    def close(self) -> None: ...


class McapLog:
    """A thread-safe MCAP writer of JSON messages: one channel per topic, one schema per name.

    ``mode``: ``"inline"`` writes in the caller; ``"deferred"`` queues messages (and :meth:`job` functions)
    and writes them, in submission order, when the owner calls :meth:`run_pending` at a moment it would
    otherwise wait (the world: while its robots decide). Callers keep their own order by submitting under
    their own locks. ``cpu_s`` is the recording's own cost: the callers' time in :meth:`log` / :meth:`job`,
    plus the CPU time spent writing. (A writer thread was measured too: the same CPU, but it fought the
    world's critical path for the GIL and lengthened its ticks by 17 %; BENCHMARKS.md.)
    """

    def __init__(
        self, path: str | Path | None, live: LiveSink | None = None, library: str = "dmca", mode: str = "inline",
        chunk_size: int = 1 << 20,
    ) -> None:
        if mode not in ("inline", "deferred"):
            raise ValueError(f"mode must be inline or deferred, got {mode!r}")
        self.path = None if path is None else Path(path)
        self._file: Any = None
        self._w: Any = _NullWriter()
        if self.path is not None:  # None: only the live view
            from mcap.writer import CompressionType, Writer

            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
            self._w = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library=library)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()
        self._seq = 0
        self.live = live
        self.caller_s = 0.0
        self.writer_cpu_s = 0.0
        self.messages = 0
        self.closed = False
        self._q: queue.SimpleQueue[Any] | None = queue.SimpleQueue() if mode == "deferred" else None
        self.error: BaseException | None = None
        self._pending_lock = threading.Lock()

    @property
    def cpu_s(self) -> float:
        return self.caller_s + self.writer_cpu_s

    def channel(self, topic: str, schema: dict[str, Any]) -> int:
        """The channel id of ``topic`` (declared on first use, with ``schema``, whose title names it)."""
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        with self._lock:
            cid = self._channels.get(topic)
            if cid is not None:
                return cid
            name = str(schema["title"])
            sid = self._schemas.get(name)
            if sid is None:
                data = json.dumps(schema, separators=(",", ":")).encode()
                sid = self._schemas[name] = self._w.register_schema(name=name, encoding="jsonschema", data=data)
            cid = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = cid
        if self.live is not None:
            self.live.add_channel(topic, name, schema)
        return cid

    def write(self, topic: str, schema: dict[str, Any], data: str | bytes, log_time_ns: int,
              publish_ns: int | None = None) -> None:  # fmt: skip
        """Write one encoded message now (callers of a queued log call it from :meth:`job` functions)."""
        b = data.encode() if isinstance(data, str) else data
        cid = self.channel(topic, schema)
        with self._lock:
            if self.closed:
                return
            self._seq += 1
            self._w.add_message(cid, log_time=int(log_time_ns), data=b, sequence=self._seq & 0xFFFFFFFF,
                                publish_time=time.time_ns() if publish_ns is None else publish_ns)  # fmt: skip
            self.messages += 1
        if self.live is not None:
            self.live.log(topic, b, int(log_time_ns))

    def log(self, topic: str, schema: dict[str, Any], obj: dict[str, Any] | str | bytes, log_time_ns: int) -> None:
        """One message: a dict (JSON-encoded now, or when the queue is written) or encoded JSON."""
        t0 = time.perf_counter()
        if self._q is None:
            data = obj if isinstance(obj, (str, bytes)) else _dumps(obj)
            self.write(topic, schema, data, log_time_ns)
        elif not self.closed:
            self._q.put((self._log_job, (topic, schema, obj, log_time_ns, time.time_ns())))
        self.caller_s += time.perf_counter() - t0

    def _log_job(self, topic: str, schema: dict[str, Any], obj: Any, ns: int, pub: int) -> None:
        self.write(topic, schema, obj if isinstance(obj, (str, bytes)) else _dumps(obj), ns, pub)

    def job(self, fn: Any, *args: Any) -> None:
        """Run ``fn(*args)`` where messages are written (now when inline; else queued), in submission order."""
        t0 = time.perf_counter()
        if self._q is None:
            fn(*args)
        elif not self.closed:
            self._q.put((fn, args))
        self.caller_s += time.perf_counter() - t0

    def run_pending(self) -> None:
        """Deferred mode: write everything queued so far, here and now."""
        if self._q is None:
            return
        c0 = time.thread_time()
        with self._pending_lock:
            while True:
                try:
                    item = self._q.get_nowait()
                except queue.Empty:
                    break
                fn, args = item
                try:
                    fn(*args)
                except Exception as e:  # keep going: a bad message must not lose the rest of the recording
                    if self.error is None:
                        self.error = e
        self.writer_cpu_s += time.thread_time() - c0

    def flush(self) -> None:
        """Write every queued message now (deferred mode)."""
        self.run_pending()

    def metadata(self, name: str, obj: dict[str, Any]) -> None:
        """A metadata record ``name`` holding ``obj`` as JSON (under the key ``json``), after what is queued."""
        self.flush()
        with self._lock:
            if not self.closed:
                self._w.add_metadata(name, {"json": json.dumps(_plain(obj))})

    def close(self) -> None:
        if not self.closed:
            self.run_pending()
        t0 = time.perf_counter()
        with self._lock:
            if self.closed:
                return
            self.closed = True
            try:
                self._w.finish()
            finally:
                if self._file is not None:
                    self._file.close()
        self.caller_s += time.perf_counter() - t0
        if self.live is not None:
            self.live.close()


def _np_default(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON: {type(x).__name__}")


def _dumps(obj: Any) -> str:
    return json.dumps(obj, separators=(",", ":"), default=_np_default)


class _NullWriter:
    """Stands in for the MCAP writer when there is no file (a live view only)."""

    def __init__(self) -> None:
        self._n = 0

    def _next(self, *a: Any, **k: Any) -> int:
        self._n += 1
        return self._n

    register_schema = register_channel = _next

    def start(self, *a: Any, **k: Any) -> None: ...
    def add_message(self, *a: Any, **k: Any) -> None: ...
    def add_metadata(self, *a: Any, **k: Any) -> None: ...
    def finish(self) -> None: ...


def time_msg(ns: int) -> dict[str, int]:
    return {"sec": int(ns // 1_000_000_000), "nsec": int(ns % 1_000_000_000)}


def _ts(ns: int) -> str:
    return f'{{"sec":{ns // 1_000_000_000},"nsec":{ns % 1_000_000_000}}}'


def _b(x: bool) -> str:
    return "true" if x else "false"


def pose_json(ns: int, x: float, y: float, heading: float, frame: str = "world") -> str:
    """A foxglove.PoseInFrame of a planar pose, encoded (finite Python floats: repr is exact JSON)."""
    return (f'{{"timestamp":{_ts(ns)},"frame_id":"{frame}","pose":{{"position":{{"x":{x!r},"y":{y!r},'
            f'"z":0.0}},"orientation":{{"x":0.0,"y":0.0,"z":{math.sin(heading / 2.0)!r},'
            f'"w":{math.cos(heading / 2.0)!r}}}}}}}')  # fmt: skip


def pose_msg(ns: int, x: float, y: float, heading: float, frame: str = "world") -> dict[str, Any]:
    """:func:`pose_json` as a dict."""
    return json.loads(pose_json(ns, float(x), float(y), float(heading), frame))


# --- the scene ---------------------------------------------------------------------------------------------

COLORS: dict[str, tuple[float, float, float]] = {
    "active": (0.20, 0.45, 0.90),
    "goal": (0.15, 0.70, 0.25),
    "collision": (0.90, 0.15, 0.15),
    "lost": (0.50, 0.50, 0.50),
    "stuck": (0.95, 0.60, 0.10),
    "timeout": (0.60, 0.30, 0.80),
    "miss": (0.95, 0.85, 0.10),
    "link": (0.10, 0.10, 0.10),
    "neighbour": (0.55, 0.65, 0.80),
    "obstacle": (0.25, 0.25, 0.25),
}
"""Colours of the scene, by robot status (``active`` while moving, then its outcome)."""


@functools.lru_cache(maxsize=256)
def _color(name: str, a: float = 1.0) -> str:
    r, g, b = COLORS.get(name, COLORS["active"])
    return f'{{"r":{r},"g":{g},"b":{b},"a":{a}}}'


_Q0 = '{"x":0.0,"y":0.0,"z":0.0,"w":1.0}'


def _p3(x: float, y: float, z: float, yaw: float = 0.0) -> str:
    """A scene pose (0.1 mm, 1e-6: the scene is for the eye; exact values are on the pose and state topics)."""
    q = f'{{"x":0.0,"y":0.0,"z":{math.sin(yaw / 2.0):.6f},"w":{math.cos(yaw / 2.0):.6f}}}' if yaw else _Q0
    return f'{{"position":{{"x":{x:.4f},"y":{y:.4f},"z":{z}}},"orientation":{q}}}'


_ZERO = '{"sec":0,"nsec":0}'
# every primitive list of a SceneEntity is written, empty where unused (viewers need not fill defaults)
_NONE_OF_ROBOT = '"cubes":[],"lines":[],"triangles":[],"models":[],'
_NONE_OF_LINKS = '"arrows":[],"cubes":[],"spheres":[],"cylinders":[],"triangles":[],"texts":[],"models":[],'
_NONE_OF_OBSTACLES = '"arrows":[],"cubes":[],"spheres":[],"lines":[],"triangles":[],"texts":[],"models":[],'


@functools.lru_cache(maxsize=4096)
def _robot_static(rid: int, r: float, st: str) -> tuple[str, str, str, str]:
    """The parts of a robot's scene entity that change only with its radius and status."""
    d = 2 * r
    return (f'"metadata":[{{"key":"status","value":"{st}"}}],"cylinders":[{{"pose":',
            f',"size":{{"x":{d!r},"y":{d!r},"z":0.1}},"bottom_scale":1.0,"top_scale":1.0,"color":{_color(st, 0.8)}}}],'
            f'"arrows":[{{"pose":',
            f',"shaft_length":{0.7 * r!r},"shaft_diameter":0.08,"head_length":{0.3 * r + 0.05!r},'
            f'"head_diameter":0.16,"color":{_color("link")}}}],"spheres":[{{"pose":',
            f',"size":{{"x":0.2,"y":0.2,"z":0.2}},"color":{_color(st, 0.5)}}}],{_NONE_OF_ROBOT}'
            '"texts":[{"pose":')  # fmt: skip


def scene_json(
    ns: int,
    pos: list[list[float]],
    heading: list[float],
    goal: list[list[float]],
    radius: list[float],
    status: list[str],
    links: list[tuple[int, int]],
    obstacles: tuple[list[list[float]], list[float]] | None = None,
    ids: list[int] | None = None,
) -> str:
    """A foxglove.SceneUpdate, encoded: robots as disks with heading arrows and goal markers, links as lines.

    Rows of ``pos`` etc. (Python lists of finite floats) are robots; ``links`` are pairs of rows; ``ids`` label
    the rows (default: the row). Coordinates to 0.1 mm: the scene is for the eye (the pose and state topics
    are exact)."""
    ts = _ts(ns)
    ents = []
    head = f'{{"timestamp":{ts},"frame_id":"world","id":"'
    mid = f'","lifetime":{_ZERO},"frame_locked":false,'
    text_tail = f',"billboard":true,"font_size":14.0,"scale_invariant":true,"color":{_color("link")},"text":"'
    sin, cos = math.sin, math.cos
    for i in range(len(status)):
        rid = i if ids is None else ids[i]
        (x, y), h, (gx, gy) = pos[i], heading[i], goal[i]
        a, b, c, d = _robot_static(rid, radius[i], status[i])
        xy = f'{{"position":{{"x":{x:.4f},"y":{y:.4f},"z":'
        q = f'{{"x":0.0,"y":0.0,"z":{sin(h / 2.0):.6f},"w":{cos(h / 2.0):.6f}}}'
        ents.append(f'{head}robot/{rid}{mid}{a}{xy}0.05}},"orientation":{_Q0}}}{b}{xy}0.12}},"orientation":{q}}}{c}'
                    f'{_p3(gx, gy, 0.05)}{d}{xy}0.3}},"orientation":{_Q0}}}{text_tail}{rid}"}}]}}')  # fmt: skip
    pts = ",".join(
        f'{{"x":{pos[i][0]:.4f},"y":{pos[i][1]:.4f},"z":0.15}},{{"x":{pos[j][0]:.4f},"y":{pos[j][1]:.4f},"z":0.15}}'
        for i, j in links
    )
    ents.append(
        f'{head}links{mid}"metadata":[{{"key":"links","value":"{len(links)}"}}],{_NONE_OF_LINKS}"lines":[{{"type":2,'
        f'"pose":{{"position":{{"x":0.0,"y":0.0,"z":0.0}},"orientation":{_Q0}}},"thickness":0.04,'
        f'"scale_invariant":false,"points":[{pts}],"color":{_color("link", 0.7)},"colors":[],"indices":[]}}]}}'
    )  # fmt: skip
    if obstacles is not None and len(obstacles[1]):
        cyl = ",".join(
            f'{{"pose":{_p3(c[0], c[1], 0.25)},"size":{{"x":{2 * r!r},"y":{2 * r!r},"z":0.5}},"bottom_scale":1.0,'
            f'"top_scale":1.0,"color":{_color("obstacle", 0.9)}}}'
            for c, r in zip(obstacles[0], obstacles[1])
        )  # fmt: skip
        ents.append(f'{head}obstacles{mid}"metadata":[],{_NONE_OF_OBSTACLES}"cylinders":[{cyl}]}}')
    return f'{{"deletions":[],"entities":[{",".join(ents)}]}}'


def state_json(k: int, t: float, i: int, x: float, y: float, vx: float, vy: float, h: float, gx: float, gy: float,
               r: float, vp: float, active: bool, alive: bool, at_goal: bool, collided: bool) -> str:  # fmt: skip
    """A dmca.RobotState, encoded (finite Python floats)."""
    return (f'{{"tick":{k},"time":{t!r},"id":{i},"position":[{x!r},{y!r}],"velocity":[{vx!r},{vy!r}],'
            f'"heading":{h!r},"goal":[{gx!r},{gy!r}],"radius":{r!r},"v_pref":{vp!r},"active":{_b(active)},'
            f'"alive":{_b(alive)},"at_goal":{_b(at_goal)},"collided":{_b(collided)}}}')  # fmt: skip


# --- the world's recorder ----------------------------------------------------------------------------------

SAFETY_FIELDS = ("safety_override", "safety_fallback")
"""Boolean fields of a Cmd that, when true, also make an event (the safety layer's overrides)."""
LEVEL = {"goal": 2, "collision": 4, "lost": 4, "deadline_miss": 3, "safety_override": 2, "safety_fallback": 3,
         "out_of_touch": 3, "reconnect": 2, "watchdog_stop": 3}


def cmd_schema() -> dict[str, Any]:
    """dmca.Cmd: every field of :class:`~dmca.protocol.Cmd`, plus how the world received it."""
    from dmca.protocol import Cmd

    received = _obj({"late": _BOOL, "age_ms": {"type": ["number", "null"]}, "world_tick": _INT})
    return message_schema(Cmd, "dmca.Cmd", {"received": received})


def cmds_schema() -> dict[str, Any]:
    """dmca.Cmds: the commands the world received during one tick, in arrival order."""
    return _obj({"world_tick": _INT, "cmds": _ARR(cmd_schema())}, "dmca.Cmds", True)


def stats_schema() -> dict[str, Any]:
    from dmca.protocol import Stats

    return message_schema(Stats, "dmca.Stats")


def world_topics(n: int) -> list[str]:
    """Every topic a world recording of ``n`` robots has."""
    per = [f"/robot/{i}/{k}" for i in range(n) for k in ("pose", "stats")]
    return [*per, "/world/state", "/world/cmds", "/world/tick", "/world/events", "/scene"]


_FIELDS: dict[type, tuple[str, ...]] = {}


def _field_names(cls: type) -> tuple[str, ...]:
    names = _FIELDS.get(cls)
    if names is None:
        names = _FIELDS[cls] = tuple(f.name for f in dataclasses.fields(cls))
    return names


def event_json(ns: int, kind: str, robot: int, tick: int, message: str, step: int | None = None,
               name: str = "dmca.world") -> dict[str, Any]:  # fmt: skip
    """A world event: a foxglove.Log with the event's fields (``kind``, ``robot``, ``tick``, ``step``)."""
    d = {"timestamp": time_msg(ns), "level": LEVEL.get(kind, 2), "message": message, "name": name, "file": "",
         "line": 0, "kind": kind, "robot": int(robot), "tick": int(tick)}  # fmt: skip
    if step is not None:
        d["step"] = int(step)
    return d


class WorldRecorder:
    """What :class:`~dmca.sim_world.world_node.WorldNode` records (see the module docstring).

    The world's threads only copy what they hand over; encoding and writing happen when the world calls
    :meth:`run_pending` (``mode="deferred"``, the default: right after it sent a tick's senses, while its
    robots decide), in the order the world handed things over. Commands are buffered as they arrive and
    written as one ``/world/cmds`` message per tick, just before that tick's record."""

    def __init__(
        self,
        path: str | Path | None,
        scenario: Any,
        run_meta: dict[str, Any],
        dt: float,
        realtime: bool,
        live: LiveSink | None = None,
        mode: str = "deferred",
        chunk_size: int = 256 << 10,
    ) -> None:
        from dmca.sim_world.scenario_io import scenario_to_dict

        # chunks of 256 kB: a world killed mid-run loses at most the last few ticks of its recording
        self.log = McapLog(path, live=live, mode=mode, chunk_size=chunk_size)
        self.n = int(scenario.n_agents)
        self.dt = float(dt)
        self.realtime = bool(realtime)
        self._cmds_schema = cmds_schema()
        self._stats_schema = stats_schema()
        oc, orad = np.asarray(scenario.obstacle_centers), np.asarray(scenario.obstacle_radii)
        self._obstacles = (oc.reshape(-1, 2).tolist(), orad.reshape(-1).tolist())
        self._at_goal = np.zeros(self.n, dtype=bool)
        self._collided = np.zeros(self.n, dtype=bool)
        self._lost = np.zeros(self.n, dtype=bool)
        self._buf: list[tuple[Any, int, bool, float | None, int]] = []
        self._buf_lock = threading.Lock()
        self._last_stats: dict[int, dict[str, Any]] = {}
        self.log.metadata("run", {
            "recording_version": RECORDING_VERSION, "dt": self.dt, "clock": "wall" if realtime else "sim",
            "n_agents": self.n, "scenario": scenario_to_dict(scenario), **run_meta,
        })  # fmt: skip
        # declare every channel up front, so a recording of a short run still lists them all
        self._pose_topics = [f"/robot/{i}/pose" for i in range(self.n)]
        for i in range(self.n):
            self.log.channel(f"/robot/{i}/pose", POSE_IN_FRAME)
            self.log.channel(f"/robot/{i}/stats", self._stats_schema)
        self.log.channel("/world/state", FLEET_STATE)
        self.log.channel("/world/cmds", self._cmds_schema)
        self.log.channel("/world/tick", WORLD_TICK)
        self.log.channel("/world/events", LOG)
        self.log.channel("/scene", SCENE_UPDATE)

    def ns(self, tick: int) -> int:
        """The log time of ``tick``: simulation time (lockstep) or now (realtime)."""
        return time.time_ns() if self.realtime else int(round(tick * self.dt * 1e9))

    @property
    def cpu_s(self) -> float:
        """The recording's own cost so far, seconds (see :class:`McapLog`)."""
        return self.log.cpu_s

    def run_pending(self) -> None:
        """Write what was handed over so far (deferred mode; call when the world would wait anyway)."""
        self.log.run_pending()

    # -- inputs -------------------------------------------------------------------------------------------
    def cmd(self, cmd: Any, world_tick: int, late: bool, age_ms: float | None) -> None:
        """One command the world accepted (call in the order they were counted)."""
        t0 = time.perf_counter()
        item = (cmd, int(world_tick), bool(late), age_ms, time.time_ns() if self.realtime else 0)
        with self._buf_lock:
            self._buf.append(item)
        self.log.caller_s += time.perf_counter() - t0

    def _take_cmds(self) -> list[tuple[Any, int, bool, float | None, int]]:
        with self._buf_lock:
            buf, self._buf = self._buf, []
        return buf

    def _write_cmds(self, k: int, ns: int, buf: list[tuple[Any, int, bool, float | None, int]]) -> None:
        """``/world/cmds``: the commands received since the last tick record, in arrival order."""
        if not buf:
            return
        out = []
        for cmd, wt, late, age, _ in buf:
            d = {name: getattr(cmd, name) for name in _field_names(type(cmd))}
            d["received"] = {"late": late, "age_ms": age, "world_tick": wt}
            out.append(d)
        self.log.write("/world/cmds", self._cmds_schema, _dumps({"world_tick": k, "cmds": out}), ns)
        for d in out:
            for name in SAFETY_FIELDS:  # present once the Cmd carries them
                if d.get(name) is True:
                    i, t = d["id"], d["tick"]
                    ev = event_json(self.ns(t), name, i, t, f"robot {i}: {name.replace('_', ' ')} at tick {t}")
                    self.log.write("/world/events", LOG, _dumps(ev), ns)

    def stats(self, st: Any, world_tick: int) -> None:
        """A stats reply the world took; one equal to the robot's last recorded reply is not written again
        (the world polls them while it waits for its robots)."""
        d = fields_json(st)
        if self._last_stats.get(st.id) == d:
            return
        self._last_stats[st.id] = d
        self.log.log(f"/robot/{st.id}/stats", self._stats_schema, d, self.ns(world_tick))

    def event(self, kind: str, robot: int, tick: int, message: str, step: int | None = None) -> None:
        ns = self.ns(tick)
        self.log.log("/world/events", LOG, event_json(ns, kind, robot, tick, message, step), ns)

    def lost(self, robot: int, tick: int) -> None:
        self._lost[robot] = True
        self.event("lost", robot, tick, f"robot {robot} lost at tick {tick}")

    def _status(self) -> list[str]:
        return [
            "lost" if self._lost[i] else "collision" if self._collided[i] else "goal" if self._at_goal[i]
            else "active" for i in range(self.n)
        ]  # fmt: skip

    def _snapshot(self, engine: Any, alive: np.ndarray) -> tuple[Any, ...]:
        e, n = engine, self.n
        return (e.pos[0, :n].tolist(), e.vel[0, :n].tolist(), e.heading[0, :n].tolist(), e.goal[0, :n].tolist(),
                e.radius[0, :n].tolist(), e.v_pref[0, :n].tolist(), e.active_agents()[0, :n].tolist(),
                alive[:n].tolist(), self._at_goal.tolist(), self._collided.tolist())  # fmt: skip

    def _write_states(self, k: int, ns: int, snap: tuple[Any, ...]) -> None:
        pos, vel, hd, goal, rad, vp, active, alive, at_goal, collided = snap
        t = k * self.dt
        w = self.log.write
        rows = []
        for i in range(self.n):
            (x, y), (vx, vy), h, (gx, gy) = pos[i], vel[i], hd[i], goal[i]
            w(self._pose_topics[i], POSE_IN_FRAME, pose_json(ns, x, y, h), ns)
            rows.append(state_json(k, t, i, x, y, vx, vy, h, gx, gy, rad[i], vp[i], active[i], alive[i], at_goal[i],
                                   collided[i]))  # fmt: skip
        w("/world/state", FLEET_STATE, f'{{"tick":{k},"time":{t!r},"robots":[{",".join(rows)}]}}', ns)

    def _write_tick(self, k: int, ns: int, snap: tuple[Any, ...], deciding: list[int], misses: list[int],
                    links: list[tuple[int, int]], made: int, status: list[str], buf: list[Any]) -> None:  # fmt: skip
        self._write_cmds(k, ns, buf)
        self._write_states(k, ns, snap)
        lk = ",".join(f"[{i},{j}]" for i, j in links)
        self.log.write("/world/tick", WORLD_TICK,
                       f'{{"tick":{k},"time":{k * self.dt!r},"deciding":{deciding},"misses":{misses},'
                       f'"links_made":{made},"links":[{lk}]}}', ns)  # fmt: skip
        for i in misses:
            self.log.write("/world/events", LOG, _dumps(event_json(
                ns, "deadline_miss", i, k, f"robot {i} missed the deadline of tick {k}")), ns)  # fmt: skip
        pos, _, hd, goal, rad = snap[:5]
        self.log.write("/scene", SCENE_UPDATE, scene_json(ns, pos, hd, goal, rad, status, links, self._obstacles), ns)

    def tick(
        self,
        k: int,
        engine: Any,
        alive: np.ndarray,
        deciding: np.ndarray,
        miss: np.ndarray,
        links: list[tuple[int, int]],
        links_made: int,
    ) -> None:
        """Tick ``k``, before the world integrates it: the commands received since the last tick, every
        robot's state, the tick's links and misses, the scene."""
        t0 = time.perf_counter()
        snap = self._snapshot(engine, alive)
        args = (k, self.ns(k), snap, np.flatnonzero(deciding).tolist(), np.flatnonzero(miss).tolist(), list(links),
                int(links_made), self._status(), self._take_cmds())  # fmt: skip
        self.log.caller_s += time.perf_counter() - t0
        self.log.job(self._write_tick, *args)

    def stepped(self, k: int, engine: Any) -> None:
        """After tick ``k`` was integrated: goal and collision events."""
        t0 = time.perf_counter()
        at_goal, collided = engine.at_goal[0, : self.n], engine.collided[0, : self.n]
        new_goal, new_hit = at_goal & ~self._at_goal, collided & ~self._collided
        self._at_goal = at_goal.copy()
        self._collided = collided.copy()
        self.log.caller_s += time.perf_counter() - t0
        for i in np.flatnonzero(new_goal):
            s = int(engine.goal_step[0, i])
            self.event("goal", int(i), k, f"robot {i} reached its goal at step {s}", step=s)
        for i in np.flatnonzero(new_hit):
            s = int(engine.collision_step[0, i])
            self.event("collision", int(i), k, f"robot {i} collided at step {s}", step=s)

    def finish(self, engine: Any, alive: np.ndarray, outcomes: list[str], final: dict[str, Any]) -> None:
        """The last commands and the final state (tick T), a last scene coloured by outcome, the ``final``
        metadata; then close."""
        k = int(engine.t)
        ns = self.ns(k)
        snap = self._snapshot(engine, alive)
        self.log.job(self._write_cmds, k, ns, self._take_cmds())
        self.log.job(self._write_states, k, ns, snap)
        pos, _, hd, goal, rad = snap[:5]
        self.log.log("/scene", SCENE_UPDATE,
                     scene_json(ns, pos, hd, goal, rad, list(outcomes), [], self._obstacles), ns)  # fmt: skip
        self.log.flush()
        self.log.metadata("final", {**final, "recording_messages": self.log.messages,
                                    "recording_cpu_s": self.log.cpu_s})  # fmt: skip
        self.log.close()

    def close(self) -> None:
        """Close (what is buffered is written first)."""
        if not self.log.closed:
            self.log.job(self._write_cmds, -1, self.ns(0), self._take_cmds())
        self.log.close()


def record_episode(path: str | Path, rec: Any, meta: dict[str, Any], dt: float) -> None:
    """An in-process episode (:class:`~dmca.sim_world.engine.EpisodeRecord`, ``dmca eval --record``) as MCAP.

    The same topics as a world recording, less what only a distributed run has (commands, stats):
    ``/robot/i/pose`` and ``/world/state`` at ticks 0..T (velocity: the last step's displacement / dt),
    ``/world/tick`` (the links each robot made at each step), ``/world/events`` (goal, collision) and
    ``/scene``. Timestamps are simulation time."""
    from dmca.sim_world.scenario_io import scenario_to_dict

    s = rec.scenario
    n, T = int(s.n_agents), int(rec.steps)
    log = McapLog(path)
    log.metadata("run", {"recording_version": RECORDING_VERSION, "dt": dt, "clock": "sim", "n_agents": n,
                         "scenario": scenario_to_dict(s), "source": "in-process engine", **meta})  # fmt: skip
    P, H = rec.positions, rec.headings
    obstacles = (np.asarray(s.obstacle_centers).reshape(-1, 2).tolist(), np.asarray(s.obstacle_radii).tolist())
    for i in range(n):
        log.channel(f"/robot/{i}/pose", POSE_IN_FRAME)
    for ch, schema in (("/world/state", FLEET_STATE), ("/world/tick", WORLD_TICK), ("/world/events", LOG),
                       ("/scene", SCENE_UPDATE)):  # fmt: skip
        log.channel(ch, schema)
    goals = np.asarray(s.goals, dtype=float)
    radii = np.asarray(s.radii, dtype=float)
    gl, rl, vl = goals.tolist(), radii.tolist(), np.asarray(s.v_pref, dtype=float).tolist()
    for k in range(T + 1):
        ns = int(round(k * dt * 1e9))
        vel = ((P[k] - P[k - 1]) / dt if k > 0 else np.zeros((n, 2))).tolist()
        at_goal = (rec.goal_step >= 0) & (rec.goal_step <= k)
        collided = (rec.collision_step >= 0) & (rec.collision_step <= k)
        pk, hk = P[k].tolist(), H[k].tolist()
        rows = []
        for i in range(n):
            (x, y), h = pk[i], hk[i]
            log.log(f"/robot/{i}/pose", POSE_IN_FRAME, pose_json(ns, x, y, h), ns)
            rows.append(state_json(k, k * dt, i, x, y, vel[i][0], vel[i][1], h, gl[i][0], gl[i][1], rl[i], vl[i],
                                   bool(k < T and not at_goal[i] and not collided[i]), True, bool(at_goal[i]),
                                   bool(collided[i])))  # fmt: skip
        log.log("/world/state", FLEET_STATE, f'{{"tick":{k},"time":{k * dt!r},"robots":[{",".join(rows)}]}}', ns)
        pairs: list[tuple[int, int]] = []
        if k < T and rec.links is not None:
            for i in range(n):
                pairs += [(i, int(j)) for j in rec.links[k, i] if j >= 0]
        if k < T:
            deciding = [int(i) for i in range(n) if not at_goal[i] and not collided[i]]
            log.log("/world/tick", WORLD_TICK, {"tick": k, "time": k * dt, "deciding": deciding, "misses": [],
                                               "links_made": len(pairs), "links": [list(x) for x in pairs]}, ns)
        for i in range(n):
            for kind, step in (("goal", rec.goal_step[i]), ("collision", rec.collision_step[i])):
                if step == k and k > 0:
                    ev = {"timestamp": time_msg(ns), "level": LEVEL[kind], "message": f"robot {i} {kind} at step {k}",
                          "name": "dmca.engine", "file": "", "line": 0, "kind": kind, "robot": i, "tick": k - 1,
                          "step": int(step)}  # fmt: skip
                    log.log("/world/events", LOG, ev, ns)
        status = ["collision" if collided[i] else "goal" if at_goal[i] else "active" for i in range(n)]
        log.log("/scene", SCENE_UPDATE, scene_json(ns, P[k].tolist(), H[k].tolist(), goals.tolist(), radii.tolist(),
                                                   status, pairs, obstacles), ns)  # fmt: skip
    log.close()


# --- reading -----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Recording:
    """A recording read back: metadata, and per topic its decoded messages in write order."""

    path: Path
    metadata: dict[str, dict[str, Any]]
    topics: dict[str, list[dict[str, Any]]]
    schemas: dict[str, str]
    """topic -> schema name"""
    log_times: dict[str, list[int]]
    sequences: dict[str, list[int]]
    """topic -> the messages' sequence numbers (the order they were written across the whole file)"""
    truncated: bool = False
    """The file was cut short (its writer did not close it): what it holds up to the cut."""

    def merged(self, topics: list[str]) -> list[tuple[str, dict[str, Any]]]:
        """The messages of several topics as (topic, message), in the order they were written."""
        rows = [(q, t, m) for t in topics for q, m in zip(self.sequences.get(t, []), self.topics.get(t, []))]
        rows.sort(key=lambda x: x[0])
        return [(t, m) for _, t, m in rows]


def read_recording(path: str | Path, topics: list[str] | None = None) -> Recording:
    """Every JSON message of an MCAP file (optionally only ``topics``), in the order they were written.

    A file cut short (its writer was killed) is read record by record up to where it ends
    (``Recording.truncated``). Raises :class:`~dmca.errors.UserError` for a missing or unreadable file."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    from dmca.errors import UserError

    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: no such file")
    rows: dict[str, list[tuple[int, int, dict[str, Any]]]] = {}
    schemas: dict[str, str] = {}
    meta: dict[str, dict[str, Any]] = {}
    want = None if topics is None else set(topics)

    def add(topic: str, encoding: str, seq: int, log_time: int, data: bytes) -> None:
        if encoding == "json" and (want is None or topic in want):
            rows.setdefault(topic, []).append((seq, log_time, json.loads(data)))

    def add_meta(name: str, m: dict[str, str]) -> None:
        meta[name] = json.loads(m["json"]) if "json" in m else dict(m)

    truncated = False
    try:
        with open(p, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise McapError("no summary section")
            for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=False):
                schemas[channel.topic] = schema.name if schema is not None else ""
                add(channel.topic, channel.message_encoding, message.sequence, message.log_time, message.data)
            for m in reader.iter_metadata():
                add_meta(m.name, m.metadata)
            for ch in summary.channels.values():
                schemas.setdefault(ch.topic, summary.schemas[ch.schema_id].name if ch.schema_id else "")
    except (McapError, ValueError, KeyError, OSError, EOFError, AssertionError) as e:
        rows.clear()
        schemas.clear()
        meta.clear()
        truncated = True
        try:
            _read_stream(p, add, add_meta, schemas)
        except (McapError, ValueError, KeyError, OSError, EOFError, AssertionError):
            raise UserError(f"{p}: not a readable MCAP recording ({type(e).__name__}: {str(e)[:200]})") from None
    out: dict[str, list[dict[str, Any]]] = {}
    times: dict[str, list[int]] = {}
    seqs: dict[str, list[int]] = {}
    for topic, r in rows.items():
        r.sort(key=lambda x: x[0])
        out[topic] = [x[2] for x in r]
        times[topic] = [x[1] for x in r]
        seqs[topic] = [x[0] for x in r]
    return Recording(path=p, metadata=meta, topics=out, schemas=schemas, log_times=times, sequences=seqs,
                     truncated=truncated)  # fmt: skip


def _read_stream(p: Path, add: Any, add_meta: Any, schemas: dict[str, str]) -> None:
    """Record by record from the start, up to where a cut-short file ends (what is complete is kept)."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    with open(p, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise ValueError("no MCAP magic")
        f.seek(0)
        names: dict[int, str] = {}
        chans: dict[int, tuple[str, str]] = {}
        it = iter(StreamReader(f).records)
        while True:
            try:
                rec = next(it)
            except StopIteration:
                return
            except Exception:  # the cut: keep what came before
                return
            if isinstance(rec, Schema):
                names[rec.id] = rec.name
            elif isinstance(rec, Channel):
                chans[rec.id] = (rec.topic, rec.message_encoding)
                schemas[rec.topic] = names.get(rec.schema_id, "")
            elif isinstance(rec, Message) and rec.channel_id in chans:
                topic, enc = chans[rec.channel_id]
                add(topic, enc, rec.sequence, rec.log_time, rec.data)
            elif isinstance(rec, Metadata):
                add_meta(rec.name, rec.metadata)


__all__ = [
    "COLORS", "LOG", "POSE_IN_FRAME", "ROBOT_STATE", "SCENE_UPDATE", "WORLD_TICK", "LiveSink", "McapLog",
    "Recording", "WorldRecorder", "cmd_schema", "record_episode", "fields_json", "message_schema", "pose_msg",
    "read_recording", "scene_json", "state_json", "pose_json", "stats_schema", "time_msg", "world_topics",
]  # fmt: skip
