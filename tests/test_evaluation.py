"""Evaluation: policy specs, the batched grid, paper-style tables, and ``dmca eval`` end to end."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dmca.agent.observation import Observation
from dmca.agent.policy import IntentLookup, Policy, PolicyOutput
from dmca.errors import UserError
from dmca.evaluation.grid import Cell, Grid, run_cell
from dmca.evaluation.policies import PolicySpec, make_policy, parse_policies, parse_policy
from dmca.evaluation.tables import results_markdown
from dmca.sim_world.dynamics import velocity_to_command

ROOT = Path(__file__).resolve().parents[1]
ROW_KEYS = {"scenario", "policy", "n_agents", "agent_radius", "trials", "success_rate", "collision_rate",
            "stuck_rate", "timeout_rate", "time_to_goal", "makespan", "path_length", "links_per_agent"}


class LocalStraight(Policy):
    """Straight to the goal at v_pref, landing on it (no avoidance)."""

    name = "local-straight"

    def act(self, obs: Observation, lookup: IntentLookup | None = None) -> PolicyOutput:
        d = obs.goal - obs.pos
        dist = np.hypot(*d.T)
        speed = np.minimum(obs.v_pref, dist / 0.1)
        v = d / np.maximum(dist, 1e-12)[:, None] * speed[:, None]
        s, dpsi = velocity_to_command(v, obs.heading, obs.v_pref)
        return PolicyOutput(speed=s, dpsi=dpsi)


def _have(mod: str) -> bool:
    return importlib.util.find_spec(mod) is not None


def test_parse_policy_syntax() -> None:
    assert parse_policy("orca") == PolicySpec("orca", "orca", None)
    assert parse_policy("dmca+none") == PolicySpec("dmca+none", "dmca", "none")
    assert parse_policy("dmca-lc+distance:6") == PolicySpec("dmca-lc+distance:6", "dmca-lc", "distance:6")
    assert parse_policy("dmca+broadcast").link_rule == "broadcast"
    assert [p.label for p in parse_policies("orca,bvc,dmca")] == ["orca", "bvc", "dmca"]
    for bad, needle in (("nope", "unknown policy"), ("orca+none", "does not communicate"),
                        ("dmca+sometimes", "unknown link rule"), ("dmca+distance:-1", "positive"),
                        ("dmca+distance:x", "positive"), ("", "empty"), ("missing.onnx", "does not exist")):
        with pytest.raises(UserError, match=needle):
            parse_policy(bad)
    with pytest.raises(UserError, match="twice"):
        parse_policies("orca,orca")


@pytest.mark.skipif(not _have("dmca.agent.straight"), reason="dmca.agent.straight not in the tree yet")
def test_make_model_based_policy() -> None:
    assert isinstance(make_policy("straight"), Policy)


@pytest.mark.skipif(not _have("dmca.agent.onnx_policy"), reason="dmca.agent.onnx_policy not in the tree yet")
def test_missing_model_is_a_user_error() -> None:
    with pytest.raises(UserError):
        make_policy(PolicySpec("ghost", "ghost-model-that-does-not-exist.json", None))


def test_run_cell_batches_trials() -> None:
    cell = Cell("circle", 4, 0.5, PolicySpec("local", "straight", None))
    res = run_cell(cell, LocalStraight(), trials=3, seed=0)
    assert set(res.row) >= ROW_KEYS
    assert res.row["trials"] == 3 and res.row["n_agents"] == 4 and res.row["agent_radius"] == 0.5
    assert len(res.trial_metrics) == 3
    r = res.row
    assert r["success_rate"] + r["collision_rate"] + r["stuck_rate"] + r["timeout_rate"] == pytest.approx(1.0)
    # Straight lines through the centre of a circle collide.
    assert r["collision_rate"] > 0 and r["time_to_goal"] is None
    assert res.first_record.scenario.name == "circle-4-t0"
    # Same cell with other trial ids: other starts.
    res2 = run_cell(cell, LocalStraight(), trials=1, first_trial=5)
    assert res2.first_record.scenario.name == "circle-4-t5"


def test_grid_validates_up_front() -> None:
    p = [PolicySpec("local", "straight", None)]
    with pytest.raises(UserError, match="even N"):
        Grid(["swap"], [4, 5], [None], p, trials=2)
    with pytest.raises(UserError, match="trials"):
        Grid(["circle"], [4], [None], p, trials=0)
    g = Grid(["circle", "swap"], [4, 6], [0.2, 0.5], p, trials=2)
    assert len(g.cells) == 8


def test_results_markdown_layout() -> None:
    base = {"scenario": "circle", "agent_radius": 0.5, "trials": 20, "max_steps": 500, "stuck_rate": 0.0,
            "timeout_rate": 0.0, "makespan": 100.0, "path_length": 10.0, "links_per_agent": 0.0,
            "trials_all_arrived": 20, "agent_time_to_goal": 99.0, "wall_s": 1.0}
    rows = [
        {**base, "policy": "orca", "n_agents": 4, "success_rate": 1.0, "collision_rate": 0.0,
         "time_to_goal": 116.1},
        {**base, "policy": "orca", "n_agents": 30, "success_rate": 0.5, "collision_rate": 0.1,
         "time_to_goal": None},
    ]
    md = results_markdown(rows)
    assert "| Policy | CR 4 | CR 30 | TTG 4 | TTG 30 | SR 4 | SR 30 | Avg SR |" in md
    assert "| orca | 0.00 | 0.10 | 116.1 | NR | 1.00 | 0.50 | 0.75 |" in md
    assert "## circle, agent radius 0.5 m (20 trials, limit 500 steps)" in md


def _eval(args: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "dmca.deploy.cli", "eval", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.skipif(not (_have("dmca.agent.straight") and _have("dmca.agent.orca")),
                    reason="straight/orca policies not in the tree yet")
def test_dmca_eval_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "ev"
    p = _eval(["--scenario", "circle", "--agents", "4,6", "--radius", "0.2,0.5", "--policies",
               "orca,straight", "--trials", "2", "--out", str(out), "--seed", "1"])
    assert p.returncode == 0, p.stderr
    rows = json.loads((out / "results.json").read_text())
    assert len(rows) == 2 * 2 * 2
    for r in rows:
        assert set(r) >= ROW_KEYS and r["trials"] == 2
        total = r["success_rate"] + r["collision_rate"] + r["stuck_rate"] + r["timeout_rate"]
        assert total == pytest.approx(1.0)
    assert {(r["n_agents"], r["agent_radius"], r["policy"]) for r in rows} == {
        (n, rad, pol) for n in (4, 6) for rad in (0.2, 0.5) for pol in ("orca", "straight")}
    md = (out / "results.md").read_text()
    assert "## circle, agent radius 0.2 m" in md and "| orca |" in md
    plots = sorted(x.name for x in (out / "plots").iterdir())
    assert "success_circle_r0.5.png" in plots and "traj_circle_orca_n6_r0.2.png" in plots
    assert all((out / "plots" / x).stat().st_size > 1000 for x in plots)
    assert json.loads((out / "run.json").read_text())["cells"] == 8


@pytest.mark.skipif(not _have("dmca.agent.straight"), reason="straight policy not in the tree yet")
def test_dmca_eval_scenario_file(tmp_path: Path) -> None:
    f = tmp_path / "mine.json"
    f.write_text(json.dumps({"name": "mine", "agents": [
        {"start": [0, 0], "goal": [4, 0], "radius": 0.3}, {"start": [0, 2], "goal": [4, 2], "radius": 0.3}]}))
    out = tmp_path / "ev"
    p = _eval(["--scenario", str(f), "--agents", "9", "--policies", "straight", "--trials", "3",
               "--out", str(out), "--no-plots", "--quiet"])
    assert p.returncode == 0, p.stderr
    (row,) = json.loads((out / "results.json").read_text())
    assert row["scenario"] == "mine" and row["n_agents"] == 2 and row["success_rate"] == 1.0
    assert row["time_to_goal"] is not None and 38 <= row["time_to_goal"] <= 42
    assert not (out / "plots").exists()


@pytest.mark.parametrize("args,needle", [
    (["--scenario", "circle", "--agents", "4,x"], "'x' is not an integer"),
    (["--scenario", "swap", "--agents", "5"], "swap"),
    (["--scenario", "nowhere"], "unknown scenario"),
    (["--scenario", "circle", "--policies", "nope"], "unknown policy"),
    (["--scenario", "circle", "--radius", "-0.2"], "radii must be positive"),
    (["--scenario", "circle", "--trials", "0"], "--trials must be >= 1"),
    (["--scenario", "bad.json"], "no such file"),
])
def test_dmca_eval_bad_arguments(args: list[str], needle: str, tmp_path: Path) -> None:
    p = _eval([*args, "--out", str(tmp_path / "o")])
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in p.stderr


def _collision_breakdown(*args: str) -> subprocess.CompletedProcess:
    script = Path(__file__).resolve().parents[1] / "scripts" / "collision_breakdown.py"
    return subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, timeout=300)


def test_collision_breakdown_attributes_head_on_and_obstacle_hits():
    """Straight-to-goal agents meet their swap partner head-on (both move: mutual) and, in the obstacle swap,
    hit the disks in the middle; every collision is attributed exactly once."""
    swap = _collision_breakdown("--policy", "straight", "--agents", "4", "--trials", "0-1", "--json")
    obst = _collision_breakdown("--policy", "straight", "--scenario", "obstacle_swap", "--agents", "8",
                                "--trials", "0-1", "--json")
    a, b = json.loads(swap.stdout), json.loads(obst.stdout)
    assert a["agents"] == 8 and a["collided"] == 8 and a["mutual"] == 8
    assert b["obstacle"] == b["collided"] == 16
    for r in (a, b):
        assert r["collided"] == sum(r[k] for k in ("mutual", "parked", "wreck", "obstacle"))
        assert 0 < r["median_to_goal_m"] < 10


def test_collision_breakdown_finds_robots_walled_in_behind_a_parked_column():
    """ORCA's trapped robots stop behind the parked column (it has no plan round it): each of them is counted
    once as stuck or timed out, and as walled in, since the parked robot nearest it is nearer than its goal."""
    pytest.importorskip("numba")
    r = json.loads(_collision_breakdown("--policy", "orca", "--scenario", "parked_column", "--agents", "17",
                                        "--trials", "0-1", "--json").stdout)
    assert r["collided"] == 0 and r["stuck"] + r["timeout"] >= 2
    assert r["walled"] == r["stuck"] + r["timeout"]
    assert r["success_rate"] == pytest.approx(1.0 - (r["stuck"] + r["timeout"]) / r["agents"])
    assert r["left_median_to_goal_m"] > 4.0  # trapped robots start 6-10.5 m from their goals
    # every mover that failed is one of the docking or trapped robots; the parked ones all count as home
    assert r["docking"] == r["trapped"] == 4
    assert r["docking_home"] + r["trapped_home"] + r["stuck"] + r["timeout"] == r["docking"] + r["trapped"]


def _circle_paths(*args: str) -> subprocess.CompletedProcess:
    script = Path(__file__).resolve().parents[1] / "scripts" / "circle_paths.py"
    return subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, timeout=300)


def test_circle_paths_measures_the_head_on_stop_and_the_detour():
    """Two straight-to-goal agents stop where their surfaces touch, 4.5 m along a 10 m line; ORCA gets both
    home without touching, and at 1 m/s at most its makespan is at least ten steps per metre of path."""
    straight = json.loads(_circle_paths("--policy", "straight", "--agents", "2", "--trials", "0-0", "--json").stdout)
    orca = json.loads(_circle_paths("--policy", "orca", "--agents", "2", "--trials", "0-1", "--json").stdout)
    assert straight["straight_m"] == 10.0 and not straight["all_arrived"] and straight["makespan"] == [None]
    assert all(abs(p - 4.5) < 0.12 for p in straight["path_m"]) and straight["min_gap_m"] <= 0.0
    assert orca["all_arrived"] and orca["min_gap_m"] > 0.0 and orca["path_m"][0] >= 10.0 - 0.2 - 0.1
    assert min(orca["makespan"]) >= 10 * orca["path_m"][2] - 1


@pytest.mark.parametrize("args", [["--trials", "5-1"], ["--agents", "x"], ["--policy", "nope"],
                                  ["--radius", "-1"]])
def test_circle_paths_refuses_bad_input_in_one_line(args):
    bad = _circle_paths(*args)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr


@pytest.mark.parametrize("args", [["--trials", "5-1"], ["--scenario", "nope"], ["--agents", "x"],
                                  ["--policy", "nope"]])
def test_collision_breakdown_refuses_bad_input_in_one_line(args):
    bad = _collision_breakdown(*args)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr
