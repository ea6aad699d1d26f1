"""``dmca agent --record FILE``: a robot records its own decisions as MCAP (the world's format, one robot).

Topics (robot ``i``): ``/robot/i/pose`` (foxglove.PoseInFrame, its own pose when it decided),
``/robot/i/sense`` (dmca.Sense: everything it sensed, all fields of :class:`~dmca.protocol.Sense`),
``/robot/i/cmd`` (dmca.Cmd: the command it sent, all fields of :class:`~dmca.protocol.Cmd`),
``/robot/i/mission`` (dmca.Mission, when it changes) and ``/robot/i/scene`` (foxglove.SceneUpdate: itself,
its sensed neighbours and its links, for a 3D panel). Log time: the sense message's time, i.e. simulation
time under ``--sensing world`` and wall time under ``--sensing peers``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from dmca.errors import UserError


def _fields(msg: Any) -> dict[str, Any]:
    from dmca.sim_world.recording import _plain, fields_json

    if dataclasses.is_dataclass(msg):
        return fields_json(msg)
    return {k: _plain(v) for k, v in vars(msg).items() if not k.startswith("_")}


class AgentRecorder:
    """Writes one robot's decisions to an MCAP file."""

    def __init__(self, path: str | Path, robot_id: int, meta: dict[str, Any]) -> None:
        from dmca.protocol import Cmd, Mission, Sense
        from dmca.sim_world.recording import POSE_IN_FRAME, SCENE_UPDATE, McapLog, message_schema

        self.id = int(robot_id)
        try:
            self.log = McapLog(path, library="dmca-agent")
        except OSError as e:
            raise UserError(f"cannot write the recording {path}: {e.strerror or e}") from None
        self.log.metadata("agent", {"id": self.id, **meta})
        p = f"/robot/{self.id}"
        self.topics = {k: f"{p}/{k}" for k in ("pose", "sense", "cmd", "mission", "scene")}
        self.schemas = {
            "pose": POSE_IN_FRAME, "scene": SCENE_UPDATE, "sense": message_schema(Sense, "dmca.Sense"),
            "cmd": message_schema(Cmd, "dmca.Cmd"), "mission": message_schema(Mission, "dmca.Mission"),
        }  # fmt: skip
        for k, t in self.topics.items():
            self.log.channel(t, self.schemas[k])
        self._mission: Any = None
        self.decisions = 0

    def _put(self, kind: str, obj: dict[str, Any], ns: int) -> None:
        self.log.log(self.topics[kind], self.schemas[kind], obj, ns)

    def decision(self, s: Any, cmd: Any, mission: Any) -> None:
        """One decision: the sense it was made on, the command sent, the mission it pursued."""
        from dmca.sim_world.recording import pose_json, scene_json

        ns = int(round(float(s.time) * 1e9))
        if mission is not None and mission is not self._mission:
            self._mission = mission
            self._put("mission", _fields(mission), ns)
        x, y = float(s.pos[0]), float(s.pos[1])
        self._put("pose", pose_json(ns, x, y, float(s.heading)), ns)
        self._put("sense", _fields(s), ns)
        self._put("cmd", _fields(cmd), ns)
        n_id = [int(j) for j in np.asarray(s.n_id).reshape(-1)]
        kinds = list(s.n_kind)
        agents = [k for k, kind in enumerate(kinds) if kind == "agent"]
        pos = np.vstack([np.asarray(s.pos, dtype=float).reshape(1, 2),
                         np.asarray(s.n_pos, dtype=float).reshape(-1, 2)[agents]])  # fmt: skip
        hd = np.concatenate([[float(s.heading)], np.asarray(s.n_heading, dtype=float).reshape(-1)[agents]])
        rad = np.concatenate([[float(s.radius)], np.asarray(s.n_radius, dtype=float).reshape(-1)[agents]])
        goal = np.repeat(np.asarray(mission.goal if mission is not None else s.pos, dtype=float).reshape(1, 2),
                         len(pos), axis=0)  # fmt: skip
        goal[1:] = pos[1:]  # neighbours' goals are not known to a robot (unless it asked): markers on them
        slot = {n_id[k]: r + 1 for r, k in enumerate(agents)}
        links = [(0, slot[j]) for j in cmd.links if j in slot]
        obstacles = [k for k, kind in enumerate(kinds) if kind != "agent"]
        obs = (np.asarray(s.n_pos, dtype=float).reshape(-1, 2)[obstacles].tolist(),
               np.asarray(s.n_radius, dtype=float).reshape(-1)[obstacles].tolist())  # fmt: skip
        status = ["active"] + ["neighbour"] * len(agents)
        ids = [self.id] + [n_id[k] for k in agents]
        scene = scene_json(ns, pos.tolist(), hd.tolist(), goal.tolist(), rad.tolist(), status, links, obs, ids=ids)
        self._put("scene", scene, ns)
        self.decisions += 1

    def close(self) -> None:
        self.log.metadata("final", {"decisions": self.decisions, "recording_cpu_s": self.log.cpu_s})
        self.log.close()


__all__ = ["AgentRecorder"]
