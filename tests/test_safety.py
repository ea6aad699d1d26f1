"""The safety layer (dmca/agent/safety.py): unsafe commands turned away, safe ones kept, the engine and the
agent node agree, and a fleet over Zenoh runs with it on."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dmca.agent.node import AgentNode, NodeConfig, observation_from_sense
from dmca.agent.observation import Observation
from dmca.agent.onnx_policy import OnnxDmcaPolicy
from dmca.agent.policy import IntentLookup, Policy, PolicyOutput
from dmca.agent.safety import KEPT, NONE_SAFE, ORCA, SafePolicy, SafetyLayer, SafetySpec, make_safety
from dmca.agent.straight import StraightPolicy
from dmca.deploy.launch import CHILD_ENV, default_model
from dmca.evaluation.policies import make_policy, parse_policy
from dmca.protocol import Sense
from dmca.sim_world.dynamics import ACTIONS, unicycle_step
from dmca.sim_world.engine import BatchedEngine, run_episodes
from dmca.sim_world.metrics import episode_metrics
from dmca.sim_world.scenario import Scenario
from dmca.sim_world.scenarios import build


def one_robot(pos, heading, goal, nb_pos, nb_vel, nb_radius, radius=0.3, v_pref=1.0,
              is_agent=None) -> Observation:
    k = len(nb_pos)
    return Observation(
        pos=np.array([pos], float), vel=np.zeros((1, 2)), heading=np.array([heading], float),
        radius=np.array([radius], float), v_pref=np.array([v_pref], float), goal=np.array([goal], float),
        nb_pos=np.array([nb_pos], float).reshape(1, k, 2), nb_vel=np.array([nb_vel], float).reshape(1, k, 2),
        nb_radius=np.array([nb_radius], float).reshape(1, k),
        nb_is_agent=np.array([is_agent if is_agent is not None else [True] * k], bool).reshape(1, k),
        nb_id=np.arange(k, dtype=np.int64)[None], nb_mask=np.ones((1, k), bool),
    )  # fmt: skip


def min_gap_over(layer: SafetyLayer, obs: Observation, speed: float, dpsi: float) -> float:
    """Smallest centre distance minus radii over the horizon, the robot holding the command's velocity."""
    _, _, v = unicycle_step(obs.pos[0], obs.heading[0], speed, dpsi)
    t = np.linspace(0.0, layer.spec.horizon, 401)[:, None]
    own = obs.pos[0] + v * t
    gaps = [np.hypot(*(obs.nb_pos[0, k] + obs.nb_vel[0, k] * t - own).T) - obs.radius[0] - obs.nb_radius[0, k]
            for k in range(obs.k)]
    return float(np.min(gaps))


def test_head_on_pair_is_turned_away() -> None:
    layer = SafetyLayer()
    # robot at the origin heading +x at its goal; another robot 3.5 m ahead coming straight at it
    obs = one_robot((0, 0), 0.0, (8, 0), [(3.5, 0.0)], [(-1.0, 0.0)], [0.3])
    proposed_speed, proposed_dpsi = 1.0, 0.0  # straight at it: hit within 1.5 s
    assert layer.choose(obs, np.array([1.0]), np.array([0.0]))[2][0] in (ORCA, *range(11))
    assert min_gap_over(layer, obs, proposed_speed, proposed_dpsi) < 0
    assert not layer.is_safe(obs, np.array([proposed_speed]), np.array([proposed_dpsi]))[0]
    out = layer.apply(obs, PolicyOutput(speed=np.array([proposed_speed]), dpsi=np.array([proposed_dpsi]),
                                        action=np.array([2])))
    assert out.overridden[0]
    assert min_gap_over(layer, obs, out.speed[0], out.dpsi[0]) >= layer.spec.margin - 1e-9
    # handover="never": the nearest safe action, a turn to the right (negative heading change)
    near = SafetyLayer(SafetySpec(handover="never")).apply(
        obs, PolicyOutput(speed=np.array([1.0]), dpsi=np.array([0.0]), action=np.array([2])))
    assert near.overridden[0] and not near.fallback[0]
    assert near.dpsi[0] < 0 and near.action[0] in range(11)
    assert ACTIONS[near.action[0], 1] == near.dpsi[0]


def test_crossing_pair_is_turned_away() -> None:
    layer = SafetyLayer()
    # a robot crossing from the left at 90 degrees, timed to meet us at (2, 0)
    obs = one_robot((0, 0), 0.0, (8, 0), [(2.0, -2.0)], [(0.0, 1.0)], [0.4])
    assert min_gap_over(layer, obs, 1.0, 0.0) < 0
    out = layer.apply(obs, PolicyOutput(speed=np.array([1.0]), dpsi=np.array([0.0])))
    assert out.overridden[0]
    assert min_gap_over(layer, obs, out.speed[0], out.dpsi[0]) >= 0.0


def test_safe_command_is_kept_and_goal_stops_the_check() -> None:
    layer = SafetyLayer()
    # a robot 3 m to the side, moving parallel: nothing to do
    obs = one_robot((0, 0), 0.0, (8, 0), [(0.0, 3.0)], [(1.0, 0.0)], [0.3])
    out = layer.apply(obs, PolicyOutput(speed=np.array([1.0]), dpsi=np.array([0.0]), action=np.array([2])))
    assert not out.overridden[0] and out.speed[0] == 1.0 and out.action[0] == 2
    # a robot parked just beyond our goal: we stop at the goal first, so driving on is safe
    parked = one_robot((0, 0), 0.0, (1.0, 0), [(1.9, 0.0)], [(0.0, 0.0)], [0.3])
    assert layer.is_safe(parked, np.array([1.0]), np.array([0.0]))[0]
    # the same robot parked without our goal in between: unsafe
    far_goal = one_robot((0, 0), 0.0, (5.0, 0), [(1.9, 0.0)], [(0.0, 0.0)], [0.3])
    assert not layer.is_safe(far_goal, np.array([1.0]), np.array([0.0]))[0]


def test_static_obstacle_and_walled_in_robot() -> None:
    layer = SafetyLayer()
    obs = one_robot((0, 0), 0.0, (8, 0), [(1.5, 0.0)], [(0.0, 0.0)], [1.0], is_agent=[False])
    out = layer.apply(obs, PolicyOutput(speed=np.array([1.0]), dpsi=np.array([0.0])))
    assert out.overridden[0] and min_gap_over(layer, obs, out.speed[0], out.dpsi[0]) >= 0.0
    # closed in by robots driving at it from every side: nothing passes, ORCA drives (NONE_SAFE)
    ang = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang)], 1) * 1.0
    boxed = one_robot((0, 0), 0.0, (8, 0), ring, -ring, [0.3] * 8)
    speed, dpsi, how = layer.choose(boxed, np.array([1.0]), np.array([0.0]))
    assert how[0] == NONE_SAFE
    assert np.isfinite(speed[0]) and 0.0 <= speed[0] <= 1.0


def test_batched_equals_one_by_one_and_is_deterministic() -> None:
    rng = np.random.default_rng(3)
    A, K = 200, 6
    obs = Observation(
        pos=rng.uniform(-1, 1, (A, 2)), vel=rng.uniform(-1, 1, (A, 2)), heading=rng.uniform(-3, 3, A),
        radius=rng.uniform(0.2, 0.5, A), v_pref=rng.uniform(0.5, 1.5, A), goal=rng.uniform(-8, 8, (A, 2)),
        nb_pos=rng.uniform(-4, 4, (A, K, 2)), nb_vel=rng.uniform(-1.5, 1.5, (A, K, 2)),
        nb_radius=rng.uniform(0.2, 0.5, (A, K)), nb_is_agent=rng.random((A, K)) < 0.8,
        nb_id=np.tile(np.arange(K), (A, 1)), nb_mask=rng.random((A, K)) < 0.8,
    )  # fmt: skip
    obs.nb_vel[~obs.nb_is_agent] = 0.0
    a = rng.integers(0, 11, A)
    prop = PolicyOutput(speed=ACTIONS[a, 0] * obs.v_pref, dpsi=ACTIONS[a, 1], action=a)
    layer = SafetyLayer()
    batch = layer.apply(obs, prop)
    again = layer.apply(obs, prop)
    assert np.array_equal(batch.speed, again.speed) and np.array_equal(batch.dpsi, again.dpsi)
    for i in range(A):
        one = layer.apply(obs.take(np.array([i])), PolicyOutput(speed=prop.speed[i:i + 1],
                                                                dpsi=prop.dpsi[i:i + 1], action=a[i:i + 1]))
        assert one.speed[0] == batch.speed[i] and one.dpsi[0] == batch.dpsi[i]
        assert one.overridden[0] == batch.overridden[i] and one.fallback[0] == batch.fallback[i]
    # every kind of choice occurs on this mix, and each kind is what its flags say
    how = layer.choose(obs, prop.speed, prop.dpsi)[2]
    assert (how == KEPT).any() and (how == ORCA).any() and (how >= 0).any()
    assert np.array_equal(batch.overridden, how != KEPT)
    assert np.array_equal(batch.fallback, (how == ORCA) | (how == NONE_SAFE))


def test_spec_and_mode_are_checked() -> None:
    for bad in ({"horizon": 0.0}, {"horizon": float("nan")}, {"margin": -0.1}, {"speed_weight": 0.0},
                {"handover": "left"}):
        with pytest.raises(ValueError):
            SafetySpec(**bad)
    assert make_safety("none") is None
    assert isinstance(make_safety("orca"), SafetyLayer)
    with pytest.raises(ValueError):
        make_safety("on")


def straight_into_each_other() -> list[Scenario]:
    """Two robots swapping head-on and two crossing at right angles: a goal-seeker collides in both."""
    swap = Scenario.make("headon", np.array([[-4.0, 0.0], [4.0, 0.0]]), np.array([[4.0, 0.0], [-4.0, 0.0]]), 0.3)
    cross = Scenario.make("cross", np.array([[-4.0, 0.0], [0.0, -4.0]]), np.array([[4.0, 0.0], [0.0, 4.0]]),
                          0.3)
    return [swap, cross]


def test_engine_with_the_layer_turns_collisions_into_arrivals() -> None:
    raw = episode_metrics(run_episodes(straight_into_each_other(), StraightPolicy(), seed=0))
    assert raw.collision_rate == 1.0
    recs = run_episodes(straight_into_each_other(), SafePolicy(StraightPolicy()), seed=0)
    safe = episode_metrics(recs)
    assert safe.collision_rate == 0.0 and safe.success_rate == 1.0
    assert safe.overrides_per_1000 is not None and safe.overrides_per_1000 > 0
    assert all(r.n_overrides is not None and r.n_overrides.sum() > 0 for r in recs)
    assert raw.overrides_per_1000 is None


def test_policy_registry_suffix() -> None:
    spec = parse_policy("dmca+none+safe")
    assert spec.base == "dmca" and spec.link_rule == "none" and spec.safety
    assert parse_policy("orca+safe").safety and not parse_policy("dmca").safety
    p = make_policy("straight+safe")
    assert isinstance(p, SafePolicy) and p.name == "straight+safe"


class PerAgent(Policy):
    """One row at a time, as one agent process per robot decides."""

    def __init__(self, policy: Policy) -> None:
        self.policy, self.communicates, self.name = policy, policy.communicates, policy.name

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)

    def act(self, obs: Observation, lookup: IntentLookup | None = None) -> PolicyOutput:
        outs = [self.policy.act(obs.take(np.array([r])), lookup) for r in range(obs.n)]
        fields = ("speed", "dpsi", "action", "links", "link_ids", "asked", "overridden", "fallback")
        return PolicyOutput(**{f: None if getattr(outs[0], f) is None else np.concatenate([getattr(o, f) for o in outs])
                               for f in fields})  # fmt: skip


def test_agent_node_and_engine_apply_the_same_layer() -> None:
    """The node's decision (from a Sense message) and the engine's SafePolicy give the same command."""
    scen = build("crossing", n=8, trial=2)
    engine = BatchedEngine([scen])
    policy = SafePolicy(OnnxDmcaPolicy(default_model(), link_rule="none", threads=1))
    node = AgentNode(NodeConfig(id=0, fleet="safety-parity", comm="none", safety="orca"))
    node.board = None  # no session: with comm none the decision asks nobody
    compared = overrides = 0
    for _ in range(60):
        rows, out = engine.decide(policy)
        obs = engine.observation
        for r, row in enumerate(rows[:4]):
            o = obs.take(np.array([row]))
            nb = o.nb_mask[0]
            s = Sense(id=int(row), tick=engine.t, time=engine.t * 0.1, pos=tuple(o.pos[0]), vel=tuple(o.vel[0]),
                      heading=float(o.heading[0]), radius=float(o.radius[0]),
                      n_id=[int(x) for x in o.nb_id[0][nb]],
                      n_kind=["agent" if a else "obstacle" for a in o.nb_is_agent[0][nb]],
                      n_pos=o.nb_pos[0][nb].tolist(), n_vel=o.nb_vel[0][nb].tolist(),
                      n_heading=[0.0] * int(nb.sum()), n_radius=o.nb_radius[0][nb].tolist())  # fmt: skip
            node._mission = type("M", (), {"goal": tuple(o.goal[0]), "v_pref": float(o.v_pref[0])})()
            node.id = int(row)
            assert np.array_equal(observation_from_sense(s, tuple(o.goal[0]), float(o.v_pref[0]), node.k_min).pos,
                                  o.pos)
            cmd = node.decide(s)
            assert cmd.speed == pytest.approx(max(float(out.speed[r]), 0.0), abs=0.0)
            assert cmd.dpsi == float(out.dpsi[r])
            assert cmd.safety_override == bool(out.overridden[r])
            assert cmd.safety_fallback == bool(out.fallback[r])
            compared += 1
            overrides += int(cmd.safety_override)
        engine.apply(rows, out.speed, out.dpsi, out)
        if engine.done:
            break
    assert compared > 100
    assert overrides > 0, "the crossing should make the layer act at least once"


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_fleet_over_zenoh_with_the_layer(tmp_path: Path) -> None:
    """Straight-to-goal robots on a head-on swap: without the layer they collide, with it they all arrive,
    and the world's summary counts the overrides the robots reported."""
    scen = tmp_path / "headon.json"
    scen.write_text(json.dumps({"name": "headon", "max_steps": 300, "agents": [
        {"start": [-4, 0], "goal": [4, 0], "radius": 0.3}, {"start": [4, 0.05], "goal": [-4, 0.05], "radius": 0.3},
        {"start": [0, -4], "goal": [0, 4], "radius": 0.3}, {"start": [0.1, 4], "goal": [0.1, -4], "radius": 0.3}]}))

    def launch(safety: str, out: Path) -> dict:
        argv = [sys.executable, "-m", "dmca.deploy.cli", "launch", "--scenario", str(scen), "--policy", "straight",
                "--safety", safety, "--out", str(out), "--fleet", f"safety-{safety}", "--progress-every", "1000"]
        p = subprocess.run(argv, capture_output=True, text=True, timeout=200, env={**os.environ, **CHILD_ENV})
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
        return json.loads((out / "summary.json").read_text())

    on = launch("orca", tmp_path / "on")
    assert on["collision_rate"] == 0.0 and on["success_rate"] == 1.0
    assert on["safety"]["mode"] == "orca" and on["safety"]["overrides"] > 0
    assert on["safety"]["overrides"] == sum(a["safety_overrides"] for a in on["per_agent"])
    off = launch("none", tmp_path / "off")
    assert off["collision_rate"] > 0.0
    assert off["safety"]["mode"] == "none" and off["safety"]["overrides"] == 0
