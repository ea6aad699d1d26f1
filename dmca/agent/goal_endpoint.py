"""The goal endpoint: robot ``<id>`` serves ``agent/<id>/intent`` (DESIGN §7).

A query carries an :class:`~dmca.protocol.IntentQuery` (``tick``, ``asker``); the reply is an
:class:`~dmca.protocol.IntentReply` with the robot's goal, preferred speed and its heading *at the tick asked
for*. The heading of a tick is known once that tick's ``sense`` arrived; a query for a tick not sensed yet is
parked and answered as soon as it is (or refused after ``wait_s``). That is what makes a lockstep run
deterministic: every robot answers with the state the in-process engine's lookup would use.

Threading: queries arrive on Zenoh's queryable callback thread, ticks on the sense callback thread; replies
are sent from whichever thread makes them possible (Zenoh allows replying to a query after its callback
returned, then ``query.drop()`` finalises it). Delayed replies (a test/debug option) and the expiry of parked
queries run on one small timer thread. The callbacks do little work under the GIL, so a busy main thread
(policy inference in onnxruntime/numpy) does not starve them.

Counters: ``served`` (replies sent; counted before the reply goes out, so a snapshot is never behind what a
peer received), ``served_bytes``, ``refused`` (bad payloads, ticks no longer kept, no mission, waits that
expired: answered with ``reply_err`` so the asker fails fast).
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections import OrderedDict
from typing import Any

import zenoh

from dmca.protocol import DropCounter, IntentQuery, IntentReply, Mission, decode_intent_query, encode
from dmca.protocol.keys import FleetKeys
from dmca.protocol.messages import MSGPACK_ENCODING

log = logging.getLogger("dmca.agent.endpoint")

HISTORY_TICKS = 64
"""Headings of this many recent ticks are kept to answer late queries."""


class GoalEndpoint:
    """Serves one robot's ``intent`` queryable. Call :meth:`set_mission` and :meth:`update` as they come."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: FleetKeys,
        agent_id: int,
        *,
        wait_s: float = 0.05,
        reply_delay_s: float = 0.0,
        drops: DropCounter | None = None,
        history: int = HISTORY_TICKS,
    ) -> None:
        self.id = int(agent_id)
        self.key = keys.intent(self.id)
        self.wait_s = float(wait_s)
        self.reply_delay_s = float(reply_delay_s)
        self.drops = drops if drops is not None else DropCounter(node=f"agent {agent_id} endpoint")
        self.history = int(history)
        self.served = 0
        self.served_bytes = 0
        self.refused = 0
        self._encoding = zenoh.Encoding(MSGPACK_ENCODING)
        self._lock = threading.Lock()
        self._mission: Mission | None = None
        self._headings: OrderedDict[int, float] = OrderedDict()
        self._latest = -1
        self._pending: list[tuple[float, int, IntentQuery, Any]] = []  # (deadline, seq, request, query)
        self._timers: list[tuple[float, int, Any, bytes | None]] = []  # (due, seq, query, reply or None=err)
        self._seq = itertools.count()
        self._wake = threading.Condition(self._lock)
        self._closed = False
        self._thread = threading.Thread(target=self._timer_loop, name=f"endpoint-{agent_id}", daemon=True)
        self._thread.start()
        self._queryable = session.declare_queryable(self.key, self._on_query)

    # -- state updates -----------------------------------------------------------------------------------
    def set_mission(self, mission: Mission) -> None:
        with self._lock:
            self._mission = mission
        self._flush()

    def new_episode(self, mission: Mission) -> None:
        """A new run: forget the last run's headings, and refuse the queries parked for its ticks."""
        with self._lock:
            self._mission = mission
            self._headings.clear()
            self._latest = -1
            parked, self._pending = self._pending, []
        for item in parked:
            self._refuse(item[3], b"new episode")

    @property
    def has_mission(self) -> bool:
        return self._mission is not None

    def update(self, tick: int, heading: float) -> None:
        """The robot's heading at ``tick`` (from that tick's sense)."""
        with self._lock:
            self._headings[int(tick)] = float(heading)
            self._headings.move_to_end(int(tick))
            while len(self._headings) > self.history:
                self._headings.popitem(last=False)
            self._latest = max(self._latest, int(tick))
        self._flush()

    # -- serving -----------------------------------------------------------------------------------------
    def _on_query(self, query: Any) -> None:
        try:
            payload = query.payload
            req = None
            if payload is None:
                self.drops.drop("intent_query", "query without payload")
            else:
                req = self.drops.decode("intent_query", decode_intent_query, payload)
            if req is None:
                self._refuse(query, b"bad intent query")
                return
            with self._lock:
                data = self._answer(req)
                if data is None and self._can_wait(req):
                    heapq.heappush(
                        self._pending, (time.monotonic() + self.wait_s, next(self._seq), req, query)
                    )
                    self._wake.notify()
                    return
            if data is None:
                self._refuse(query, b"tick not available")
            else:
                self._send(query, data)
        except Exception as e:  # never let a callback raise: the asker would just see nothing
            log.warning("intent query handling failed: %s", e)

    def _answer(self, req: IntentQuery) -> bytes | None:
        """The encoded reply for ``req`` if its tick is known (lock held)."""
        m = self._mission
        heading = self._headings.get(req.tick)
        if m is None or heading is None:
            return None
        return encode(IntentReply(id=self.id, tick=req.tick, goal=m.goal, v_pref=m.v_pref, heading=heading))

    def _can_wait(self, req: IntentQuery) -> bool:
        """A query for a tick not sensed yet (or before the mission) may wait for it (lock held)."""
        return self._mission is None or req.tick > self._latest

    def _flush(self) -> None:
        """Answer parked queries whose tick became known."""
        ready: list[tuple[Any, bytes]] = []
        with self._lock:
            if not self._pending:
                return
            keep = []
            for item in self._pending:
                data = self._answer(item[2])
                if data is not None:
                    ready.append((item[3], data))
                elif self._can_wait(item[2]):
                    keep.append(item)
                else:  # its tick went by without being sensed
                    ready.append((item[3], b""))
            heapq.heapify(keep)
            self._pending = keep
        for query, data in ready:
            if data:
                self._send(query, data)
            else:
                self._refuse(query, b"tick not available")

    def _send(self, query: Any, data: bytes) -> None:
        if self.reply_delay_s > 0.0:
            with self._lock:
                heapq.heappush(
                    self._timers, (time.monotonic() + self.reply_delay_s, next(self._seq), query, data)
                )
                self._wake.notify()
            return
        self._reply_now(query, data)

    def _reply_now(self, query: Any, data: bytes) -> None:
        with self._lock:
            self.served += 1
            self.served_bytes += len(data)
        try:
            query.reply(self.key, data, encoding=self._encoding)
        except Exception as e:  # the asker may be gone
            log.debug("reply failed: %s", e)
        finally:
            _drop(query)

    def _refuse(self, query: Any, reason: bytes) -> None:
        with self._lock:
            self.refused += 1
        try:
            query.reply_err(reason)
        except Exception as e:
            log.debug("reply_err failed: %s", e)
        finally:
            _drop(query)

    def _timer_loop(self) -> None:
        while True:
            due_replies: list[tuple[Any, bytes]] = []
            expired: list[Any] = []
            with self._lock:
                if self._closed:
                    return
                now = time.monotonic()
                while self._timers and self._timers[0][0] <= now:
                    _, _, q, data = heapq.heappop(self._timers)
                    due_replies.append((q, data))
                while self._pending and self._pending[0][0] <= now:
                    expired.append(heapq.heappop(self._pending)[3])
                nxt = min([t[0] for t in self._timers[:1]] + [p[0] for p in self._pending[:1]], default=None)
                if not due_replies and not expired:
                    self._wake.wait(None if nxt is None else max(nxt - now, 0.0))
                    continue
            for q, data in due_replies:
                self._reply_now(q, data)
            for q in expired:
                self._refuse(q, b"tick not sensed in time")

    def close(self) -> None:
        """Refuse what is parked and stop the timer thread (call before closing the session)."""
        with self._lock:
            self._closed = True
            pending = [p[3] for p in self._pending] + [t[2] for t in self._timers]
            self._pending, self._timers = [], []
            self._wake.notify_all()
        for q in pending:
            _drop(q)
        self._thread.join(timeout=1.0)
        try:
            self._queryable.undeclare()
        except Exception:
            pass


def _drop(query: Any) -> None:
    try:
        query.drop()
    except Exception:
        pass


__all__ = ["GoalEndpoint", "HISTORY_TICKS"]
