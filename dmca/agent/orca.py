"""ORCA: optimal reciprocal collision avoidance, batched and compiled with numba.

Reference: J. van den Berg, S. J. Guy, M. Lin, D. Manocha, "Reciprocal n-body collision avoidance",
Robotics Research (ISRR 2009), Springer Tracts in Advanced Robotics 70, pp. 3-19, 2011.
Behavioural details (the overlap cut-off with the time step, the order of the linear programs, the
epsilon of the parallel-line test) follow the published description of the RVO2 library by the same
authors; the code here is written from the paper, not copied.

The algorithm, per deciding agent ``i`` (everything in absolute velocity space):

1. For every observed neighbour ``j`` build one half-plane ("ORCA line") of permitted velocities.
   With ``x = p_j - p_i``, ``v_rel = v_i - v_j``, ``R = r_i + r_j`` and horizon ``tau``, the velocity
   obstacle is the cone from the origin tangent to the disk ``D(x, R)``, truncated by ``D(x / tau, R / tau)``.
   ``u`` is the smallest change of ``v_rel`` that leaves the obstacle (towards its closest boundary point,
   either on the cut-off circle or on one of the two legs); the line passes through ``v_i + f u`` with
   direction tangent to the obstacle boundary, ``f = 1/2`` for a reciprocating neighbour (each agent takes
   half the responsibility) and ``f = 1`` for a static / non-reciprocating neighbour (disk obstacles, and
   optionally stopped agents), which uses ``tau_obst``. When the two disks already overlap the cut-off
   disk is ``D(x / dt, R / dt)`` with the simulation step ``dt`` (leave the overlap within one step).
2. The new velocity is the point of the intersection of the half-planes nearest the preferred velocity
   inside the disk ``|v| <= max_speed``: a 2-D incremental (Seidel-style) linear program, each new
   violated line solved as a 1-D program on that line.
3. When that region is empty, a 3-D linear program: the velocity inside the max-speed disk that
   minimises the largest signed violation of the agent lines, keeping the static lines as hard
   constraints (they are always jointly satisfiable by ``v = 0`` when nothing overlaps).

Parameter facade (RVO2 style; units SI):

* ``time_horizon`` (s, > 0, typically 1-10): how far ahead agent-agent collisions are avoided.
* ``time_horizon_obst`` (s, > 0, typically 1-5): the same for static neighbours.
* ``time_step`` (s, > 0): the simulation step (``DT`` = 0.1 s), used only for overlapping pairs.
* ``max_speed`` (m/s, >= 0): radius of the disk of admissible velocities.
* radii (m, > 0), positions (m), velocities (m/s), all world frame.

``OrcaPolicy`` wraps the kernel behind the :class:`~dmca.agent.policy.Policy` interface.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from dmca.agent.observation import Observation
from dmca.agent.policy import IntentLookup, Policy, PolicyOutput
from dmca.sim_world.dynamics import DT, velocity_to_command

EPSILON = 1e-5
"""Parallel-line tolerance of the linear programs (the value RVO2 uses)."""


# ---------------------------------------------------------------------------------------------------------
# Linear programs. A line is (point, direction) with a unit direction; the permitted side is the left one,
# i.e. v is permitted iff det(direction, point - v) <= 0.
# ---------------------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _det(ax: float, ay: float, bx: float, by: float) -> float:
    return ax * by - ay * bx


@njit(cache=True)
def lp1(
    lp: np.ndarray,
    ld: np.ndarray,
    line_no: int,
    radius: float,
    opt_x: float,
    opt_y: float,
    direction_opt: bool,
) -> tuple[bool, float, float]:
    """1-D program on line ``line_no`` subject to lines ``0..line_no-1`` and the disk ``|v| <= radius``.

    Returns (feasible, vx, vy). With ``direction_opt`` the objective is to go as far as possible along the
    unit vector ``opt``; otherwise to be as close as possible to the point ``opt``.
    """
    px = lp[line_no, 0]
    py = lp[line_no, 1]
    dx = ld[line_no, 0]
    dy = ld[line_no, 1]
    dot = px * dx + py * dy
    disc = dot * dot + radius * radius - (px * px + py * py)
    if disc < 0.0:
        return False, 0.0, 0.0  # the max-speed disk lies entirely on the forbidden side
    sq = np.sqrt(disc)
    t_left = -dot - sq
    t_right = -dot + sq
    for i in range(line_no):
        denom = _det(dx, dy, ld[i, 0], ld[i, 1])
        numer = _det(ld[i, 0], ld[i, 1], px - lp[i, 0], py - lp[i, 1])
        if abs(denom) <= EPSILON:
            if numer < 0.0:
                return False, 0.0, 0.0  # parallel and entirely forbidden by line i
            continue
        t = numer / denom
        if denom >= 0.0:
            if t < t_right:
                t_right = t
        else:
            if t > t_left:
                t_left = t
        if t_left > t_right:
            return False, 0.0, 0.0
    if direction_opt:
        if opt_x * dx + opt_y * dy > 0.0:
            t = t_right
        else:
            t = t_left
    else:
        t = dx * (opt_x - px) + dy * (opt_y - py)
        if t < t_left:
            t = t_left
        elif t > t_right:
            t = t_right
    return True, px + t * dx, py + t * dy


@njit(cache=True)
def lp2(
    lp: np.ndarray,
    ld: np.ndarray,
    n: int,
    radius: float,
    opt_x: float,
    opt_y: float,
    direction_opt: bool,
) -> tuple[int, float, float]:
    """2-D incremental program over lines ``0..n-1`` inside the disk ``|v| <= radius``.

    Returns (number of lines satisfied before the first failure (``n`` on success), vx, vy); on failure
    the point is the optimum of the lines before the failing one.
    """
    if direction_opt:
        rx = opt_x * radius
        ry = opt_y * radius
    else:
        norm2 = opt_x * opt_x + opt_y * opt_y
        if norm2 > radius * radius:
            s = radius / np.sqrt(norm2)
            rx = opt_x * s
            ry = opt_y * s
        else:
            rx = opt_x
            ry = opt_y
    for i in range(n):
        if _det(ld[i, 0], ld[i, 1], lp[i, 0] - rx, lp[i, 1] - ry) > 0.0:
            ok, nx, ny = lp1(lp, ld, i, radius, opt_x, opt_y, direction_opt)
            if not ok:
                return i, rx, ry
            rx = nx
            ry = ny
    return n, rx, ry


@njit(cache=True)
def lp3(
    lp: np.ndarray,
    ld: np.ndarray,
    n: int,
    n_hard: int,
    begin: int,
    radius: float,
    rx: float,
    ry: float,
    pp: np.ndarray,
    pd: np.ndarray,
) -> tuple[float, float]:
    """3-D fallback: minimise the largest violation of lines ``n_hard..n-1``, lines ``0..n_hard-1`` hard.

    ``(rx, ry)`` is the partial solution of :func:`lp2` that failed at line ``begin``; ``pp``/``pd`` are
    scratch arrays with at least ``n`` rows.
    """
    distance = 0.0
    for i in range(begin, n):
        dix = ld[i, 0]
        diy = ld[i, 1]
        if _det(dix, diy, lp[i, 0] - rx, lp[i, 1] - ry) > distance:
            # Project lines n_hard..i-1 onto line i: the bisectors of each pair, in the (v, violation) space.
            m = 0
            for j in range(n_hard):
                pp[m, 0] = lp[j, 0]
                pp[m, 1] = lp[j, 1]
                pd[m, 0] = ld[j, 0]
                pd[m, 1] = ld[j, 1]
                m += 1
            for j in range(n_hard, i):
                djx = ld[j, 0]
                djy = ld[j, 1]
                determinant = _det(dix, diy, djx, djy)
                if abs(determinant) <= EPSILON:
                    if dix * djx + diy * djy > 0.0:
                        continue  # same direction: line j never constrains more than line i
                    ptx = 0.5 * (lp[i, 0] + lp[j, 0])
                    pty = 0.5 * (lp[i, 1] + lp[j, 1])
                else:
                    s = _det(djx, djy, lp[i, 0] - lp[j, 0], lp[i, 1] - lp[j, 1]) / determinant
                    ptx = lp[i, 0] + s * dix
                    pty = lp[i, 1] + s * diy
                bx = djx - dix
                by = djy - diy
                bn = np.sqrt(bx * bx + by * by)
                pp[m, 0] = ptx
                pp[m, 1] = pty
                pd[m, 0] = bx / bn
                pd[m, 1] = by / bn
                m += 1
            cnt, nx, ny = lp2(pp, pd, m, radius, -diy, dix, True)
            if cnt >= m:
                rx = nx
                ry = ny
            # else: numerical trouble only (the program is feasible in principle); keep the previous point
            distance = _det(dix, diy, lp[i, 0] - rx, lp[i, 1] - ry)
    return rx, ry


# ---------------------------------------------------------------------------------------------------------
# ORCA lines and the batched kernel.
# ---------------------------------------------------------------------------------------------------------


@njit(cache=True)
def _orca_line(
    px: float,
    py: float,
    vx: float,
    vy: float,
    r: float,
    qx: float,
    qy: float,
    wvx: float,
    wvy: float,
    rq: float,
    inv_tau: float,
    inv_dt: float,
    share: float,
) -> tuple[float, float, float, float]:
    """ORCA line of an agent at (p, v, r) for a neighbour at (q, w, rq): (point x, y, direction x, y)."""
    rel_px = qx - px
    rel_py = qy - py
    rel_vx = vx - wvx
    rel_vy = vy - wvy
    dist2 = rel_px * rel_px + rel_py * rel_py
    comb = r + rq
    comb2 = comb * comb
    if dist2 > comb2:
        # No overlap. w: from the cut-off centre to the relative velocity.
        wx = rel_vx - inv_tau * rel_px
        wy = rel_vy - inv_tau * rel_py
        w2 = wx * wx + wy * wy
        dot1 = wx * rel_px + wy * rel_py
        if dot1 < 0.0 and dot1 * dot1 > comb2 * w2:
            # Closest boundary point on the cut-off circle.
            wl = np.sqrt(w2)
            ux_ = wx / wl
            uy_ = wy / wl
            dx = uy_
            dy = -ux_
            k = comb * inv_tau - wl
            ux = k * ux_
            uy = k * uy_
        else:
            # Closest boundary point on a leg.
            leg = np.sqrt(dist2 - comb2)
            if _det(rel_px, rel_py, wx, wy) > 0.0:
                dx = (rel_px * leg - rel_py * comb) / dist2
                dy = (rel_px * comb + rel_py * leg) / dist2
            else:
                dx = -(rel_px * leg + rel_py * comb) / dist2
                dy = -(-rel_px * comb + rel_py * leg) / dist2
            dot2 = rel_vx * dx + rel_vy * dy
            ux = dot2 * dx - rel_vx
            uy = dot2 * dy - rel_vy
    else:
        # Overlap: leave it within one time step.
        wx = rel_vx - inv_dt * rel_px
        wy = rel_vy - inv_dt * rel_py
        wl = np.sqrt(wx * wx + wy * wy)
        if wl > 0.0:
            ux_ = wx / wl
            uy_ = wy / wl
        else:  # coincident centres with equal velocities: any direction will do
            ux_ = 1.0
            uy_ = 0.0
        dx = uy_
        dy = -ux_
        k = comb * inv_dt - wl
        ux = k * ux_
        uy = k * uy_
    return vx + share * ux, vy + share * uy, dx, dy


@njit(cache=True)
def _orca_kernel(
    pos: np.ndarray,
    vel: np.ndarray,
    radius: np.ndarray,
    pref_vel: np.ndarray,
    max_speed: np.ndarray,
    nb_pos: np.ndarray,
    nb_vel: np.ndarray,
    nb_radius: np.ndarray,
    nb_mask: np.ndarray,
    nb_static: np.ndarray,
    time_horizon: float,
    time_horizon_obst: float,
    time_step: float,
    out: np.ndarray,
    fallback: np.ndarray,
) -> None:
    a_count = pos.shape[0]
    k_count = nb_pos.shape[1]
    lp = np.empty((k_count, 2))
    ld = np.empty((k_count, 2))
    pp = np.empty((k_count, 2))
    pd = np.empty((k_count, 2))
    inv_tau = 1.0 / time_horizon
    inv_tau_o = 1.0 / time_horizon_obst
    inv_dt = 1.0 / time_step
    for a in range(a_count):
        px = pos[a, 0]
        py = pos[a, 1]
        vx = vel[a, 0]
        vy = vel[a, 1]
        r = radius[a]
        n = 0
        # Static (non-reciprocating) neighbours first: they are the hard lines of the 3-D program.
        for k in range(k_count):
            if nb_mask[a, k] and nb_static[a, k]:
                l0, l1, l2, l3 = _orca_line(
                    px, py, vx, vy, r, nb_pos[a, k, 0], nb_pos[a, k, 1], nb_vel[a, k, 0], nb_vel[a, k, 1],
                    nb_radius[a, k], inv_tau_o, inv_dt, 1.0,
                )  # fmt: skip
                lp[n, 0] = l0
                lp[n, 1] = l1
                ld[n, 0] = l2
                ld[n, 1] = l3
                n += 1
        n_hard = n
        for k in range(k_count):
            if nb_mask[a, k] and not nb_static[a, k]:
                l0, l1, l2, l3 = _orca_line(
                    px, py, vx, vy, r, nb_pos[a, k, 0], nb_pos[a, k, 1], nb_vel[a, k, 0], nb_vel[a, k, 1],
                    nb_radius[a, k], inv_tau, inv_dt, 0.5,
                )  # fmt: skip
                lp[n, 0] = l0
                lp[n, 1] = l1
                ld[n, 0] = l2
                ld[n, 1] = l3
                n += 1
        ms = max_speed[a]
        cnt, rx, ry = lp2(lp, ld, n, ms, pref_vel[a, 0], pref_vel[a, 1], False)
        fallback[a] = cnt < n
        if cnt < n:
            rx, ry = lp3(lp, ld, n, n_hard, cnt, ms, rx, ry, pp, pd)
        out[a, 0] = rx
        out[a, 1] = ry


def orca_velocities(
    pos: np.ndarray,
    vel: np.ndarray,
    radius: np.ndarray,
    pref_vel: np.ndarray,
    max_speed: np.ndarray | float,
    nb_pos: np.ndarray,
    nb_vel: np.ndarray,
    nb_radius: np.ndarray,
    nb_mask: np.ndarray,
    nb_static: np.ndarray | None = None,
    time_horizon: float = 5.0,
    time_horizon_obst: float = 2.0,
    time_step: float = DT,
    return_fallback: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """ORCA velocities for a batch of A agents with up to K neighbours each.

    Args:
        pos: (A, 2) positions, m.
        vel: (A, 2) current velocities, m/s.
        radius: (A,) radii, m (> 0).
        pref_vel: (A, 2) preferred velocities, m/s.
        max_speed: (A,) or scalar, m/s (>= 0): the admissible velocities are ``|v| <= max_speed``.
        nb_pos: (A, K, 2) neighbour positions, m; nb_vel (A, K, 2) their velocities, m/s;
            nb_radius (A, K) their radii, m.
        nb_mask: (A, K) bool, True where the slot holds a neighbour. Order matters only in degenerate
            ties; RVO2 uses nearest first.
        nb_static: (A, K) bool, True for non-reciprocating neighbours (obstacles): full responsibility and
            ``time_horizon_obst``. None means none.
        time_horizon: s (> 0), agent-agent horizon.
        time_horizon_obst: s (> 0), horizon for static neighbours.
        time_step: s (> 0), used for the cut-off of overlapping pairs.
        return_fallback: also return (A,) bool, True where the ORCA region was empty and the 3-D
            program chose the velocity.

    Returns:
        (A, 2) new velocities, m/s, each with ``|v| <= max_speed`` (up to rounding); with
        ``return_fallback`` the pair (velocities, fallback).
    """
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    a_count = pos.shape[0]
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"pos must be (A, 2), got {pos.shape}")
    vel = np.ascontiguousarray(vel, dtype=np.float64).reshape(a_count, 2)
    radius = np.ascontiguousarray(np.broadcast_to(radius, (a_count,)), dtype=np.float64)
    pref_vel = np.ascontiguousarray(pref_vel, dtype=np.float64).reshape(a_count, 2)
    max_speed = np.ascontiguousarray(np.broadcast_to(max_speed, (a_count,)), dtype=np.float64)
    nb_pos = np.ascontiguousarray(nb_pos, dtype=np.float64)
    if nb_pos.ndim != 3 or nb_pos.shape[0] != a_count or nb_pos.shape[2] != 2:
        raise ValueError(f"nb_pos must be (A, K, 2), got {nb_pos.shape}")
    k_count = nb_pos.shape[1]
    nb_vel = np.ascontiguousarray(nb_vel, dtype=np.float64).reshape(a_count, k_count, 2)
    nb_radius = np.ascontiguousarray(nb_radius, dtype=np.float64).reshape(a_count, k_count)
    nb_mask = np.ascontiguousarray(nb_mask, dtype=np.bool_).reshape(a_count, k_count)
    if nb_static is None:
        nb_static = np.zeros((a_count, k_count), dtype=np.bool_)
    else:
        nb_static = np.ascontiguousarray(nb_static, dtype=np.bool_).reshape(a_count, k_count)
    if not (time_horizon > 0.0 and time_horizon_obst > 0.0 and time_step > 0.0):
        raise ValueError("time_horizon, time_horizon_obst and time_step must be > 0")
    out = np.empty((a_count, 2), dtype=np.float64)
    fallback = np.empty(a_count, dtype=np.bool_)
    _orca_kernel(
        pos, vel, radius, pref_vel, max_speed, nb_pos, nb_vel, nb_radius, nb_mask, nb_static,
        float(time_horizon), float(time_horizon_obst), float(time_step), out, fallback,
    )  # fmt: skip
    if return_fallback:
        return out, fallback
    return out


def goal_velocity(pos: np.ndarray, goal: np.ndarray, v_pref: np.ndarray, dt: float = DT) -> np.ndarray:
    """Preferred velocity towards the goal: speed ``min(v_pref, |g - p| / dt)``, (A, 2) m/s.

    At full speed while farther than one step; closer than ``v_pref * dt`` it is the velocity that lands
    exactly on the goal in one step (zero at the goal).
    """
    d = np.asarray(goal, dtype=np.float64) - np.asarray(pos, dtype=np.float64)
    dist = np.hypot(d[..., 0], d[..., 1])
    speed = np.minimum(v_pref, dist / dt)
    scale = np.divide(speed, dist, out=np.zeros_like(dist), where=dist > 1e-12)
    return d * scale[..., None]


class OrcaPolicy(Policy):
    """ORCA behind the common policy interface (name ``"orca"``).

    Preferred velocity: :func:`goal_velocity` (``v_pref`` towards the goal, landing on it exactly when
    closer than one step), plus an optional tiny random perturbation (uniform direction, magnitude uniform
    in ``[0, perturb]``; RVO2's own examples use 1e-4 m/s) that breaks the symmetry of exact scenarios.
    The perturbation comes from a ``numpy.random.Generator`` seeded by :meth:`reset` (seed 0 until then),
    so runs are deterministic. The maximum speed is the agent's ``v_pref``.

    Neighbours are the observation's (nearest first, at most K within sensing range). Obstacles
    (``nb_is_agent`` False) are static: full responsibility and ``time_horizon_obst``. Agents whose
    observed speed is below ``stopped_speed`` (arrived or collided agents, which the world freezes, but also
    an agent turning in place this tick) are treated as static too when ``stopped_as_static`` is True
    (default): a frozen agent does not reciprocate, so taking half the responsibility for it is unsafe.
    Set it to False for the textbook behaviour (every agent reciprocal); on our jittered circles that
    made 4-agent (and all 20-agent) circles deadlock, 10-agent ones half arrive.

    Args:
        time_horizon: s (> 0), default 5 s. Measured on jittered circles (r 0.5, our engine): with 5 s the
            agents of a 20-agent circle jam in a ring and none arrive (4, 6, 10 agents: all arrive; 30: 76 %);
            with 10 s (RVO2's own circle example) all arrive at 4 to 30 agents, but swaps do slightly
            worse (94-97 % at 10-30 agents instead of 100 %).
        time_horizon_obst: s (> 0), default 2 s: obstacles only constrain velocities that would hit them
            within 2 s, so agents can pass close to obstacles at full speed and are not slowed from afar.
        perturb: m/s (>= 0), magnitude bound of the preferred-velocity perturbation, default 1e-4.
        stopped_as_static: bool, see above.
        stopped_speed: m/s (>= 0), default 1e-3.
        radius_margin: m (>= 0), added to the agent's own radius in its ORCA computation (so to every
            combined radius), default 0.1 m (one step at 1 m/s). The unicycle does not always execute the
            ORCA velocity (a turn above pi/6 is made in place at speed 0) and the 3-D fallback accepts
            small violations; without a margin the resulting overlaps of a few millimetres count as
            collisions. Jittered circles of 10/20/30 agents (r 0.5, our engine, 6 trials): margin 0 gave
            47 %/15 %/86 % of agents colliding, 0.1 gave none. Use 0 for the textbook algorithm.
        dt: s, the simulation step (cut-off for overlaps and the goal landing rule), default ``DT``.
    """

    name = "orca"
    communicates = False

    def __init__(
        self,
        time_horizon: float = 5.0,
        time_horizon_obst: float = 2.0,
        perturb: float = 1e-4,
        stopped_as_static: bool = True,
        stopped_speed: float = 1e-3,
        radius_margin: float = 0.1,
        dt: float = DT,
    ) -> None:
        if radius_margin < 0.0:
            raise ValueError("radius_margin must be >= 0")
        if time_horizon <= 0.0 or time_horizon_obst <= 0.0 or dt <= 0.0:
            raise ValueError("time horizons and dt must be > 0")
        if perturb < 0.0 or stopped_speed < 0.0:
            raise ValueError("perturb and stopped_speed must be >= 0")
        self.time_horizon = float(time_horizon)
        self.time_horizon_obst = float(time_horizon_obst)
        self.perturb = float(perturb)
        self.stopped_as_static = bool(stopped_as_static)
        self.stopped_speed = float(stopped_speed)
        self.radius_margin = float(radius_margin)
        self.dt = float(dt)
        self._rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    @property
    def rng_state(self) -> dict:
        """State of the perturbation generator, so a resumed run (the imitation warm start) draws on exactly."""
        return self._rng.bit_generator.state

    @rng_state.setter
    def rng_state(self, state: dict) -> None:
        self._rng.bit_generator.state = state

    def preferred_velocities(self, obs: Observation) -> np.ndarray:
        """(A, 2) preferred velocities, m/s, perturbed (draws from the policy's generator)."""
        pref = goal_velocity(obs.pos, obs.goal, obs.v_pref, self.dt)
        if self.perturb > 0.0:
            n = obs.n
            ang = self._rng.uniform(0.0, 2.0 * np.pi, n)
            mag = self._rng.uniform(0.0, self.perturb, n)
            pref = pref + np.stack([mag * np.cos(ang), mag * np.sin(ang)], axis=-1)
        return pref

    def static_mask(self, obs: Observation) -> np.ndarray:
        """(A, K) bool: neighbours treated as non-reciprocating."""
        static = ~np.asarray(obs.nb_is_agent, dtype=bool)
        if self.stopped_as_static:
            speed = np.hypot(obs.nb_vel[..., 0], obs.nb_vel[..., 1])
            static = static | (speed < self.stopped_speed)
        return static & np.asarray(obs.nb_mask, dtype=bool)

    def velocities(self, obs: Observation) -> np.ndarray:
        """(A, 2) raw ORCA velocities, m/s (|v| <= v_pref), before the unicycle conversion."""
        return orca_velocities(
            obs.pos, obs.vel, obs.radius + self.radius_margin, self.preferred_velocities(obs), obs.v_pref,
            obs.nb_pos, obs.nb_vel, obs.nb_radius, obs.nb_mask, self.static_mask(obs),
            self.time_horizon, self.time_horizon_obst, self.dt,
        )  # fmt: skip

    def act(self, obs: Observation, lookup: IntentLookup | None = None) -> PolicyOutput:
        v = self.velocities(obs)
        speed, dpsi = velocity_to_command(v, obs.heading, obs.v_pref)
        return PolicyOutput(speed=speed, dpsi=dpsi)
