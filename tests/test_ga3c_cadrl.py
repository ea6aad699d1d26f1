"""The published GA3C-CADRL as policy ``ga3c-cadrl``: fidelity to the original network (recorded once by
``scripts/convert_ga3c_cadrl.py`` from the TensorFlow checkpoint in gym-collision-avoidance), its observation,
its actions, the registries, and a run in the engine. Real ONNX, no mocks."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from dmca.agent.ga3c_cadrl import MAX_OTHERS, MODEL_PATH, OBS_LENGTH, Ga3cCadrlPolicy, ga3c_observation
from dmca.agent.observation import Observation
from dmca.errors import UserError
from dmca.sim_world.dynamics import ACTIONS
from dmca.sim_world.engine import run_episodes
from dmca.sim_world.metrics import agent_outcomes
from dmca.sim_world.scenarios import build

DATA = Path(__file__).resolve().parent / "data" / "ga3c_cadrl"


@pytest.fixture(scope="module")
def policy() -> Ga3cCadrlPolicy:
    return Ga3cCadrlPolicy()


@pytest.fixture(scope="module")
def states() -> dict[str, np.ndarray]:
    with np.load(DATA / "states.npz", allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


def _recorded_observation(d: dict[str, np.ndarray]) -> Observation:
    """The recorded world states (every other agent in the package's simulator) as our Observation."""
    mask = d["all_mask"]
    k = mask.shape[1]
    return Observation(
        pos=d["pos"], vel=d["vel"], heading=d["heading"], radius=d["radius"], v_pref=d["v_pref"], goal=d["goal"],
        nb_pos=d["all_pos"], nb_vel=d["all_vel"], nb_radius=d["all_radius"], nb_is_agent=mask.copy(),
        nb_id=np.where(mask, np.arange(k)[None, :], -1), nb_mask=mask,
    )


def _obs(pos, heading, goal, nb_pos, nb_vel=None, nb_radius=None, radius=0.5, v_pref=1.0, nb_mask=None,
         nb_is_agent=None) -> Observation:
    nb_pos = np.asarray(nb_pos, float).reshape(1, -1, 2)
    k = nb_pos.shape[1]
    return Observation(
        pos=np.array([pos], float), vel=np.zeros((1, 2)), heading=np.array([heading], float),
        radius=np.array([radius], float), v_pref=np.array([v_pref], float), goal=np.array([goal], float),
        nb_pos=nb_pos,
        nb_vel=np.zeros((1, k, 2)) if nb_vel is None else np.asarray(nb_vel, float).reshape(1, k, 2),
        nb_radius=np.full((1, k), 0.5) if nb_radius is None else np.asarray(nb_radius, float).reshape(1, k),
        nb_is_agent=np.ones((1, k), bool) if nb_is_agent is None else np.asarray(nb_is_agent).reshape(1, k),
        nb_id=np.arange(k)[None, :], nb_mask=np.ones((1, k), bool) if nb_mask is None else
        np.asarray(nb_mask).reshape(1, k),
    )


# --- fidelity to the original network ----------------------------------------------------------------------


def test_recorded_states_are_enough_and_varied(states) -> None:
    n = states["x"][:, 0]
    assert len(n) >= 200
    assert n.min() < 10 and n.max() == MAX_OTHERS  # small crowds and the full 19-agent sequence
    assert len(set(states["scenario"].tolist())) >= 5


def test_feature_builder_reproduces_the_package_observation(states) -> None:
    x = ga3c_observation(_recorded_observation(states))
    assert x.shape == (len(states["x"]), OBS_LENGTH)
    np.testing.assert_allclose(x, states["x"], rtol=0, atol=1e-9)


def test_action_agreement_with_the_original_network(policy, states) -> None:
    out = policy.act(_recorded_observation(states))
    agreement = float(np.mean(out.action == states["action"]))
    assert agreement >= 0.99, agreement


def test_onnx_graph_equals_the_tf_network_on_synthetic_inputs(policy, states) -> None:
    """Every sequence length 0..19, the same probabilities as TensorFlow to float32 precision."""
    xs = states["x_synth"]
    assert set(xs[:, 0].astype(int)) == set(range(MAX_OTHERS + 1))
    probs = policy.session.run(["probs"], {"x": xs.astype(np.float32)})[0]
    np.testing.assert_allclose(probs, states["probs_synth"], atol=1e-4)
    assert np.mean(probs.argmax(1) == states["probs_synth"].argmax(1)) >= 0.99


# --- the observation ----------------------------------------------------------------------------------------


def test_ego_frame_and_host_state() -> None:
    # agent at (1, 1) facing +y, goal at (1, 4): 3 m ahead; ego x = world +y, heading_ego 0
    x = ga3c_observation(_obs((1.0, 1.0), np.pi / 2, (1.0, 4.0), [(0.0, 3.0)], nb_vel=[(0.5, -1.0)],
                              nb_radius=[0.3], radius=0.4, v_pref=1.3))[0]
    np.testing.assert_allclose(x[:5], [1, 3.0, 0.0, 1.3, 0.4], atol=1e-12)
    gap = np.hypot(1.0, 2.0) - 0.7
    # neighbour 2 m ahead and 1 m to the right (ego y = -1), moving back (-1) and to the right (-0.5)
    np.testing.assert_allclose(x[5:12], [2.0, 1.0, -1.0, -0.5, 0.3, 0.7, gap], atol=1e-12)
    assert not x[12:].any()


def test_heading_wraps_like_the_package() -> None:
    x = ga3c_observation(_obs((0.0, 0.0), np.pi, (1.0, 0.0), [(5.0, 5.0)]))[0]
    assert x[2] == pytest.approx(-np.pi)  # util.wrap gives [-pi, pi)


def test_closest_last_and_at_most_19() -> None:
    # 25 neighbours on the +x axis at 2, 3, ..., 26 m: the 19 nearest are kept, fed farthest first
    nb = [(2.0 + i, 0.0) for i in range(25)]
    order = np.random.default_rng(0).permutation(25)
    x = ga3c_observation(_obs((0.0, 0.0), 0.0, (50.0, 0.0), [nb[i] for i in order]))[0]
    assert x[0] == MAX_OTHERS
    p_par = x[5:].reshape(MAX_OTHERS, 7)[:, 0]
    np.testing.assert_allclose(p_par, np.arange(20.0, 1.0, -1.0))


def test_ties_in_rounded_gap_break_by_lateral_position() -> None:
    # two neighbours at the same distance, left (+y) and right (-y): right first, as sorted(..., p_orth)
    x = ga3c_observation(_obs((0.0, 0.0), 0.0, (10.0, 0.0), [(3.0, 2.0), (3.0, -2.0)]))[0]
    assert x[0] == 2
    assert x[6] == pytest.approx(-2.0) and x[13] == pytest.approx(2.0)


def test_masked_slots_and_obstacles() -> None:
    """Padding is ignored whatever it holds; an obstacle is seen like a standing agent."""
    base = ga3c_observation(_obs((0.0, 0.0), 0.0, (10.0, 0.0), [(3.0, 1.0)], nb_is_agent=[False]))
    padded = ga3c_observation(_obs((0.0, 0.0), 0.0, (10.0, 0.0), [(3.0, 1.0), (0.1, 0.0)],
                                   nb_vel=[(0.0, 0.0), (9.0, 9.0)], nb_mask=[True, False],
                                   nb_is_agent=[False, True]))
    np.testing.assert_array_equal(base, padded)
    assert base[0, 0] == 1


def test_no_neighbours_and_empty_batch(policy) -> None:
    obs = _obs((0.0, 0.0), 0.0, (5.0, 0.0), [(0.0, 0.0)], nb_mask=[False])
    out = policy.act(obs)
    assert ga3c_observation(obs)[0, 0] == 0
    assert out.action[0] == 2 and out.speed[0] == 1.0 and out.dpsi[0] == 0.0  # alone, facing the goal: straight
    empty = policy.act(obs.take(np.zeros(0, dtype=np.int64)))
    assert empty.speed.shape == (0,) and empty.action.shape == (0,)


def test_turns_toward_a_goal_behind() -> None:
    obs = _obs((0.0, 0.0), 0.0, (0.0, 5.0), [(0.0, 0.0)], nb_mask=[False])  # goal 90 deg to the left
    out = Ga3cCadrlPolicy().act(obs)
    assert out.dpsi[0] > 0.0


# --- the actions, the card --------------------------------------------------------------------------------


def test_action_table_is_the_package_table() -> None:
    card = json.loads(MODEL_PATH.with_suffix(".json").read_text())
    np.testing.assert_allclose(np.array(card["actions"]["table"]), ACTIONS, atol=1e-12)


def test_card_names_source_licence_checkpoint_and_hash() -> None:
    card = json.loads(MODEL_PATH.with_suffix(".json").read_text())
    assert card["licence"].startswith("MIT")
    assert card["source"]["checkpoint_name"] == "network_01900000" and "IROS18" in card["source"]["checkpoint_file"]
    assert card["graph"]["sha256"] == hashlib.sha256(MODEL_PATH.read_bytes()).hexdigest()
    assert card["fidelity"]["onnx_vs_tf_action_agreement"] >= 0.99


def test_tampered_model_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "ga3c-cadrl.onnx"
    bad.write_bytes(MODEL_PATH.read_bytes()[:-1] + b"\0")
    (tmp_path / "ga3c-cadrl.json").write_text(MODEL_PATH.with_suffix(".json").read_text())
    with pytest.raises(UserError, match="sha256"):
        Ga3cCadrlPolicy(bad)
    with pytest.raises(UserError, match="not found"):
        Ga3cCadrlPolicy(tmp_path / "missing.onnx")


# --- in the engine and the registries ----------------------------------------------------------------------


def test_runs_circle_and_swap_to_completion_in_the_engine(policy) -> None:
    scens = [build("circle", n=6, radius=0.5, trial=0), build("swap", n=4, radius=0.5, trial=1)]
    recs = run_episodes(scens, policy, seed=0)
    for rec in recs:
        assert list(agent_outcomes(rec)) == ["goal"] * rec.n_agents
        assert rec.goal_step.max() < 200  # about 10 m at 1 m/s: well before the 500-step limit


def test_registered_for_dmca_eval() -> None:
    from dmca.evaluation.policies import make_policy, parse_policies, parse_policy

    spec = parse_policy("ga3c-cadrl")
    assert not spec.learned and spec.link_rule is None
    assert isinstance(make_policy(spec), Ga3cCadrlPolicy)
    assert [s.label for s in parse_policies("orca,ga3c-cadrl")] == ["orca", "ga3c-cadrl"]
    with pytest.raises(UserError, match="takes no link rule"):
        parse_policy("ga3c-cadrl+broadcast")


def test_registered_for_the_agent_node() -> None:
    from dmca.agent.node import NodeConfig, make_policy

    pol, comm = make_policy(NodeConfig(id=3, policy="ga3c-cadrl", comm="none"))
    assert isinstance(pol, Ga3cCadrlPolicy) and comm == "none" and not pol.communicates


def test_dmca_eval_runs_ga3c_cadrl(tmp_path: Path) -> None:
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    args = ["--scenario", "circle", "--agents", "4", "--radius", "0.5", "--policies", "ga3c-cadrl", "--trials", "2",
            "--no-plots", "--out", str(tmp_path)]
    r = subprocess.run([sys.executable, "-m", "dmca.deploy.cli", "eval", *args], cwd=root, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rows = json.loads((tmp_path / "results.json").read_text())
    assert rows[0]["policy"] == "ga3c-cadrl" and rows[0]["success_rate"] == 1.0
    bad = subprocess.run([sys.executable, "-m", "dmca.deploy.cli", "eval", "--scenario", "circle", "--policies",
                          "ga3c-cadrl+none", "--out", str(tmp_path / "bad")], cwd=root, capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("name", ["circle_r0.5_n10", "random_n10_layout0"])
def test_engine_reproduces_the_package_simulator_trajectory(policy, name) -> None:
    """Exact layouts (no jitter), the package's sensing (every agent, at most 19): our engine with the converted
    network retraces gym-collision-avoidance's own run with the TF network (recorded by
    scripts/ga3c_cadrl_trajectories.py) to float32 precision, every agent, every step."""
    from dmca.sim_world.scenario_io import load_scenario
    from dmca.sim_world.sensing import SensingSpec

    with np.load(DATA / "peer_trajectories.npz") as d:
        theirs, goal = d[f"{name}/pos"], d[f"{name}/goal"]
    rec = run_episodes([load_scenario(DATA / f"{name}.json")], policy, seed=0,
                       sensing=SensingSpec(radius=1000.0, max_neighbors=MAX_OTHERS))[0]
    mine = np.asarray(rec.positions)
    assert mine.shape == theirs.shape  # the same number of steps: the last agent arrives at the same step
    assert np.abs(mine - theirs).max() < 1e-4
    assert np.array_equal(rec.goal_step >= 0, goal)


def test_launch_and_agent_accept_the_policy() -> None:
    import argparse

    from dmca.agent import node
    from dmca.deploy import launch

    p = argparse.ArgumentParser()
    launch.add_arguments(p)
    assert p.parse_args(["--policy", "ga3c-cadrl", "--comm", "none", "--out", "x"]).policy == "ga3c-cadrl"
    q = argparse.ArgumentParser()
    node.add_arguments(q)
    assert q.parse_args(["--id", "0", "--policy", "ga3c-cadrl"]).policy == "ga3c-cadrl"
