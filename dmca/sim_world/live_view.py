"""A live view of a run (``dmca world --view``, ``dmca launch --view``): the Foxglove SDK's WebSocket server.

Every message the recorder writes to ``run.mcap`` (:class:`~dmca.sim_world.recording.McapLog`) goes, as the
same JSON bytes on the same topic with the same schema, to a Foxglove WebSocket server; open Foxglove (app or
desktop), "Open connection", ``ws://HOST:PORT`` (default ``ws://127.0.0.1:8765``), and add a 3D panel on
``/scene`` (robots as disks with heading arrows and goal markers, links as lines, colours by outcome) and a
Log panel on ``/world/events``. The recording opens in the same panels afterwards.

Why Foxglove rather than Rerun: the live stream and the file are one data model (the same topics, schemas
and bytes), so what a user sees live is exactly what the recording replays, next to their own robots'
rosbag2/MCAP files; the SDK is one native wheel with no viewer inside (Rerun's wheel ships a viewer and wants
its own data model beside the MCAP one). The SDK is the optional extra ``view``
(``pip install 'dmca[view]'``); nothing of it is imported unless ``--view`` is given.
"""

from __future__ import annotations

import json
import threading
from typing import Any

from dmca.errors import UserError

DEFAULT_PORT = 8765


class FoxgloveLive:
    """A :class:`~dmca.sim_world.recording.LiveSink` serving the run on a Foxglove WebSocket server."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, name: str = "dmca") -> None:
        try:
            import foxglove
        except ImportError:
            raise UserError("--view needs the Foxglove SDK: pip install 'dmca[view]'") from None
        if not 0 <= int(port) <= 65535:
            raise UserError(f"--view-port must be in [0, 65535], got {port}")
        self._fox = foxglove
        self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=int(port), context=self._ctx)
        except Exception as e:  # address in use, bad host
            raise UserError(f"cannot start the live view on {host}:{port}: {str(e).splitlines()[0][:200]}") from None
        self.host = host
        self.port = int(self.server.port)
        self._channels: dict[str, Any] = {}
        self._lock = threading.Lock()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def add_channel(self, topic: str, schema_name: str, schema: dict[str, Any]) -> None:
        with self._lock:
            if topic in self._channels:
                return
            s = self._fox.Schema(name=schema_name, encoding="jsonschema", data=json.dumps(schema).encode())
            self._channels[topic] = self._fox.Channel(topic, schema=s, message_encoding="json", context=self._ctx)

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        ch = self._channels.get(topic)
        if ch is not None:
            ch.log(data, log_time=int(log_time_ns))

    def close(self) -> None:
        with self._lock:
            for ch in self._channels.values():
                try:
                    ch.close()
                except Exception:
                    pass
            self._channels.clear()
        try:
            self.server.stop()
        except Exception:
            pass


__all__ = ["DEFAULT_PORT", "FoxgloveLive"]
