"""The general scene families and the general validation suite (VMAS style: every family, several seeds):
valid, within the advertised ranges, deterministic by seed, feasible for ORCA; ``dmca eval --suite general``
end to end and its refused flag combinations."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from dmca.deploy.cli import main as dmca_main
from dmca.errors import UserError
from dmca.evaluation.policies import parse_policies
from dmca.evaluation.suite import SPLITS, mean_over_families, run_suite, split_seeds, suite_markdown
from dmca.sim_world.engine import run_episodes
from dmca.sim_world.metrics import aggregate, trial_metrics
from dmca.sim_world.scenario_io import scenario_from_dict, validate_scenario
from dmca.sim_world.scenarios.general import (
    FAMILIES,
    HEADING_JITTER,
    N_MAX,
    N_MIN,
    R_MAX,
    R_MIN,
    TRAINING_SEEDS,
    V_MAX,
    V_MIN,
    draw_scene,
    scene,
    step_limit,
)

NAMES = list(FAMILIES)
SEEDS = [0, 1, 999_999, SPLITS["validation"][0], SPLITS["validation"][7], SPLITS["report"][3]]
ROW_KEYS = {"scenario", "policy", "n_agents", "agent_radius", "trials", "success_rate", "collision_rate",
            "stuck_rate", "timeout_rate", "time_to_goal", "makespan", "path_length", "links_per_agent",
            "family", "split", "seeds", "n_agents_min", "n_agents_max"}
# ORCA on the first 4 validation scenes of each family: SR at least this (the scenes are feasible; ORCA's
# misses are deadlocks of a local planner at doorways, behind blocks and in corridors) and CR at most 0.05.
ORCA_MIN_SR = {"walls_doorway": 0.6, "corridor": 0.6, "blocks": 0.6, "random_obstacles": 0.6}


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("name", NAMES)
def test_family_scene_is_valid_and_within_ranges(name: str, seed: int) -> None:
    fam = FAMILIES[name]
    s = scene(name, seed)
    validate_scenario(s)  # no overlapping starts/goals, nothing inside an obstacle, finite, positive
    assert N_MIN <= fam.n_range[0] <= s.n_agents <= fam.n_range[1] <= N_MAX
    assert ((R_MIN <= s.radii) & (s.radii <= R_MAX)).all()
    assert ((V_MIN <= s.v_pref) & (s.v_pref <= V_MAX)).all()
    assert fam.obstacles or s.n_obstacles == 0
    dist = np.hypot(*(s.goals - s.starts).T)
    assert s.max_steps == step_limit(s.starts, s.goals, s.v_pref) >= 500
    assert s.max_steps * 0.1 >= 3.0 * (dist / s.v_pref).max() - 1e-9  # 3x the slowest straight-line time
    moving = dist > 0.0
    off = _wrap(s.headings[moving] - np.arctan2(*(s.goals - s.starts)[moving][:, ::-1].T))
    assert (np.abs(off) <= HEADING_JITTER + 1e-9).all()
    assert s.name.startswith(f"{name}-n{s.n_agents}") and s.name.endswith(f"-s{seed}")


@pytest.mark.parametrize("name", NAMES)
def test_family_is_deterministic_by_seed_and_varies_across_seeds(name: str) -> None:
    a, b = scene(name, 1_000_003), scene(name, 1_000_003)
    for f in ("starts", "goals", "radii", "v_pref", "headings", "obstacle_centers", "obstacle_radii"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert a.max_steps == b.max_steps
    c = scene(name, 1_000_004)
    assert a.n_agents != c.n_agents or not np.array_equal(a.starts, c.starts)
    g1, g2 = np.random.default_rng(42), np.random.default_rng(42)
    np.testing.assert_array_equal(draw_scene(name, g1).starts, draw_scene(name, g2).starts)


@pytest.mark.parametrize("name", NAMES)
def test_family_spans_its_n_range_and_mixes_robots(name: str) -> None:
    scens = [scene(name, s) for s in split_seeds("validation", 30)]
    ns = [s.n_agents for s in scens]
    lo, hi = FAMILIES[name].n_range
    assert min(ns) <= lo + (hi - lo) // 3 and max(ns) >= hi - (hi - lo) // 3  # N is spread over the range
    radii = np.concatenate([s.radii for s in scens])
    vp = np.concatenate([s.v_pref for s in scens])
    assert radii.max() - radii.min() > 0.2 and vp.max() - vp.min() > 0.7
    if FAMILIES[name].obstacles:
        assert any(s.n_obstacles for s in scens)


def test_family_specifics() -> None:
    for seed in split_seeds("validation", 10):
        p = scene("parked", seed)
        k = int((np.hypot(*(p.goals - p.starts).T) == 0.0).sum())
        assert 1 <= k <= p.n_agents - 1 and 0.25 <= k / p.n_agents <= 0.65
        c = scene("circle", seed)
        np.testing.assert_allclose(c.goals, -c.starts)
        np.testing.assert_allclose(np.hypot(*c.starts.T), np.hypot(*c.starts[0]))
        m = scene("mixed_speed_circle", seed)
        assert (m.v_pref < 0.7).any() and (m.v_pref > 1.2).any() and not ((m.v_pref > 0.7) & (m.v_pref < 1.2)).any()
        w = scene("walls_doorway", seed)
        assert w.n_obstacles >= 10  # a wall of disks
        b = scene("blocks", seed)
        assert b.n_obstacles and b.obstacle_radii.max() <= 1.5 + 1e-9
    cross = []
    for seed in split_seeds("validation", 20):
        s = scene("crossing_streams", seed)
        u = s.goals - s.starts
        ang = np.degrees(np.abs(_wrap(np.arctan2(u[-1, 1], u[-1, 0]) - np.arctan2(u[0, 1], u[0, 0]))))
        if s.n_agents >= 2:
            cross.append(ang)
    assert 30.0 - 1e-6 <= min(cross) and max(cross) <= 150.0 + 1e-6


def test_seed_splits_are_disjoint_and_fixed() -> None:
    v, r = set(SPLITS["validation"]), set(SPLITS["report"])
    assert not v & r and not v & set(TRAINING_SEEDS) and not r & set(TRAINING_SEEDS)
    assert split_seeds("validation", 3) == [1_000_000, 1_000_001, 1_000_002]
    assert split_seeds("report", 2) == [2_000_000, 2_000_001]
    with pytest.raises(UserError, match="split"):
        split_seeds("test", 3)
    with pytest.raises(UserError, match="unknown scene family"):
        scene("nope", 0)
    with pytest.raises(UserError, match="seed"):
        scene("circle", -1)


@pytest.mark.parametrize("name", NAMES)
def test_orca_brings_most_robots_home(name: str) -> None:
    """Feasibility: the scenes are solvable within their step limits (ORCA, a local planner, gets most
    robots home; BVC, not tested here, does at least as well on most families)."""
    from dmca.agent.orca import OrcaPolicy

    scens = [scene(name, s) for s in split_seeds("validation", 4)]
    agg = aggregate([trial_metrics(r) for r in run_episodes(scens, OrcaPolicy(), seed=0)])
    assert agg.success_rate >= ORCA_MIN_SR.get(name, 0.85), agg
    assert agg.collision_rate <= 0.05, agg


def test_run_suite_rows_and_markdown() -> None:
    rows = [r.row for r in run_suite(parse_policies("straight,orca"), "validation", 2,
                                     families=["swap", "parked"], progress=False)]
    assert [(r["family"], r["policy"]) for r in rows] == [("swap", "straight"), ("parked", "straight"),
                                                          ("swap", "orca"), ("parked", "orca")]
    for r in rows:
        assert set(r) >= ROW_KEYS and r["trials"] == 2 and r["seeds"] == [1_000_000, 1_000_001]
        assert sum(r[k] for k in ("success_rate", "collision_rate", "stuck_rate", "timeout_rate")) == \
            pytest.approx(1.0)
    means = mean_over_families(rows)
    assert [m["policy"] for m in means] == ["straight", "orca"]
    orca = [r for r in rows if r["policy"] == "orca"]
    assert means[1]["success_rate"] == pytest.approx(sum(r["success_rate"] for r in orca) / 2, abs=1e-6)
    md = suite_markdown(rows, "cmd")
    assert "| **mean over families** |" in md and "## swap (N" in md and "| straight |" in md


def test_dmca_eval_suite_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "suite"
    rc = dmca_main(["eval", "--suite", "general", "--trials", "1", "--policies", "orca", "--out", str(out),
                    "--quiet"])
    assert rc == 0, capsys.readouterr().err
    rows = json.loads((out / "results.json").read_text())
    assert [r["family"] for r in rows] == NAMES and {r["policy"] for r in rows} == {"orca"}
    assert all(r["split"] == "validation" and r["seeds"] == [1_000_000, 1_000_000] for r in rows)
    assert all(set(r) >= ROW_KEYS and r["trials"] == 1 for r in rows)
    md = (out / "results.md").read_text()
    assert md.count("| orca |") == len(NAMES) + 1 and "mean over families" in md
    meta = json.loads((out / "run.json").read_text())
    assert meta["split"] == "validation" and meta["families"] == NAMES
    assert "--suite general --split validation --trials 1" in meta["command"]
    assert math.isfinite(meta["mean_over_families"][0]["success_rate"])


def test_dmca_eval_suite_report_split_subset(tmp_path: Path) -> None:
    out = tmp_path / "rep"
    assert dmca_main(["eval", "--suite", "general", "--split", "report", "--families", "circle",
                      "--trials", "1", "--policies", "straight", "--out", str(out), "--quiet"]) == 0
    (row,) = json.loads((out / "results.json").read_text())
    assert row["family"] == "circle" and row["split"] == "report" and row["first_trial"] == 2_000_000


@pytest.mark.parametrize("args,needle", [
    (["--suite", "general", "--scenario", "circle"], "exclude each other"),
    ([], "give --scenario"),
    (["--suite", "nope"], "unknown suite"),
    (["--suite", "general", "--agents", "4"], "--agents does not apply to --suite"),
    (["--suite", "general", "--radius", "0.3"], "--radius does not apply"),
    (["--suite", "general", "--jitter", "0"], "--jitter does not apply"),
    (["--suite", "general", "--first-trial", "3"], "--first-trial does not apply"),
    (["--scenario", "circle", "--split", "report"], "--split applies only to --suite"),
    (["--scenario", "circle", "--families", "circle"], "--families applies only to --suite"),
    (["--suite", "general", "--split", "test"], "unknown split"),
    (["--suite", "general", "--families", "circle,nope"], "unknown scene family"),
    (["--suite", "general", "--trials", "0"], "--trials must be >= 1"),
    (["--suite", "general", "--policies", "nope"], "unknown policy"),
])
def test_dmca_eval_suite_refused(args: list[str], needle: str, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "o"
    assert dmca_main(["eval", *args, "--out", str(out), "--quiet"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], lines
    assert not (out / "results.json").exists()


def test_dmca_scenario_suite_and_show(capsys: pytest.CaptureFixture[str]) -> None:
    assert dmca_main(["scenario", "suite"]) == 0
    listing = capsys.readouterr().out
    assert all(f"general/{n}" in listing for n in NAMES)
    assert dmca_main(["scenario", "show", "general/blocks", "--trial", "1000002"]) == 0
    s = scenario_from_dict(json.loads(capsys.readouterr().out), "shown")
    ref = scene("blocks", 1_000_002)
    np.testing.assert_allclose(s.starts, ref.starts)
    np.testing.assert_allclose(s.obstacle_centers, ref.obstacle_centers)
    assert s.max_steps == ref.max_steps
    assert dmca_main(["scenario", "show", "general/circle", "--agents", "4"]) == 2
    assert "--agents does not apply" in capsys.readouterr().err
