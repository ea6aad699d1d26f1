"""Episode metrics (DESIGN §6): per agent outcome, time to goal, path length, links; per trial and
aggregated over trials.

Per agent, exactly one outcome:

* ``goal``: reached its goal (``goal_step >= 0``) without colliding first;
* ``collision``: collided (``collision_step >= 0``) with an agent or an obstacle;
* ``stuck``: neither, and it stayed within ``STUCK_DISTANCE`` (0.1 m) of its final position throughout the
  last ``STUCK_STEPS`` (50 steps = 5 s) of the episode (a deadlock; oscillating in place counts as stuck,
  a slow agent that is still making its way is not);
* ``timeout``: neither, and still moving when the episode hit its step limit.

So ``success_rate + collision_rate + stuck_rate + timeout_rate == 1`` for every trial and on aggregate.

Time to goal (the paper's Tables 2/3 metric): a trial's time to goal is its makespan, the step at which
its last agent arrived, defined only when every agent arrived; the aggregate is the mean over the trials in
which every agent arrived, None ("NR" in tables) when there were none. Other aggregates:

* ``makespan``: mean over all trials of the episode length in steps (the step at which the last agent
  stopped, or the step limit when some agent never did);
* ``agent_time_to_goal``: mean over every agent that arrived (all trials) of its own arrival step;
* ``path_length``: mean over agents of the distance travelled, metres;
* ``links_per_agent``: mean over agents of the links made over the episode (0 for silent policies);
  ``broadcast_links_per_agent``: what broadcasting to every other agent would have cost, i.e. the steps
  the agent was active times (N - 1) (the paper's estimate for Table 4); ``links_vs_broadcast`` the ratio.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from dmca.sim_world.engine import EpisodeRecord

GOAL, COLLISION, STUCK, TIMEOUT = "goal", "collision", "stuck", "timeout"
OUTCOMES = (GOAL, COLLISION, STUCK, TIMEOUT)
STUCK_STEPS = 50
"""The stuck window: the last 5 s (50 steps of 0.1 s) of the episode."""
STUCK_DISTANCE = 0.1
"""An agent that stays within this many metres of its final position over the window is stuck."""


def agent_outcomes(rec: EpisodeRecord, stuck_steps: int = STUCK_STEPS,
                   stuck_distance: float = STUCK_DISTANCE) -> np.ndarray:
    """(N,) outcome strings (see module docstring)."""
    n = rec.n_agents
    out = np.full(n, TIMEOUT, dtype=object)
    collided = rec.collision_step >= 0
    arrived = (rec.goal_step >= 0) & ~collided
    rest = ~collided & ~arrived
    if rest.any():
        P = rec.positions
        w = min(int(stuck_steps), P.shape[0] - 1)
        window = P[P.shape[0] - 1 - w:]
        spread = np.hypot(*(window - P[-1][None]).transpose(2, 0, 1)).max(axis=0)
        out[rest & (spread < stuck_distance)] = STUCK
    out[collided] = COLLISION
    out[arrived] = GOAL
    return out


def path_lengths(rec: EpisodeRecord) -> np.ndarray:
    """(N,) distance travelled by each agent, metres."""
    d = np.diff(rec.positions, axis=0)
    return np.hypot(d[..., 0], d[..., 1]).sum(axis=0) if d.shape[0] else np.zeros(rec.n_agents)


def active_steps(rec: EpisodeRecord) -> np.ndarray:
    """(N,) steps each agent spent deciding: up to its arrival or collision, else the whole episode."""
    end = np.where(rec.goal_step >= 0, rec.goal_step, rec.steps)
    return np.where(rec.collision_step >= 0, np.minimum(end, rec.collision_step), end)


@dataclass
class TrialMetrics:
    """One episode."""

    n_agents: int
    outcomes: np.ndarray
    """(N,) outcome strings."""
    success_rate: float
    collision_rate: float
    stuck_rate: float
    timeout_rate: float
    time_to_goal: float | None
    """Makespan when every agent arrived, else None."""
    steps: int
    """Episode length in steps."""
    agent_time_to_goal: np.ndarray
    """(N,) arrival step, NaN for agents that did not arrive."""
    path_length: np.ndarray
    """(N,) metres travelled."""
    links: np.ndarray
    """(N,) links made."""
    broadcast_links: np.ndarray
    """(N,) links a broadcast to all other agents would have made (active steps x (N - 1))."""
    decisions: np.ndarray | None = None
    """(N,) decisions taken (None for records that do not count them)."""
    overrides: np.ndarray | None = None
    """(N,) decisions the safety layer overrode; None when no layer ran."""
    fallbacks: np.ndarray | None = None
    """(N,) overrides that fell back to ORCA; None when no layer ran."""

    @property
    def all_arrived(self) -> bool:
        return self.time_to_goal is not None


def trial_metrics(rec: EpisodeRecord, stuck_steps: int = STUCK_STEPS,
                  stuck_distance: float = STUCK_DISTANCE) -> TrialMetrics:
    n = rec.n_agents
    oc = agent_outcomes(rec, stuck_steps, stuck_distance)
    rate = {k: float(np.mean(oc == k)) if n else 0.0 for k in OUTCOMES}
    arrived = oc == GOAL
    ttg = np.where(arrived, rec.goal_step, np.nan).astype(np.float64)
    return TrialMetrics(
        n_agents=n,
        outcomes=oc,
        success_rate=rate[GOAL],
        collision_rate=rate[COLLISION],
        stuck_rate=rate[STUCK],
        timeout_rate=rate[TIMEOUT],
        time_to_goal=float(rec.goal_step.max()) if n and arrived.all() else None,
        steps=int(rec.steps),
        agent_time_to_goal=ttg,
        path_length=path_lengths(rec),
        links=np.asarray(rec.n_links, dtype=np.float64),
        broadcast_links=active_steps(rec).astype(np.float64) * max(n - 1, 0),
        decisions=rec.n_decisions,
        overrides=rec.n_overrides,
        fallbacks=rec.n_fallbacks,
    )


@dataclass
class AggregateMetrics:
    """Means over trials (rates are over all agents of all trials)."""

    trials: int
    n_agents: int
    success_rate: float
    collision_rate: float
    stuck_rate: float
    timeout_rate: float
    time_to_goal: float | None
    """Mean makespan over the trials where every agent arrived; None when there were none ("NR")."""
    trials_all_arrived: int
    makespan: float
    """Mean episode length in steps."""
    agent_time_to_goal: float | None
    """Mean arrival step over every agent that arrived; None when none did."""
    path_length: float
    links_per_agent: float
    broadcast_links_per_agent: float
    links_vs_broadcast: float | None
    """links_per_agent / broadcast_links_per_agent (None when broadcast would be 0)."""
    overrides_per_1000: float | None = None
    """Safety-layer overrides per 1000 decisions, all agents of all trials (None when no layer ran)."""
    fallbacks_per_1000: float | None = None
    """Of those, the ORCA fallbacks per 1000 decisions (None when no layer ran)."""

    def as_dict(self) -> dict[str, float | int | None]:
        return asdict(self)


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if x.size else 0.0


def aggregate(trials: list[TrialMetrics]) -> AggregateMetrics:
    """Aggregate trials (any sizes; rates weight every agent equally)."""
    if not trials:
        raise ValueError("aggregate needs at least one trial")
    oc = np.concatenate([t.outcomes for t in trials])
    full = [t.time_to_goal for t in trials if t.time_to_goal is not None]
    ttg = np.concatenate([t.agent_time_to_goal for t in trials])
    ttg = ttg[np.isfinite(ttg)]
    links = _mean(np.concatenate([t.links for t in trials]))
    bcast = _mean(np.concatenate([t.broadcast_links for t in trials]))
    sizes = {t.n_agents for t in trials}
    per_1000: dict[str, float | None] = {"overrides": None, "fallbacks": None}
    if all(t.overrides is not None and t.decisions is not None for t in trials):
        dec = float(sum(int(t.decisions.sum()) for t in trials))
        for name in per_1000:
            n_x = float(sum(int(getattr(t, name).sum()) for t in trials))
            per_1000[name] = 1000.0 * n_x / dec if dec > 0 else 0.0
    return AggregateMetrics(
        trials=len(trials),
        n_agents=sizes.pop() if len(sizes) == 1 else -1,
        success_rate=_mean(oc == GOAL),
        collision_rate=_mean(oc == COLLISION),
        stuck_rate=_mean(oc == STUCK),
        timeout_rate=_mean(oc == TIMEOUT),
        time_to_goal=float(np.mean(full)) if full else None,
        trials_all_arrived=len(full),
        makespan=float(np.mean([t.steps for t in trials])),
        agent_time_to_goal=float(np.mean(ttg)) if ttg.size else None,
        path_length=_mean(np.concatenate([t.path_length for t in trials])),
        links_per_agent=links,
        broadcast_links_per_agent=bcast,
        links_vs_broadcast=links / bcast if bcast > 0 else None,
        overrides_per_1000=per_1000["overrides"],
        fallbacks_per_1000=per_1000["fallbacks"],
    )


def episode_metrics(records: list[EpisodeRecord]) -> AggregateMetrics:
    """Shorthand: aggregate(trial_metrics(r) for r in records)."""
    return aggregate([trial_metrics(r) for r in records])


__all__ = ["GOAL", "COLLISION", "STUCK", "TIMEOUT", "OUTCOMES", "STUCK_STEPS", "STUCK_DISTANCE",
           "agent_outcomes", "path_lengths", "active_steps", "TrialMetrics", "trial_metrics",
           "AggregateMetrics", "aggregate", "episode_metrics"]
