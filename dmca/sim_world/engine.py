"""The batched in-process engine: B episodes x N agents stepped with numpy arrays.

Episodes of different sizes batch together: agents and obstacles are padded to the largest episode and
masked. One sensing pass per step serves collisions, the proximity term of the reward, and the next
observation. Any :class:`~dmca.agent.policy.Policy` drives it; communicating policies get an intent lookup
that answers from the world arrays (the in-process stand-in for the Zenoh goal endpoint).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dmca.agent.observation import Observation
from dmca.agent.policy import IntentReplies, Policy, PolicyOutput
from dmca.sim_world.dynamics import DT, GOAL_TOLERANCE, unicycle_step
from dmca.sim_world.scenario import Scenario
from dmca.sim_world.sensing import SensingSpec, sense

_DEFAULT_SENSING = SensingSpec()


@dataclass
class EpisodeRecord:
    """What happened in one episode (N agents, T steps taken)."""

    scenario: Scenario
    positions: np.ndarray
    """(T + 1, N, 2) positions before each step and after the last."""
    headings: np.ndarray
    """(T + 1, N) headings."""
    goal_step: np.ndarray
    """(N,) step count at which the agent reached its goal, -1 never."""
    collision_step: np.ndarray
    """(N,) step count at which the agent collided, -1 never."""
    links: np.ndarray | None
    """(T, N, C) in-episode index of each linked peer per step, -1 none; None for silent policies."""
    n_links: np.ndarray
    """(N,) links made over the episode."""
    n_asked: np.ndarray
    """(N,) queries sent over the episode."""
    steps: int
    """Steps taken (T)."""
    min_gap: np.ndarray
    """(N,) smallest surface gap to any neighbour over the episode, metres."""
    n_decisions: np.ndarray | None = None
    """(N,) decisions the agent took (steps it was active)."""
    n_overrides: np.ndarray | None = None
    """(N,) decisions the safety layer overrode; None when no layer ran."""
    n_fallbacks: np.ndarray | None = None
    """(N,) overrides that fell back to ORCA (no safe action of the 11); None when no layer ran."""

    @property
    def n_agents(self) -> int:
        return self.scenario.n_agents


class BatchedEngine:
    """State of B episodes at once. Arrays are (B, N_max[, 2]) with ``agent_mask`` marking real agents."""

    def __init__(self, scenarios: list[Scenario], sensing: SensingSpec = _DEFAULT_SENSING,
                 record: bool = True):
        if not scenarios:
            raise ValueError("BatchedEngine needs at least one scenario")
        self.scenarios = list(scenarios)
        self.sensing = sensing
        self.record = record
        B = len(scenarios)
        N = max(s.n_agents for s in scenarios)
        M = max(s.n_obstacles for s in scenarios)
        self.B, self.N, self.M = B, N, M
        self.agent_mask = np.zeros((B, N), dtype=bool)
        self.pos = np.zeros((B, N, 2))
        self.goal = np.zeros((B, N, 2))
        self.radius = np.full((B, N), 0.1)
        self.v_pref = np.ones((B, N))
        self.heading = np.zeros((B, N))
        self.vel = np.zeros((B, N, 2))
        self.obstacle_mask = np.zeros((B, M), dtype=bool)
        self.obstacle_pos = np.zeros((B, M, 2))
        self.obstacle_radius = np.zeros((B, M))
        self.max_steps = np.array([s.max_steps for s in scenarios], dtype=np.int64)
        for b, s in enumerate(scenarios):
            n, m = s.n_agents, s.n_obstacles
            self.agent_mask[b, :n] = True
            self.pos[b, :n] = s.starts
            self.goal[b, :n] = s.goals
            self.radius[b, :n] = s.radii
            self.v_pref[b, :n] = s.v_pref
            self.heading[b, :n] = s.headings
            self.obstacle_mask[b, :m] = True
            self.obstacle_pos[b, :m] = s.obstacle_centers
            self.obstacle_radius[b, :m] = s.obstacle_radii
        # Padding agents sit far apart so they never matter; they are masked out of sensing anyway.
        pad = ~self.agent_mask
        self.pos[pad] = 1e6 + np.arange(pad.sum())[:, None] * 100.0
        self.t = 0
        self.at_goal = np.zeros((B, N), dtype=bool)
        self.collided = np.zeros((B, N), dtype=bool)
        self.goal_step = np.full((B, N), -1, dtype=np.int64)
        self.collision_step = np.full((B, N), -1, dtype=np.int64)
        self.n_links = np.zeros((B, N), dtype=np.int64)
        self.n_asked = np.zeros((B, N), dtype=np.int64)
        self.min_gap = np.full((B, N), np.inf)
        self.n_decisions = np.zeros((B, N), dtype=np.int64)
        self.n_overrides: np.ndarray | None = None
        self.n_fallbacks: np.ndarray | None = None
        self._traj_pos = [self.pos.copy()] if record else []
        self._traj_heading = [self.heading.copy()] if record else []
        self._links: list[np.ndarray] = []
        self.observation = self._sense()
        self.gap = self._nearest_gap(self.observation)
        self.min_gap = np.where(self.agent_mask, self.gap, np.inf)

    # -- state -----------------------------------------------------------------------------------------
    @property
    def episode_over(self) -> np.ndarray:
        """(B,) True once every agent is done or the step limit is reached."""
        return ~(self.active_agents().any(axis=1)) | (self.t >= self.max_steps)

    def active_agents(self) -> np.ndarray:
        """(B, N) agents still moving (real, not at goal, not collided, step limit not reached)."""
        return self.agent_mask & ~self.at_goal & ~self.collided & (self.t < self.max_steps)[:, None]

    @property
    def done(self) -> bool:
        return bool(self.episode_over.all())

    def _sense(self) -> Observation:
        return sense(
            self.pos, self.vel, self.heading, self.radius, self.v_pref, self.goal, self.agent_mask,
            self.obstacle_pos, self.obstacle_radius, self.obstacle_mask, self.sensing,
        )

    def _nearest_gap(self, obs: Observation) -> np.ndarray:
        """(B, N) surface gap to the nearest neighbour (inf if none); slot 0 is the nearest by design."""
        d = np.hypot(*(obs.nb_pos[:, 0] - obs.pos).T) - obs.radius - obs.nb_radius[:, 0]
        return np.where(obs.nb_mask[:, 0], d, np.inf).reshape(self.B, self.N)

    def lookup(self, peer_ids: np.ndarray, asked: np.ndarray) -> IntentReplies:
        """Answer intent queries for flat slot ids from the current (pre-step) state."""
        ok = asked & (peer_ids >= 0)
        ids = np.where(ok, peer_ids, 0)
        return IntentReplies(
            goal=self.goal.reshape(-1, 2)[ids],
            v_pref=self.v_pref.reshape(-1)[ids],
            heading=self.heading.reshape(-1)[ids],
            ok=ok,
        )

    # -- stepping --------------------------------------------------------------------------------------
    def decide(self, policy: Policy) -> tuple[np.ndarray, PolicyOutput]:
        """Ask the policy for every active agent; returns (flat active rows, output)."""
        rows = np.flatnonzero(self.active_agents().reshape(-1))
        out = policy.act(self.observation.take(rows), self.lookup if policy.communicates else None)
        return rows, out

    def apply(
        self, rows: np.ndarray, speed: np.ndarray, dpsi: np.ndarray, out: PolicyOutput | None = None
    ) -> None:
        """Integrate one step with the commands of the given flat rows; everyone else stands still.

        Rows of agents that are not active (padding, at goal, collided, past the step limit) are ignored, so
        stopped agents stay stopped whatever the caller sends.
        """
        B, N = self.B, self.N
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        keep = self.active_agents().reshape(-1)[rows]
        if not keep.all():
            rows = rows[keep]
            speed = np.broadcast_to(speed, keep.shape)[keep]
            dpsi = np.broadcast_to(dpsi, keep.shape)[keep]
            if out is not None:
                sub = lambda x: None if x is None else x[keep]  # noqa: E731
                out = PolicyOutput(
                    speed=speed, dpsi=dpsi, links=sub(out.links), link_ids=sub(out.link_ids),
                    asked=sub(out.asked), overridden=sub(out.overridden), fallback=sub(out.fallback),
                )
        sp = np.zeros(B * N)
        dp = np.zeros(B * N)
        sp[rows] = speed
        dp[rows] = dpsi
        moving = np.zeros(B * N, dtype=bool)
        moving[rows] = True
        moving = moving.reshape(B, N)
        self.n_decisions += moving
        if out is not None and out.overridden is not None:
            if self.n_overrides is None:
                self.n_overrides = np.zeros((B, N), dtype=np.int64)
                self.n_fallbacks = np.zeros((B, N), dtype=np.int64)
            for counts, flags in ((self.n_overrides, out.overridden), (self.n_fallbacks, out.fallback)):
                if flags is not None:
                    c = np.zeros(B * N, dtype=np.int64)
                    c[rows] = np.asarray(flags, dtype=bool)
                    counts += c.reshape(B, N)
        new_pos, new_heading, new_vel = unicycle_step(
            self.pos, self.heading, sp.reshape(B, N), dp.reshape(B, N)
        )
        self.pos = np.where(moving[..., None], new_pos, self.pos)
        self.heading = np.where(moving, new_heading, self.heading)
        self.vel = np.where(moving[..., None], new_vel, 0.0)
        if out is not None and out.links is not None:
            nl = np.zeros(B * N, dtype=np.int64)
            na = np.zeros(B * N, dtype=np.int64)
            nl[rows] = out.links.sum(axis=1)
            na[rows] = (out.asked if out.asked is not None else out.links).sum(axis=1)
            self.n_links += nl.reshape(B, N)
            self.n_asked += na.reshape(B, N)
            if self.record:
                C = out.links.shape[1]
                step_links = np.full((B * N, C), -1, dtype=np.int32)
                step_links[rows] = np.where(out.links, out.link_ids % N, -1)
                self._links.append(step_links.reshape(B, N, C))
        self.t += 1
        self.observation = self._sense()
        self.gap = self._nearest_gap(self.observation)
        self.min_gap = np.minimum(self.min_gap, np.where(self.agent_mask, self.gap, np.inf))
        hit = moving & (self.gap < 0.0)
        dist = np.hypot(*(self.goal - self.pos).transpose(2, 0, 1))
        arrived = moving & ~hit & (dist <= GOAL_TOLERANCE)
        self.collided |= hit
        self.at_goal |= arrived
        self.collision_step[hit] = self.t
        self.goal_step[arrived] = self.t
        stopped = hit | arrived
        if stopped.any():
            # Stopped agents are seen with zero velocity from now on. Positions did not change, so patching
            # the velocities in place gives exactly what sensing again would.
            self.vel[stopped] = 0.0
            obs = self.observation
            flat = stopped.reshape(-1)
            obs.vel[flat] = 0.0
            seen_stopped = obs.nb_is_agent & flat[np.where(obs.nb_is_agent, obs.nb_id, 0)]
            obs.nb_vel[seen_stopped] = 0.0
        if self.record:
            self._traj_pos.append(self.pos.copy())
            self._traj_heading.append(self.heading.copy())

    def step(self, policy: Policy) -> PolicyOutput:
        rows, out = self.decide(policy)
        self.apply(rows, out.speed, out.dpsi, out)
        return out

    def records(self) -> list[EpisodeRecord]:
        """Per-episode records (trajectories are trimmed to each episode's own length)."""
        if not self.record:
            raise RuntimeError("engine was created with record=False")
        P = np.stack(self._traj_pos)
        H = np.stack(self._traj_heading)
        L = np.stack(self._links) if self._links else None
        out = []
        for b, s in enumerate(self.scenarios):
            n = s.n_agents
            ends = [self.goal_step[b, :n], self.collision_step[b, :n]]
            last = max(int(np.max(np.concatenate(ends))), 0)
            T = min(self.t, int(s.max_steps)) if (self.agent_mask[b, :n] & ~self.at_goal[b, :n]
                                                   & ~self.collided[b, :n]).any() else last
            out.append(
                EpisodeRecord(
                    scenario=s,
                    positions=P[: T + 1, b, :n].copy(),
                    headings=H[: T + 1, b, :n].copy(),
                    goal_step=self.goal_step[b, :n].copy(),
                    collision_step=self.collision_step[b, :n].copy(),
                    links=None if L is None else L[:T, b, :n].copy(),
                    n_links=self.n_links[b, :n].copy(),
                    n_asked=self.n_asked[b, :n].copy(),
                    steps=T,
                    min_gap=self.min_gap[b, :n].copy(),
                    n_decisions=self.n_decisions[b, :n].copy(),
                    n_overrides=None if self.n_overrides is None else self.n_overrides[b, :n].copy(),
                    n_fallbacks=None if self.n_fallbacks is None else self.n_fallbacks[b, :n].copy(),
                )
            )
        return out


def run_episodes(
    scenarios: list[Scenario],
    policy: Policy,
    seed: int = 0,
    sensing: SensingSpec = _DEFAULT_SENSING,
    on_step: Callable[[BatchedEngine], None] | None = None,
) -> list[EpisodeRecord]:
    """Run the scenarios to completion as one batch with one policy; deterministic for a seed."""
    policy.reset(seed)
    engine = BatchedEngine(scenarios, sensing)
    while not engine.done:
        engine.step(policy)
        if on_step is not None:
            on_step(engine)
    return engine.records()


__all__ = ["BatchedEngine", "EpisodeRecord", "run_episodes", "DT"]
