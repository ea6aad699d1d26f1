"""Communication accounting of a distributed run (DESIGN §7).

The world sums every agent's per-decision telemetry (the :class:`~dmca.protocol.Cmd` counters), cross-checks
it against what the goal endpoints say they served, and computes what broadcasting would have cost, from the
true positions, every tick: to every other agent, and to the agents within 3, 5, 6 and 8 m (paper Table 4).

Counting conventions (application payload bytes; Zenoh adds its own framing, ~18 B per query and ~79 B
per reply on the wire, see ``notes/zenoh.md``):

* a *query* is one ``get`` on a peer's ``intent``; it is *answered* when a valid reply for the tick asked
  for arrived within the query timeout, else *failed* (no reply, late reply, bad reply). So, per agent and in
  total, ``queries_sent == replies_received + queries_failed``.
* ``queries_served`` is what the endpoints replied. A reply that arrived was served first, so in total
  ``queries_served >= replies_received``; the difference are replies that came too late (or were lost).
* a *link* is an answered query (the neighbour's hidden state reached the policy). In broadcast mode a link is
  a neighbour whose broadcast of this tick was used; broadcasts are counted as ``bcast_sent`` and
  ``bcast_received`` (delivered), not as queries.
* broadcast baselines: every tick, each deciding robot (active, alive) would receive one broadcast from every
  other robot (``all``) or from those whose centre is within D metres (``within_Dm``); its bytes are the size
  of that robot's encoded :class:`~dmca.protocol.Bcast` at that tick.

The served counts come from every agent's :class:`~dmca.protocol.Stats` (``dmca/<fleet>/agent/<id>/stats``, a
queryable served by every agent; ``AgentStats``, ``encode_stats``, ``decode_stats`` and ``stats_key`` are kept
here as aliases of the protocol's names).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from dmca.protocol import Bcast, Cmd, Stats, decode_stats, encode, keys

BROADCAST_RADII: tuple[float, ...] = (3.0, 5.0, 6.0, 8.0)
"""Broadcast baselines within these centre distances, metres (paper Table 4)."""

# The stats message now lives in dmca.protocol (Stats, key agent/<id>/stats); the old names stay importable.
AgentStats = Stats
stats_key = keys.stats_key
all_stats = keys.all_stats


def encode_stats(stats: Stats) -> bytes:
    """msgpack bytes of a :class:`~dmca.protocol.Stats` (same as :func:`dmca.protocol.encode`)."""
    return encode(stats)


# --- accounting ------------------------------------------------------------------------------------------


def radius_label(d: float) -> str:
    return f"within_{d:g}m"


def percentile(values: list[float] | np.ndarray, q: float) -> float | None:
    a = np.asarray(values, dtype=np.float64)
    return float(np.percentile(a, q)) if a.size else None


def latency_summary(values: list[float]) -> dict[str, float | None]:
    """p50 / p99 / mean / max / count of a list of milliseconds (None when empty)."""
    return {
        "p50": percentile(values, 50),
        "p99": percentile(values, 99),
        "mean": float(np.mean(values)) if values else None,
        "max": float(np.max(values)) if values else None,
        "n": len(values),
    }


TELEMETRY = ("queries_sent", "replies_received", "queries_failed", "bytes_sent", "bytes_received")


class Accounting:
    """Per-agent sums of cmd telemetry, broadcast baselines and per-tick link counts for N robots."""

    def __init__(self, n_agents: int, radii: tuple[float, ...] = BROADCAST_RADII) -> None:
        self.n = int(n_agents)
        self.radii = tuple(float(r) for r in radii)
        z = lambda: np.zeros(self.n, dtype=np.int64)  # noqa: E731
        self.tele: dict[str, np.ndarray] = {name: z() for name in TELEMETRY}
        self.links = z()
        self.decisions = z()
        self.safety_overrides = z()
        self.safety_fallbacks = z()
        self.deadline_misses = z()
        self.bcast_msgs_all = z()
        self.bcast_bytes_all = z()
        self.bcast_msgs_within = {r: z() for r in self.radii}
        self.bcast_bytes_within = {r: z() for r in self.radii}
        self.decision_ms: list[float] = []
        self.compute_ms: list[float] = []
        self.links_per_tick: list[int] = []
        self.stats: dict[int, Stats] = {}
        self._seen: set[tuple[int, int]] = set()

    # -- inputs ------------------------------------------------------------------------------------------
    def add_cmd(self, cmd: Cmd) -> bool:
        """Count one decision's telemetry (once per (id, tick)); False if it was already counted."""
        key = (cmd.id, cmd.tick)
        if key in self._seen or not 0 <= cmd.id < self.n:
            return False
        self._seen.add(key)
        i = cmd.id
        for name in TELEMETRY:
            self.tele[name][i] += getattr(cmd, name)
        self.links[i] += len(cmd.links)
        self.decisions[i] += 1
        self.safety_overrides[i] += int(cmd.safety_override)
        self.safety_fallbacks[i] += int(cmd.safety_fallback)
        self.decision_ms.append(cmd.decision_ms)
        self.compute_ms.append(cmd.compute_ms)
        return True

    def add_tick(
        self,
        tick: int,
        pos: np.ndarray,
        goal: np.ndarray,
        v_pref: np.ndarray,
        heading: np.ndarray,
        deciding: np.ndarray,
        links_made: int,
    ) -> None:
        """Broadcast baselines for one tick: (N, 2) positions etc. of all robots, (N,) bool deciding."""
        n = self.n
        self.links_per_tick.append(int(links_made))
        if n < 2 or not deciding.any():
            return
        size = np.array(
            [
                len(
                    encode(
                        Bcast(
                            id=j,
                            tick=int(tick),
                            goal=goal[j],
                            v_pref=float(v_pref[j]),
                            heading=float(heading[j]),
                        )
                    )
                )
                for j in range(n)
            ],
            dtype=np.int64,
        )
        d = np.hypot(*(pos[:, None, :] - pos[None, :, :]).transpose(2, 0, 1))
        other = ~np.eye(n, dtype=bool)
        rows = np.flatnonzero(deciding)
        self.bcast_msgs_all[rows] += n - 1
        self.bcast_bytes_all[rows] += (other[rows] * size[None, :]).sum(axis=1)
        for r in self.radii:
            near = other[rows] & (d[rows] <= r)
            self.bcast_msgs_within[r][rows] += near.sum(axis=1)
            self.bcast_bytes_within[r][rows] += (near * size[None, :]).sum(axis=1)

    def set_stats(self, stats: Stats) -> None:
        if 0 <= stats.id < self.n:
            self.stats[stats.id] = stats

    # -- outputs -----------------------------------------------------------------------------------------
    def served(self) -> np.ndarray:
        return np.array(
            [self.stats[i].served if i in self.stats else 0 for i in range(self.n)], dtype=np.int64
        )

    def _stat(self, name: str) -> np.ndarray:
        return np.array(
            [getattr(self.stats[i], name) if i in self.stats else 0 for i in range(self.n)], dtype=np.int64
        )

    def messages(self) -> dict[str, int]:
        t = {name: int(v.sum()) for name, v in self.tele.items()}
        return {
            "queries_sent": t["queries_sent"],
            "replies_received": t["replies_received"],
            "queries_failed": t["queries_failed"],
            "queries_served": int(self.served().sum()),
            "bytes_sent": t["bytes_sent"],
            "bytes_received": t["bytes_received"],
            "links": int(self.links.sum()),
            "bcast_sent": int(self._stat("bcast_sent").sum()),
            "bcast_received": int(self._stat("bcast_received").sum()),
            "served_bytes": int(self._stat("served_bytes").sum()),
            "refused": int(self._stat("refused").sum()),
        }

    def broadcast(self) -> dict[str, dict[str, int]]:
        out = {"all": {"messages": int(self.bcast_msgs_all.sum()), "bytes": int(self.bcast_bytes_all.sum())}}
        for r in self.radii:
            out[radius_label(r)] = {
                "messages": int(self.bcast_msgs_within[r].sum()),
                "bytes": int(self.bcast_bytes_within[r].sum()),
            }
        return out

    def cross_check(self, lost: set[int] | None = None) -> dict[str, Any]:
        """The invariants of the counting conventions, in total and per agent."""
        lost = lost or set()
        sent, rec, fail = (self.tele[k] for k in ("queries_sent", "replies_received", "queries_failed"))
        served = self.served()
        bad_balance = [int(i) for i in np.flatnonzero(sent != rec + fail)]
        missing_stats = [i for i in range(self.n) if i not in self.stats]
        total_served, total_rec = int(served.sum()), int(rec.sum())
        return {
            "sent_equals_received_plus_failed": not bad_balance,
            "agents_unbalanced": bad_balance,
            "served_ge_received": total_served >= total_rec or bool(lost),
            "late_or_lost_replies": total_served - total_rec,
            "agents_without_stats": missing_stats,
            "note": "served counts of lost agents are their last report" if lost else "",
        }

    def safety_summary(self) -> dict[str, float | int]:
        """Safety-layer overrides and ORCA fallbacks of the whole run: totals and per 1000 decisions."""
        dec = int(self.decisions.sum())
        ov, fb = int(self.safety_overrides.sum()), int(self.safety_fallbacks.sum())
        return {
            "decisions": dec,
            "overrides": ov,
            "fallbacks": fb,
            "overrides_per_1000": 1000.0 * ov / dec if dec else 0.0,
            "fallbacks_per_1000": 1000.0 * fb / dec if dec else 0.0,
        }

    def decision_summary(self) -> dict[str, float | None]:
        return latency_summary(self.decision_ms)

    def compute_summary(self) -> dict[str, float | None]:
        return {"p50": percentile(self.compute_ms, 50), "p99": percentile(self.compute_ms, 99)}

    def per_agent(self) -> list[dict[str, Any]]:
        served = self.served()
        rows = []
        for i in range(self.n):
            row: dict[str, Any] = {"id": i, "decisions": int(self.decisions[i]), "links": int(self.links[i])}
            for name in TELEMETRY:
                row[name] = int(self.tele[name][i])
            row["queries_served"] = int(served[i])
            st = self.stats.get(i)
            row["bcast_sent"] = st.bcast_sent if st else 0
            row["bcast_received"] = st.bcast_received if st else 0
            row["deadline_misses"] = int(self.deadline_misses[i])
            row["safety_overrides"] = int(self.safety_overrides[i])
            row["safety_fallbacks"] = int(self.safety_fallbacks[i])
            d = int(self.decisions[i])
            row["safety_overrides_per_1000"] = 1000.0 * int(self.safety_overrides[i]) / d if d else 0.0
            b = {"all": {"messages": int(self.bcast_msgs_all[i]), "bytes": int(self.bcast_bytes_all[i])}}
            for r in self.radii:
                b[radius_label(r)] = {
                    "messages": int(self.bcast_msgs_within[r][i]),
                    "bytes": int(self.bcast_bytes_within[r][i]),
                }
            row["broadcast"] = b
            rows.append(row)
        return rows


def finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


__all__ = [
    "AgentStats",
    "Accounting",
    "BROADCAST_RADII",
    "TELEMETRY",
    "all_stats",
    "decode_stats",
    "encode_stats",
    "finite_or_none",
    "percentile",
    "radius_label",
    "stats_key",
]
