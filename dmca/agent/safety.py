"""The safety layer under every policy on a robot (DESIGN §5b).

A learned policy is not deployed bare: this layer sits between any policy and the wheels. It reads only
the robot's own sensing (the :class:`~dmca.agent.observation.Observation` the policy saw: neighbours'
positions, velocities and radii, static obstacles) and the proposed command, so it needs no network message
and holds when peers do not answer. Per robot:

1. **Keep** the proposed command when it is collision-free over the horizon: the robot holds the velocity
   the command gives (its new heading, its speed) until the horizon ends or it would reach its goal (where
   the world stops it), every sensed neighbour keeps its sensed velocity, and no centre distance may fall
   below ``r_i + r_j + margin``. A neighbour already closer than that may not come any closer. Robots decide
   at the same time, so this step must also be clear of every moving neighbour braking where it stands.
2. Else, when what makes it unsafe is standing still (a static obstacle, a robot parked or stopped), **hand
   over to ORCA** (our ORCA, without its random perturbation, so the layer stays deterministic; its velocity
   converted by the unicycle rule) if ORCA's command passes the same check.
3. Else the **nearest safe action** of the 11 (DESIGN §2), nearest by ``|Δ heading change| / (π/12) +
   speed_weight · |Δ speed| / (v_pref / 2)`` (one step of the action grid costs 1), ties to the smaller
   speed change (turn rather than brake: braking in front of a static obstacle leaves a robot stuck there),
   then the smaller turn, then the right-hand turn (two robots meeting head-on both keep right).
4. Else (nothing passes) ORCA's command all the same: it is reciprocal, so it resolves what a
   constant-velocity check cannot.

Why step 2 asks what is in the way (``handover``; measured on validation trials and scenes, never on the
reported ones, docs/results/safety/README.md): handing every unsafe proposal to ORCA (``always``) brought
robots that the policy steers at large obstacles home (mixed fleets with 2.8 m blocks: 0.89-0.94 of robots
home against 0.83-0.86 with the nearest action), but in the dense 30-robot circle it took over for 32 % of
decisions and slowed the crowd into timeouts (0.94 home against 1.00); the nearest action alone (``never``)
changed only 0.6 % of those decisions. ``static`` keeps the learned policy in charge among moving robots,
where it is good and ORCA deadlocks, and gives static obstacles to ORCA, which handles them: circle 30
1.00 (0.6 % overridden), blocks 0.91, parked robots 0.98.

This is the hybrid of Fan, Long et al. (IJRR 2020, arXiv 1808.03841: hand over to a safe policy near
danger) in the form of a shield (MAMPS, arXiv 1910.12639: keep the learned action whenever it is still
safe). It is vectorised over a batch of robots (one compiled loop, no Python per robot), deterministic, and
the same function runs in the in-process engine (:class:`SafePolicy`) and in the agent node.

Parameter facade (RVO2 style; SI units):

* ``horizon`` (s, in (0, 10], default 2): how far ahead the proposed command must stay clear of static
  obstacles and stopped robots; ``agent_horizon`` (s, in (0, horizon], default 2): of moving robots.
* ``margin`` (m, in [0, 1], default 0.05): clearance kept beyond the sum of the radii.
* ``speed_weight`` (in [0.1, 10], default 1): a speed step against a heading step when ranking actions.
* ``handover`` (``static`` | ``always`` | ``never``, default ``static``): when ORCA is asked before the
  nearest action (step 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from dmca.agent.observation import Observation
from dmca.agent.orca import OrcaPolicy
from dmca.agent.policy import IntentLookup, Policy, PolicyOutput
from dmca.sim_world.dynamics import ACTIONS, DT, GOAL_TOLERANCE, velocity_to_command

SAFETY_MODES = ("none", "orca")
"""``--safety`` choices: no layer, or the layer with its ORCA fallback."""

KEPT, ORCA, NONE_SAFE = -1, -2, -3
"""How a command was chosen: the proposal kept; ORCA's command (it passed the check); ORCA's command though
nothing passed; 0..10 is the index of the action chosen instead."""
_TO_ORCA = -4
"""Kernel code: ORCA's command is to be computed and checked (never returned by :meth:`SafetyLayer.choose`)."""
HANDOVER = ("static", "always", "never")
"""When an unsafe proposal goes to ORCA's command (if that passes the check) before the nearest safe action:
when something that does not move is in its way, always, or never."""

_ACTION_FRAC = np.ascontiguousarray(ACTIONS[:, 0])
_ACTION_DPSI = np.ascontiguousarray(ACTIONS[:, 1])
_HEADING_STEP = math.pi / 12.0
"""One step of the action grid in heading change (rad)."""
_SPEED_STEP = 0.5
"""One step of the action grid in speed, as a fraction of v_pref."""
_STOPPED_SPEED = 1e-3
"""m/s: a robot sensed slower than this is treated as standing still (OrcaPolicy's ``stopped_speed``)."""


@dataclass(frozen=True)
class SafetySpec:
    """The layer's parameters (see the module docstring for units and ranges)."""

    horizon: float = 2.0
    """s, in (0, 10]: how long the command must stay clear of static obstacles and stopped robots."""
    agent_horizon: float = 2.0
    """s, in (0, horizon]: how long it must stay clear of moving robots (their sensed velocity held). Shorter
    vetoes fewer of a policy's moves in dense crowds (30-robot swap: 4 % of decisions at 1 s, 13 % at 2 s,
    same success), but at 1 s fast robots of a mixed fleet (1.5 m/s) collided (2 % of robots)."""
    margin: float = 0.05
    """m, in [0, 1]: clearance kept beyond ``r_i + r_j``."""
    speed_weight: float = 1.0
    """in [0.1, 10]: cost of one speed step (v_pref / 2) against one heading step (π/12) when ranking."""
    handover: str = "static"
    """When an unsafe proposal is handed to ORCA (if ORCA's command passes the check) before the nearest safe
    action is tried: ``static`` (a static obstacle or a stopped robot makes it unsafe), ``always``, ``never``."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.horizon) and 0.0 < self.horizon <= 10.0):
            raise ValueError(f"safety horizon must be in (0, 10] s, got {self.horizon}")
        if not (math.isfinite(self.agent_horizon) and 0.0 < self.agent_horizon <= self.horizon):
            raise ValueError(f"safety agent_horizon must be in (0, horizon = {self.horizon}] s, "
                             f"got {self.agent_horizon}")
        if not (math.isfinite(self.margin) and 0.0 <= self.margin <= 1.0):
            raise ValueError(f"safety margin must be in [0, 1] m, got {self.margin}")
        if not (math.isfinite(self.speed_weight) and 0.1 <= self.speed_weight <= 10.0):
            raise ValueError(f"safety speed_weight must be in [0.1, 10], got {self.speed_weight}")
        if self.handover not in HANDOVER:
            raise ValueError(f"safety handover must be one of {', '.join(HANDOVER)}, got {self.handover!r}")


@njit(cache=True, inline="always")
def _segment_min2(px: float, py: float, wx: float, wy: float, length: float) -> float:
    """Smallest |p + w t|^2 over t in [0, length]."""
    ww = wx * wx + wy * wy
    t = 0.0
    if ww > 1e-18:
        t = -(px * wx + py * wy) / ww
        if t < 0.0:
            t = 0.0
        elif t > length:
            t = length
    qx = px + wx * t
    qy = py + wy * t
    return qx * qx + qy * qy


@njit(cache=True)
def _is_safe(
    i: int, speed: float, dpsi: float, pos: np.ndarray, heading: np.ndarray, radius: np.ndarray,
    goal: np.ndarray, nb_pos: np.ndarray, nb_vel: np.ndarray, nb_radius: np.ndarray, nb_mask: np.ndarray,
    nb_is_agent: np.ndarray, horizon: float, agent_horizon: float, margin: float, dt: float, tol: float,
    static_only: bool = False,
) -> bool:  # fmt: skip
    # the velocity the command gives: the unicycle rule of sim_world.dynamics.unicycle_step (turn, then move),
    # written out here because a compiled kernel cannot call the numpy version
    psi = heading[i] + dpsi
    c = math.cos(psi)
    s = math.sin(psi)
    vx = speed * c
    vy = speed * s
    # The robot moves until the step at which it would be inside its goal disk (the world stops it there);
    # after that it stands still.
    t_move = 1e9
    if speed <= 1e-9:
        t_move = 0.0
    else:
        gx = goal[i, 0] - pos[i, 0]
        gy = goal[i, 1] - pos[i, 1]
        along = gx * c + gy * s
        lat2 = gx * gx + gy * gy - along * along
        if along > 0.0 and lat2 <= tol * tol:
            t_in = (along - math.sqrt(tol * tol - lat2)) / speed
            steps = math.ceil(t_in / dt - 1e-9)
            if steps < 1:
                steps = 1
            t_move = steps * dt
    for k in range(nb_pos.shape[1]):
        if not nb_mask[i, k]:
            continue
        px = nb_pos[i, k, 0] - pos[i, 0]
        py = nb_pos[i, k, 1] - pos[i, 1]
        need = radius[i] + nb_radius[i, k] + margin
        d0 = math.sqrt(px * px + py * py)
        if d0 < need:
            need = d0 - 1e-9  # already inside the margin: it may not get any closer
        need2 = need * need if need > 0.0 else 0.0
        ux = nb_vel[i, k, 0]
        uy = nb_vel[i, k, 1]
        moving = nb_is_agent[i, k] and ux * ux + uy * uy >= _STOPPED_SPEED * _STOPPED_SPEED
        if static_only and moving:
            continue
        h = agent_horizon if moving else horizon
        t1 = t_move if t_move < h else h
        wx = ux - vx
        wy = uy - vy
        if _segment_min2(px, py, wx, wy, t1) < need2:
            return False
        if moving:
            if t1 < h and _segment_min2(px + wx * t1, py + wy * t1, ux, uy, h - t1) < need2:
                return False
            # Robots decide at the same time: the neighbour may brake this very step (as its own layer
            # does), so this step must also be clear of it standing where it is.
            if _segment_min2(px, py, -vx, -vy, t_move if t_move < dt else dt) < need2:
                return False
    return True


@njit(cache=True)
def _check_kernel(
    pos: np.ndarray, heading: np.ndarray, radius: np.ndarray, v_pref: np.ndarray, goal: np.ndarray,
    nb_pos: np.ndarray, nb_vel: np.ndarray, nb_radius: np.ndarray, nb_mask: np.ndarray, nb_is_agent: np.ndarray,
    speed: np.ndarray, dpsi: np.ndarray, horizon: float, agent_horizon: float, margin: float, dt: float,
    tol: float, safe: np.ndarray,
) -> None:  # fmt: skip
    for i in range(pos.shape[0]):
        safe[i] = _is_safe(i, speed[i], dpsi[i], pos, heading, radius, goal, nb_pos, nb_vel, nb_radius, nb_mask,
                           nb_is_agent, horizon, agent_horizon, margin, dt, tol)


@njit(cache=True)
def _nearest_row(
    i: int, pos: np.ndarray, heading: np.ndarray, radius: np.ndarray, v_pref: np.ndarray, goal: np.ndarray,
    nb_pos: np.ndarray, nb_vel: np.ndarray, nb_radius: np.ndarray, nb_mask: np.ndarray, nb_is_agent: np.ndarray,
    speed: float, dpsi: float, frac: np.ndarray, turn: np.ndarray, horizon: float, agent_horizon: float,
    margin: float, speed_weight: float, dt: float, tol: float, key: np.ndarray, order: np.ndarray,
) -> int:  # fmt: skip
    """The safe action of the 11 nearest to (speed, dpsi) for robot ``i``, or NONE_SAFE."""
    n_act = frac.shape[0]
    vp = v_pref[i] if v_pref[i] > 1e-9 else 1e-9
    for a in range(n_act):
        dh = abs(turn[a] - dpsi)
        ds = abs(frac[a] * vp - speed)
        # The tie-breaks (the smaller speed change, then the smaller turn, then the right-hand turn: lower
        # index) are folded into the key at scales far below one grid step.
        key[a] = dh / _HEADING_STEP + speed_weight * ds / (_SPEED_STEP * vp) + 1e-6 * ds + 1e-9 * dh + 1e-12 * a
        order[a] = a
    for a in range(1, n_act):  # insertion sort of 11 keys
        j = a
        while j > 0 and key[order[j - 1]] > key[order[j]]:
            t = order[j - 1]
            order[j - 1] = order[j]
            order[j] = t
            j -= 1
    for r in range(n_act):
        a = order[r]
        if _is_safe(i, frac[a] * vp, turn[a], pos, heading, radius, goal, nb_pos, nb_vel, nb_radius, nb_mask,
                    nb_is_agent, horizon, agent_horizon, margin, dt, tol):
            return a
    return NONE_SAFE


@njit(cache=True)
def _nearest_kernel(
    pos: np.ndarray, heading: np.ndarray, radius: np.ndarray, v_pref: np.ndarray, goal: np.ndarray,
    nb_pos: np.ndarray, nb_vel: np.ndarray, nb_radius: np.ndarray, nb_mask: np.ndarray, nb_is_agent: np.ndarray,
    speed: np.ndarray, dpsi: np.ndarray, frac: np.ndarray, turn: np.ndarray, horizon: float,
    agent_horizon: float, margin: float, speed_weight: float, dt: float, tol: float, choice: np.ndarray,
) -> None:  # fmt: skip
    key = np.empty(frac.shape[0])
    order = np.empty(frac.shape[0], dtype=np.int64)
    for i in range(pos.shape[0]):
        choice[i] = _nearest_row(i, pos, heading, radius, v_pref, goal, nb_pos, nb_vel, nb_radius, nb_mask,
                                 nb_is_agent, speed[i], dpsi[i], frac, turn, horizon, agent_horizon, margin,
                                 speed_weight, dt, tol, key, order)


@njit(cache=True)
def _choose_kernel(
    pos: np.ndarray, heading: np.ndarray, radius: np.ndarray, v_pref: np.ndarray, goal: np.ndarray,
    nb_pos: np.ndarray, nb_vel: np.ndarray, nb_radius: np.ndarray, nb_mask: np.ndarray, nb_is_agent: np.ndarray,
    speed: np.ndarray, dpsi: np.ndarray, frac: np.ndarray, turn: np.ndarray, horizon: float,
    agent_horizon: float, margin: float, speed_weight: float, dt: float, tol: float, handover: int,
    choice: np.ndarray,
) -> None:  # fmt: skip
    """Steps 1-3 of the module docstring in one pass: KEPT, _TO_ORCA (ORCA's command is to be checked next),
    the nearest safe action, or NONE_SAFE. ``handover``: 0 static, 1 always, 2 never (HANDOVER's order)."""
    key = np.empty(frac.shape[0])
    order = np.empty(frac.shape[0], dtype=np.int64)
    for i in range(pos.shape[0]):
        if _is_safe(i, speed[i], dpsi[i], pos, heading, radius, goal, nb_pos, nb_vel, nb_radius, nb_mask,
                    nb_is_agent, horizon, agent_horizon, margin, dt, tol):
            choice[i] = KEPT
        elif handover == 1 or (handover == 0 and not _is_safe(
                i, speed[i], dpsi[i], pos, heading, radius, goal, nb_pos, nb_vel, nb_radius, nb_mask, nb_is_agent,
                horizon, agent_horizon, margin, dt, tol, True)):
            choice[i] = _TO_ORCA
        else:
            choice[i] = _nearest_row(i, pos, heading, radius, v_pref, goal, nb_pos, nb_vel, nb_radius, nb_mask,
                                     nb_is_agent, speed[i], dpsi[i], frac, turn, horizon, agent_horizon, margin,
                                     speed_weight, dt, tol, key, order)


def _f64(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64)


def _world(obs: Observation) -> tuple[np.ndarray, ...]:
    """The observation's arrays in the kernels' order and types."""
    return (_f64(obs.pos), _f64(obs.heading), _f64(obs.radius), _f64(obs.v_pref), _f64(obs.goal),
            _f64(obs.nb_pos), _f64(obs.nb_vel), _f64(obs.nb_radius), np.ascontiguousarray(obs.nb_mask, dtype=np.bool_),
            np.ascontiguousarray(obs.nb_is_agent, dtype=np.bool_))


def _per_robot(x: np.ndarray | float, n: int) -> np.ndarray:
    """(n,) float64 from an (n,) array or a scalar (np.broadcast_to costs ~10 µs a call at batch 1)."""
    a = np.ascontiguousarray(x, dtype=np.float64).reshape(-1)
    return a if a.size == n else np.full(n, a[0])


class SafetyLayer:
    """The layer: :meth:`choose` decides per robot, :meth:`apply` turns a policy's output into a safe one."""

    def __init__(self, spec: SafetySpec | None = None, dt: float = DT) -> None:
        self.spec = spec or SafetySpec()
        self.dt = float(dt)
        # No perturbation: the fallback must be a pure function of the observation (the agent node and the
        # engine then agree bit for bit, whatever the batch).
        self.orca = OrcaPolicy(perturb=0.0, dt=self.dt)

    def is_safe(self, obs: Observation, speed: np.ndarray, dpsi: np.ndarray) -> np.ndarray:
        """(A,) bool: the command (one per robot) stays clear of every sensed neighbour over the horizon."""
        n = obs.n
        safe = np.empty(n, dtype=np.bool_)
        if n:
            _check_kernel(
                *_world(obs), _per_robot(speed, n), _per_robot(dpsi, n), self.spec.horizon, self.spec.agent_horizon,
                self.spec.margin, self.dt, GOAL_TOLERANCE, safe,
            )  # fmt: skip
        return safe

    def nearest_safe_action(self, obs: Observation, speed: np.ndarray, dpsi: np.ndarray) -> np.ndarray:
        """(A,) int64: the safe action of the 11 nearest to the command, ``NONE_SAFE`` where none is."""
        n = obs.n
        choice = np.empty(n, dtype=np.int64)
        if n:
            _nearest_kernel(
                *_world(obs), _per_robot(speed, n), _per_robot(dpsi, n), _ACTION_FRAC, _ACTION_DPSI,
                self.spec.horizon, self.spec.agent_horizon, self.spec.margin, self.spec.speed_weight, self.dt,
                GOAL_TOLERANCE, choice,
            )  # fmt: skip
        return choice

    def orca_command(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """(speed, dpsi) of ORCA's velocity by the unicycle rule, (A,) each."""
        return velocity_to_command(self.orca.velocities(obs), obs.heading, obs.v_pref)

    def choose(self, obs: Observation, speed: np.ndarray, dpsi: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                   np.ndarray]:
        """Per robot ``(speed, dpsi, how)``: the command to drive and how it was chosen (``how``: ``KEPT``,
        ``ORCA``, ``NONE_SAFE`` (ORCA, though it fails the check too) or the index of the action chosen)."""
        n = obs.n
        speed = _per_robot(speed, n)
        dpsi = _per_robot(dpsi, n)
        how = np.empty(n, dtype=np.int64)
        if n == 0:
            return speed, dpsi, how
        _choose_kernel(
            *_world(obs), speed, dpsi, _ACTION_FRAC, _ACTION_DPSI, self.spec.horizon, self.spec.agent_horizon,
            self.spec.margin, self.spec.speed_weight, self.dt, GOAL_TOLERANCE, HANDOVER.index(self.spec.handover),
            how,
        )  # fmt: skip
        if (how == KEPT).all():
            return speed, dpsi, how
        speed, dpsi = speed.copy(), dpsi.copy()
        o_speed = np.zeros(n)
        o_dpsi = np.zeros(n)
        have_orca = np.zeros(n, dtype=bool)

        def orca_rows(rows: np.ndarray) -> Observation:
            # row by row ORCA is the same whatever the batch (no perturbation, no coupling between rows)
            part = obs if rows.size == n else obs.take(rows)
            o_speed[rows], o_dpsi[rows] = self.orca_command(part)
            have_orca[rows] = True
            return part

        rows = np.flatnonzero(how == _TO_ORCA)
        if rows.size:
            part = orca_rows(rows)
            ok = self.is_safe(part, o_speed[rows], o_dpsi[rows])
            how[rows[ok]] = ORCA
            rest = rows[~ok]
            if rest.size:
                near = part if rest.size == rows.size else obs.take(rest)
                how[rest] = self.nearest_safe_action(near, speed[rest], dpsi[rest])
        act = how >= 0
        speed[act] = ACTIONS[how[act], 0] * obs.v_pref[act]
        dpsi[act] = ACTIONS[how[act], 1]
        none_safe = np.flatnonzero((how == NONE_SAFE) & ~have_orca)
        if none_safe.size:
            orca_rows(none_safe)
        orca = (how == ORCA) | (how == NONE_SAFE)
        speed[orca] = o_speed[orca]
        dpsi[orca] = o_dpsi[orca]
        return speed, dpsi, how

    def apply(self, obs: Observation, out: PolicyOutput) -> PolicyOutput:
        """The policy's output with unsafe commands replaced; ``overridden`` and ``fallback`` (ORCA drove)
        say where. Links and queries are left as they were: those messages were sent whatever the layer does.
        """
        speed, dpsi, how = self.choose(obs, out.speed, out.dpsi)
        overridden = how != KEPT
        fallback = (how == ORCA) | (how == NONE_SAFE)
        action = out.action
        if overridden.any():
            action = (np.full(obs.n, -1, dtype=np.int64) if out.action is None
                      else np.asarray(out.action, dtype=np.int64).copy())
            action[overridden] = np.where(how[overridden] >= 0, how[overridden], -1)
        return replace(out, speed=speed, dpsi=dpsi, action=action, overridden=overridden, fallback=fallback)


class SafePolicy(Policy):
    """Any policy with the safety layer under it (``NAME+safe`` in evaluation)."""

    def __init__(self, inner: Policy, layer: SafetyLayer | None = None) -> None:
        self.inner = inner
        self.layer = layer or SafetyLayer()
        self.name = f"{inner.name}+safe"
        self.communicates = inner.communicates

    def reset(self, seed: int) -> None:
        self.inner.reset(seed)

    def act(self, obs: Observation, lookup: IntentLookup | None = None) -> PolicyOutput:
        return self.layer.apply(obs, self.inner.act(obs, lookup))

    @property
    def model_name(self) -> str:
        return str(getattr(self.inner, "model_name", ""))


def make_safety(mode: str, spec: SafetySpec | None = None) -> SafetyLayer | None:
    """The layer for a ``--safety`` mode (None for ``none``); raises ValueError for an unknown mode."""
    if mode == "none":
        return None
    if mode == "orca":
        return SafetyLayer(spec)
    raise ValueError(f"unknown safety mode {mode!r}; choose one of: {', '.join(SAFETY_MODES)}")


__all__ = ["SAFETY_MODES", "KEPT", "ORCA", "NONE_SAFE", "HANDOVER", "SafetySpec", "SafetyLayer", "SafePolicy",
           "make_safety"]
