"""Training pipeline: a short run improves the return, rollouts are deterministic, runs resume."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from dmca.errors import UserError
from dmca.sim_world.scenarios import build
from dmca.training.config import TrainConfig
from dmca.training.rollout import rollout
from dmca.training.train import make_net, train

torch.set_num_threads(1)


def _small(tmp_path, **kw) -> TrainConfig:
    base = dict(name="t", out_dir=str(tmp_path), threads=1, nav_layers=[64, 64], train_scenario="swap:2:width=4",
                bc_episodes=24, bc_rounds=1, bc_epochs=4, iterations=3, episodes_per_iter=8,
                train_max_steps=80, validate_every=100, checkpoint_every=1, minibatch=512)
    base.update(kw)
    return TrainConfig(**base)


def _mean_return(net, seed: int = 5) -> float:
    scen = [build("swap", n=2, trial=1000 + k, width=4.0) for k in range(12)]
    _, st = rollout(net, scen, 80, 0.99, 0.95, 0.0, torch.Generator().manual_seed(seed))
    return st.mean_return


def _load(cfg: TrainConfig, run):
    net = make_net(cfg)
    net.load_state_dict(torch.load(run / "last.pt", weights_only=False)["model"])
    return net


def test_short_training_improves_return_on_two_agent_swap(tmp_path):
    """ORCA warm start, then 15 PPO iterations on a 2-agent swap (columns 4 m apart, small MLP): RL must
    raise the return the warm start reached. (Imitation alone drives head-on and collides: ORCA's dodge
    side flips from trial to trial, so the clone learns "straight"; RL has to learn a convention.)"""
    cfg = _small(tmp_path, iterations=0, lr=1e-3)
    run = train(cfg)
    warm = _mean_return(_load(cfg, run))
    cfg.iterations = 15
    train(cfg, resume=True)
    trained = _mean_return(_load(cfg, run))
    assert trained > warm + 0.03, (warm, trained)
    rows = list(csv.DictReader(open(run / "log.csv")))
    assert [int(r["iteration"]) for r in rows] == list(range(15))


def test_same_seed_same_rollout():
    cfg = TrainConfig(nav_layers=[32, 32])
    scen = [build("circle", n=4, trial=3), build("swap", n=2, trial=1)]
    a, sa = rollout(make_net(cfg), scen, 60, 0.99, 0.95, 0.0, torch.Generator().manual_seed(7))
    b, sb = rollout(make_net(cfg), scen, 60, 0.99, 0.95, 0.0, torch.Generator().manual_seed(7))
    assert len(a) == len(b) > 0
    for f in ("ego", "obs", "comm", "links", "action", "adv"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    c, _ = rollout(make_net(cfg), scen, 60, 0.99, 0.95, 0.0, torch.Generator().manual_seed(8))
    assert not (len(a) == len(c) and torch.equal(a.action, c.action))



def test_cut_off_agents_bootstrap_with_their_communicated_states():
    """An agent cut off by the step limit is valued in its next state with the states its links bring in,
    as every other step's value is; with nothing communicated it would be valued in a different state."""
    from dmca.agent.features import build_features, comm_states
    from dmca.agent.orca import OrcaPolicy
    from dmca.sim_world.dynamics import discrete_to_command
    from dmca.sim_world.engine import BatchedEngine

    torch.manual_seed(0)
    net = make_net(TrainConfig(nav_layers=[32, 32]))
    scen = build("circle", n=6, trial=0)  # neighbours 5 m apart: each has candidates within 6 m
    gamma = 0.9
    # One step under the expert with every candidate linked: all agents are cut off, ret = 0 + gamma * V(s1).
    s, _ = rollout(net, [scen], 1, gamma, 0.95, 0.0, torch.Generator().manual_seed(0), expert=OrcaPolicy(),
                   random_link_p=1.0)
    engine = BatchedEngine([build("circle", n=6, trial=0)], record=False)
    rows = np.flatnonzero(engine.active_agents().reshape(-1))
    speed, dpsi = discrete_to_command(s.action.numpy(), engine.observation.take(rows).v_pref)
    engine.apply(rows, speed, dpsi)
    obs = engine.observation.take(rows)
    feat = build_features(obs)
    links = feat.cand_mask.copy()
    assert links.any()
    comm, cmask = comm_states(obs, feat, engine.lookup(feat.cand_ids, links), links, False)
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    with torch.no_grad():
        _, v_linked = net(f(feat.ego), f(feat.obs), torch.as_tensor(feat.obs_mask), f(comm), f(cmask))
        _, v_silent = net(f(feat.ego), f(feat.obs), torch.as_tensor(feat.obs_mask), torch.zeros_like(f(comm)),
                          torch.zeros_like(f(cmask)))
    assert torch.allclose(s.ret, gamma * v_linked, atol=1e-5), (s.ret, gamma * v_linked)
    assert (s.ret - gamma * v_silent).abs().max() > 1e-4


def test_links_reach_the_network_only_when_selected():
    cfg = TrainConfig(nav_layers=[32, 32])
    s, _ = rollout(make_net(cfg), [build("circle", n=6, trial=0)], 30, 0.99, 0.95, 0.0,
                   torch.Generator().manual_seed(0))
    unlinked = ~s.links
    assert s.links.any() and unlinked.any()
    assert torch.all(s.comm[unlinked] == 0)
    assert torch.all(s.comm[s.links].abs().sum(-1) > 0)
    assert not torch.any(s.links & ~s.cand_mask)


def test_snapshots_are_kept_when_asked(tmp_path):
    cfg = _small(tmp_path, bc_episodes=0, iterations=4, checkpoint_every=2, keep_snapshots=True)
    run = train(cfg)
    snaps = sorted(p.name for p in (run / "snapshots").glob("*.pt"))
    assert snaps == ["it0002.pt", "it0004.pt"]
    a = torch.load(run / "snapshots" / "it0004.pt", weights_only=False)
    b = torch.load(run / "last.pt", weights_only=False)
    assert a["iteration"] == b["iteration"] == 4
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in b["model"])


def test_resume_continues_the_log(tmp_path):
    cfg = _small(tmp_path, bc_episodes=0, iterations=2)
    run = train(cfg)
    cfg.iterations = 3
    train(cfg, resume=True)
    rows = list(csv.DictReader(open(run / "log.csv")))
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2]
    assert torch.load(run / "last.pt", weights_only=False)["iteration"] == 3



def test_a_run_stopped_during_the_warm_start_resumes_after_the_last_round_exactly(tmp_path):
    """Stopped after imitation round 0 of 2, a run keeps that round (weights, data, random streams) and
    ``--resume`` finishes the warm start with the same weights as a run never stopped."""
    from dmca.training.train import _StopRequest, _train

    whole = train(_small(tmp_path / "a", iterations=0, bc_rounds=2))
    cfg = _small(tmp_path / "b", iterations=0, bc_rounds=2)
    stop = _StopRequest()
    stop.signal_name = "SIGINT"  # as if signalled during round 0
    run = _train(cfg, False, None, stop)
    assert (run / "warm_start.pt").exists() and not (run / "last.pt").exists()
    assert "imitation stopped by SIGINT after round 0" in (run / "train.log").read_text()
    train(cfg, resume=True)
    assert not (run / "warm_start.pt").exists()
    assert "imitation resumed after round 0" in (run / "train.log").read_text()
    a = torch.load(whole / "last.pt", weights_only=False)["model"]
    b = torch.load(run / "last.pt", weights_only=False)["model"]
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_wall_time_stop_skips_no_iteration(tmp_path):
    cfg = _small(tmp_path, bc_episodes=0, iterations=2)
    run = train(cfg)
    cfg.wall_time_h, cfg.iterations = 1e-9, 5  # the budget is already spent: stop before iteration 2
    train(cfg, resume=True)
    assert torch.load(run / "last.pt", weights_only=False)["iteration"] == 2
    cfg.wall_time_h = 1.0
    train(cfg, resume=True)
    rows = list(csv.DictReader(open(run / "log.csv")))
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2, 3, 4]


def test_bad_config_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('lr = "fast"\n')
    with pytest.raises(UserError, match="lr must be float"):
        TrainConfig.load(bad)
    bad.write_text("learning_rate = 0.1\n")
    r = subprocess.run([sys.executable, "-m", "dmca.deploy.cli", "train", "--config", str(bad)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "unknown setting" in r.stderr


def test_expert_action_is_the_nearest_discrete_velocity():
    from dmca.training.rollout import expert_action

    heading = np.array([0.0, 0.0, np.pi / 2])
    v = np.array([[1.0, 0.0], [0.5, 0.0], [0.0, 0.0]])
    a = expert_action(v, heading, np.ones(3))
    assert a.tolist() == [2, 6, 9]


@pytest.mark.parametrize("path", sorted(__import__("pathlib").Path(__file__).parent.parent.glob("configs/*.toml")),
                         ids=lambda p: p.name)
def test_shipped_configs_load(path):
    cfg = TrainConfig.load(path)
    if cfg.init_checkpoint:
        assert (path.parent.parent / cfg.init_checkpoint).is_file(), cfg.init_checkpoint


@pytest.mark.parametrize("text, message", [
    ('curriculum = "hardest"\n', "curriculum must be one of mixed, dense"),
    ('aux_bc_teacher = "rvo"\n', "aux_bc_teacher must be one of orca, bvc, column_end, column_right, column_left"),
    ("anchor_kl_coef = 0.1\n", "needs init_checkpoint"),
    ("anchor_min_agents = -1\n", "anchor_min_agents must be >= 0"),
    ("anchor_max_agents = -1\n", "anchor_max_agents must be >= 0"),
    ("anchor_min_agents = 20\nanchor_max_agents = 10\n", "and >= anchor_min_agents"),
    ("comm_goal = true\ncommunicate = false\n", "comm_goal needs communicate"),
    ("sample_temperature = 0.0\n", "sample_temperature must be in"),
    ("sample_temperature = 1.5\n", "sample_temperature must be in"),
    ("scene_gamma = { maze = 0.99 }\n", "scene_gamma key 'maze' is not a scenario"),
    ("scene_gamma = { swap = 1.0 }\n", "scene_gamma.swap must be a number in"),
    ('scene_gamma = { swap = "high" }\n', "scene_gamma.swap must be a number in"),
    ("teacher_steps = 10\n", "teacher_steps must be >= 0 and needs init_checkpoint"),
    ('teacher_steps = 10\ninit_checkpoint = "x.pt"\nteacher_rounds = 0\n', "teacher_hold_batches must be >= 1"),
    ('teacher_steps = 10\ninit_checkpoint = "x.pt"\ncurriculum = "stage35"\naux_bc_scenarios = ["maze"]\n',
     "has none of"),
    ("teacher_min_agents = -1\n", "teacher_min_agents must be >= 0"),
    ('teacher_steps = 10\ninit_checkpoint = "x.pt"\ncurriculum = "stage35"\naux_bc_scenarios = ["swap"]\n'
     "teacher_min_agents = 31\n", "lower teacher_min_agents"),
    ('teacher_checkpoint = "x.pt"\n', "teacher_checkpoint teaches in the skill phase only"),
    ('teacher_steps = 10\ninit_checkpoint = "x.pt"\ncurriculum = "stage35"\naux_bc_scenarios = ["swap"]\n'
     'teacher_checkpoint = "no-such.pt"\n', "'no-such.pt' is not a file"),
    ("threads = 0\n", "threads must be >= 1"),
    ("lr = nan\n", "lr must be a finite number"),
    ("lr = 0.0\n", "lr must be > 0"),
    ("episodes_per_iter = 0\n", "episodes_per_iter must be >= 1"),
    ("iterations = -5\n", "iterations must be >= 0"),
    ("wall_time_h = -1.0\n", "wall_time_h must be > 0"),
    ("wall_time_h = inf\n", "wall_time_h must be a finite number"),
])
def test_inconsistent_settings_are_refused(tmp_path, text, message):
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(UserError, match=message):
        TrainConfig.load(bad)


def test_dense_curriculum_draws_the_dense_table():
    from dmca.training.curriculum import PHASE1, PHASE2_DENSE, training_batch

    batch = training_batch(500, 64, 3, phase1_iters=0, max_agents=24, curriculum="dense")
    big = batch[64 // 4:]  # the first quarter stays phase-1-sized
    allowed = {(name, n) for name, ns, _, _ in PHASE2_DENSE for n in ns}
    assert all((s.name.split("-")[0], len(s.starts)) in allowed for s in big)
    circles = [s for s in big if s.name.startswith("circle")]
    assert circles and all(len(s.starts) >= 6 for s in circles)
    assert all(len(s.starts) <= max(n for _, ns, _, _ in PHASE1 for n in ns) for s in batch[: 64 // 4])
    assert training_batch(500, 64, 3, 0, 24, curriculum="dense")[20].name == batch[20].name  # reproducible


def test_link_cost_lowers_link_probability_with_either_credit():
    """lambda_comm > 0 must push p_link below what the same updates give without a cost, whether each link's
    own cost is credited exactly (the default) or through the sampled return."""
    from dmca.training.train import ppo_update

    def p_link_after(lam: float, exact: bool) -> float:
        cfg = TrainConfig(nav_layers=[32, 32], lambda_comm=lam, exact_link_cost=exact, lr=1e-3, epochs=4,
                          minibatch=128, entropy_coef=0.0, link_entropy_coef=0.0)
        net = make_net(cfg)
        s, _ = rollout(net, [build("circle", n=6, trial=0)], 40, 0.99, 0.95, lam, torch.Generator().manual_seed(0))
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
        gen = torch.Generator().manual_seed(1)
        for _ in range(3):
            ppo_update(net, opt, s, cfg, gen)
        with torch.no_grad():
            p = torch.softmax(net.link_logits(s.cand), -1)[..., 1]
        return float(p[s.cand_mask].mean())

    free = p_link_after(0.0, True)
    assert p_link_after(0.01, True) < free - 0.02
    assert p_link_after(0.01, False) < free - 0.02


@pytest.mark.parametrize("curriculum", ["stage3", "stage6", "stage12", "stage15", "stage15b",
                                        "stage16", "stage16b", "stage17", "stage32", "stage34",
                                        "stage34b", "stage35", "stage35b"])
def test_dense_curricula_draw_every_scenario_up_to_thirty_agents(curriculum):
    from dmca.training.curriculum import CURRICULA, training_batch

    batch = training_batch(7, 512, 3, phase1_iters=0, max_agents=30, curriculum=curriculum)
    names = {s.name.split("-")[0] for s in batch}
    assert {name for name, *_ in CURRICULA[curriculum]} <= names
    assert max(len(s.starts) for s in batch if s.name.startswith("swap")) == 30
    assert max(len(s.starts) for s in batch if s.name.startswith("circle")) == 30


def test_stage12_curriculum_weights_small_circles_up_from_stage6():
    from dmca.training.curriculum import training_batch

    def small_circle_share(curriculum: str) -> float:
        batch = training_batch(7, 512, 3, phase1_iters=0, max_agents=30, curriculum=curriculum)
        return sum(s.name.startswith("circle") and 4 <= len(s.starts) <= 8 for s in batch) / len(batch)

    assert 0.22 < small_circle_share("stage12") < 0.4
    assert small_circle_share("stage6") < 0.13


def test_stage15_curricula_weight_random_crowds_up_from_stage6():
    from dmca.training.curriculum import training_batch

    def crowd_share(curriculum: str) -> tuple[float, float]:
        batch = training_batch(7, 1024, 3, phase1_iters=0, max_agents=30, curriculum=curriculum)
        crowds = [s for s in batch if s.name.startswith(("random", "selcomm"))]
        return len(crowds) / len(batch), sum(len(s.starts) <= 6 for s in crowds) / len(batch)

    (base, base_small), (a, a_small), (b, b_small) = map(crowd_share, ("stage6", "stage15", "stage15b"))
    assert base < a < b
    assert base_small < a_small < b_small


def test_stage16_and_17_curricula_weight_crossings_up_in_turn():
    from dmca.training.curriculum import training_batch

    def crossing_share(curriculum: str) -> float:
        batch = training_batch(7, 1024, 3, phase1_iters=0, max_agents=30, curriculum=curriculum)
        return sum(s.name.startswith("crossing") for s in batch) / len(batch)

    shares = [crossing_share(c) for c in ("stage6", "stage16", "stage16b", "stage17")]
    assert shares[0] == 0.0
    assert shares[1] < shares[2] < shares[3]
    assert 0.25 < shares[3] < 0.45


def test_stage32_curriculum_weights_the_thirty_agent_swap_up_from_stage17():
    from dmca.training.curriculum import training_batch

    def swap30_share(curriculum: str) -> float:
        batch = training_batch(7, 1024, 3, phase1_iters=0, max_agents=30, curriculum=curriculum)
        return sum(s.name.startswith("swap") and len(s.starts) == 30 for s in batch) / len(batch)

    base, heavy = swap30_share("stage17"), swap30_share("stage32")
    assert base < 0.1
    assert 0.12 < heavy < 0.3


def _scene_share(curriculum: str, scene: str) -> tuple[float, set[int]]:
    """Share of a 1024-episode phase-2 batch that is ``scene``, and the agent counts it comes in."""
    from dmca.training.curriculum import training_batch

    batch = training_batch(7, 1024, 3, phase1_iters=0, max_agents=30, curriculum=curriculum)
    picked = [s for s in batch if s.name.startswith(scene)]
    return len(picked) / len(batch), {len(s.starts) for s in picked}


def test_stage34_curricula_add_the_parked_column_to_stage32_in_turn():
    (base, _), (a, sizes), (b, _) = (_scene_share(c, "parked_column") for c in ("stage32", "stage34", "stage34b"))
    assert base == 0.0
    assert 0.04 < a < 0.1 < b < 0.2
    assert sizes == {6, 10, 17}


def test_stage35_curricula_weight_obstacle_swaps_up_from_stage34_in_turn():
    (base, _), (a, sizes), (b, _) = (_scene_share(c, "obstacle_swap") for c in ("stage34", "stage35", "stage35b"))
    assert base < 0.02 < a < 0.09 < b < 0.15
    assert sizes == {8, 12}


def test_no_circles_curriculum_keeps_circles_to_the_small_quarter():
    from dmca.training.curriculum import training_batch

    batch = training_batch(7, 256, 3, phase1_iters=0, max_agents=30, curriculum="no_circles")
    circles = [s for s in batch if s.name.startswith("circle")]
    assert circles and max(len(s.starts) for s in circles) <= 4
    assert max(len(s.starts) for s in batch if s.name.startswith("swap")) == 30


def test_average_checkpoints_is_the_mean_of_the_weights(tmp_path):
    cfg = _small(tmp_path, bc_episodes=0, iterations=2, checkpoint_every=1, keep_snapshots=True)
    run = train(cfg)
    snaps = [run / "snapshots" / "it0001.pt", run / "snapshots" / "it0002.pt"]
    script = str(Path(__file__).resolve().parents[1] / "scripts" / "average_checkpoints.py")
    out = tmp_path / "avg.pt"
    subprocess.run([sys.executable, script, "--out", str(out), *map(str, snaps)], check=True, capture_output=True)
    a, b = (torch.load(p, weights_only=False)["model"] for p in snaps)
    avg = torch.load(out, weights_only=False)
    assert avg["averaged_iterations"] == [1, 2]
    key = next(k for k in a if a[k].is_floating_point() and not torch.equal(a[k], b[k]))
    assert torch.allclose(avg["model"][key], (a[key] + b[key]) / 2, atol=1e-6)
    subprocess.run([sys.executable, script, "--out", str(out), "--weights", "3,1", *map(str, snaps)],
                   check=True, capture_output=True)
    assert torch.allclose(torch.load(out, weights_only=False)["model"][key], 0.75 * a[key] + 0.25 * b[key],
                          atol=1e-6)
    bad = subprocess.run([sys.executable, script, "--out", str(out), "--weights", "1", *map(str, snaps)],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--weights" in bad.stderr
    bad = subprocess.run([sys.executable, script, "--out", str(out), "--weights", "3,x", *map(str, snaps)],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "comma-separated numbers" in bad.stderr
    bad = subprocess.run([sys.executable, script, "--out", str(out), str(tmp_path / "nope.pt")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "no such checkpoint" in bad.stderr


def test_target_kl_stops_the_update_early_and_bounds_the_step():
    """With a KL target the update stops once a minibatch has left the trust region, so it takes fewer steps
    and the policy moves less than the same update without one."""
    from dmca.training.train import ppo_update

    def update(target_kl: float) -> tuple[dict, float]:
        cfg = TrainConfig(nav_layers=[32, 32], lr=3e-4, epochs=6, minibatch=64, target_kl=target_kl)
        torch.manual_seed(0)
        net = make_net(cfg)
        s, _ = rollout(net, [build("circle", n=6, trial=0)], 40, 0.99, 0.95, 0.0, torch.Generator().manual_seed(0))
        with torch.no_grad():
            before = torch.log_softmax(net(s.ego, s.obs, s.obs_mask, s.comm, s.links.float())[0], -1)
        out = ppo_update(net, torch.optim.Adam(net.parameters(), lr=cfg.lr), s, cfg, torch.Generator().manual_seed(1))
        with torch.no_grad():
            after = torch.log_softmax(net(s.ego, s.obs, s.obs_mask, s.comm, s.links.float())[0], -1)
        kl = float((before.exp() * (before - after)).sum(-1).mean())
        return out, kl

    free, kl_free = update(0.0)
    bounded, kl_bounded = update(1e-3)
    assert free["update_epochs"] == pytest.approx(6.0)
    assert 0 < bounded["update_epochs"] < 6.0
    assert kl_bounded < kl_free


def test_progress_eta_respects_the_wall_time_budget_and_resume(capsys):
    import re
    import time

    from dmca.training.train import Progress

    def eta(bar: Progress, done: int) -> float:
        bar.update(done)
        return float(re.findall(r"eta\s+(\d+)s", capsys.readouterr().err)[-1])

    bar = Progress(2000, "ppo", deadline_s=30.0)
    time.sleep(0.05)
    assert eta(bar, 1) <= 30  # 1999 iterations to go at ~20/s would be ~100 s; the budget ends in 30
    resumed = Progress(100, "ppo", start=90)
    time.sleep(0.2)
    assert 1 <= eta(resumed, 91) <= 3  # 9 more at the pace of this process (~0.2 s each), not 90 done in 0.2 s


@pytest.mark.parametrize("extra", [["runs/no-such-run/it0005.pt"], ["--trials", "10-12", "x.pt"]])
def test_select_checkpoint_refuses_bad_input_in_one_line(tmp_path, extra):
    script = Path(__file__).resolve().parents[1] / "scripts" / "select_checkpoint.py"
    r = subprocess.run([sys.executable, str(script), "--out", str(tmp_path / "sel.json"), *extra],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not (tmp_path / "sel.json").exists()


def test_select_checkpoint_table4_cells_score_the_small_circles_apart_from_the_selection_set(tmp_path):
    run = train(_small(tmp_path, bc_episodes=0, iterations=1))
    script = str(Path(__file__).resolve().parents[1] / "scripts" / "select_checkpoint.py")
    out = tmp_path / "sel.json"
    cmd = [sys.executable, script, "--out", str(out), "--trials", "300-300", str(run / "last.pt")]
    subprocess.run([*cmd, "--cells", "table4"], check=True, capture_output=True, timeout=300)
    entry = json.loads(out.read_text())[str(run / "last.pt")]
    assert entry["cell_set"] == "table4"
    assert sorted(entry["cells"]) == ["circle:2:0.5", "circle:4:0.5", "circle:6:0.5"]
    assert entry["links_per_agent_step"] >= 0.0


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signalled_training_run_saves_its_iteration_and_resumes_from_it(tmp_path, sig):
    """A run stopped by a signal (also one started in the background, where the shell ignores SIGINT) keeps
    every finished iteration in last.pt and the log, and ``--resume`` continues from there."""
    cfg = _small(tmp_path, bc_episodes=0, iterations=500, checkpoint_every=1000)
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(json.dumps(cfg.to_dict()))
    cmd = [sys.executable, "-m", "dmca.deploy.cli", "train", "--config", str(cfg_file)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    log = tmp_path / "t" / "log.csv"
    deadline = time.time() + 120
    while time.time() < deadline and (not log.exists() or len(log.read_text().splitlines()) < 3):
        time.sleep(0.2)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "--resume" in err
    rows = len(log.read_text().splitlines()) - 1
    ck = torch.load(tmp_path / "t" / "last.pt", weights_only=False)
    assert 2 <= rows < 500 and ck["iteration"] == rows
    r = subprocess.run([*cmd, "--resume", "--iterations", "2"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert torch.load(tmp_path / "t" / "last.pt", weights_only=False)["iteration"] == rows + 2
    assert len(log.read_text().splitlines()) - 1 == rows + 2


def test_teacher_labels_only_the_marked_episodes_and_the_learner_still_drives():
    from dmca.agent.orca import OrcaPolicy

    cfg = TrainConfig(nav_layers=[32, 32])
    net = make_net(cfg)
    scen = [build("swap", n=4, trial=0), build("circle", n=4, trial=0)]
    gen = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    plain, _ = rollout(net, scen, 10, 0.99, 0.95, 0.0, gen())
    labelled, _ = rollout(net, scen, 10, 0.99, 0.95, 0.0, gen(), teacher=OrcaPolicy(),
                          teacher_episodes=np.array([True, False]))
    assert (plain.bc_label == -1).all()
    assert torch.equal(plain.action, labelled.action)  # labelling changes nothing the learner does
    lab = labelled.bc_label >= 0
    # rows of each step are episode-major: the swap's 4 agents, then the circle's 4 (all still driving)
    assert len(labelled) == 10 * 8
    per_step = lab.reshape(-1, 8)
    assert per_step[:, :4].all() and not per_step[:, 4:].any()
    assert int(labelled.bc_label.max()) < 11


def test_auxiliary_imitation_pulls_the_policy_towards_the_teacher():
    """PPO plus the teacher's cross-entropy must agree with the teacher more than the same PPO update alone."""
    from dmca.agent.orca import OrcaPolicy
    from dmca.training.train import ppo_update

    def agreement(coef: float) -> float:
        cfg = TrainConfig(nav_layers=[32, 32], lr=1e-3, epochs=4, minibatch=256, aux_bc_coef=coef)
        torch.manual_seed(0)
        net = make_net(cfg)
        s, _ = rollout(net, [build("swap", n=6, trial=0)], 40, 0.99, 0.95, 0.0, torch.Generator().manual_seed(0),
                       teacher=OrcaPolicy(), teacher_episodes=np.array([True]))
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
        for _ in range(10):
            out = ppo_update(net, opt, s, cfg, torch.Generator().manual_seed(1))
        assert ("bc_loss" in out) == (coef > 0)
        with torch.no_grad():
            logits, _ = net(s.ego, s.obs, s.obs_mask, s.comm, s.links.float() * s.cand_mask.float())
        return float((logits.argmax(-1) == s.bc_label).float().mean())

    with_teacher, without = agreement(1.0), agreement(0.0)
    assert with_teacher > without + 0.1, (with_teacher, without)


def test_anchor_kl_holds_the_update_near_the_start():
    """With the anchor term the same PPO steps leave the policy closer to where it started (actions and links)."""
    import copy

    from dmca.training.train import anchor_log_probs, ppo_update

    def drift(coef: float, min_agents: int = 0, max_agents: int = 0) -> tuple[float, float]:
        cfg = TrainConfig(nav_layers=[32, 32], lr=3e-3, epochs=6, minibatch=64, anchor_kl_coef=coef,
                          entropy_coef=0.0, link_entropy_coef=0.0, anchor_min_agents=min_agents,
                          anchor_max_agents=max_agents)
        torch.manual_seed(0)
        net = make_net(cfg)
        anchor = copy.deepcopy(net).requires_grad_(False)
        s, _ = rollout(net, [build("circle", n=6, trial=0)], 40, 0.99, 0.95, 0.0, torch.Generator().manual_seed(0))
        out = ppo_update(net, torch.optim.Adam(net.parameters(), lr=cfg.lr), s, cfg, torch.Generator().manual_seed(1),
                         anchor if coef > 0 else None)
        assert ("anchor_kl" in out) == (coef > 0)
        ref_a, ref_l = anchor_log_probs(anchor, s)
        new_a, new_l = anchor_log_probs(net, s)
        kl_a = float((ref_a.exp() * (ref_a - new_a)).sum(-1).mean())
        kl_l = float(((ref_l.exp() * (ref_l - new_l)).sum(-1) * s.cand_mask.float()).sum(-1).mean())
        return kl_a, kl_l

    free_a, free_l = drift(0.0)
    held_a, held_l = drift(20.0)
    assert held_a < 0.5 * free_a, (held_a, free_a)
    assert held_l < free_l, (held_l, free_l)
    # anchor_min_agents: a 6-agent episode is held from 6 agents up and free from 7 (as without the anchor)
    assert drift(20.0, min_agents=6) == (held_a, held_l)
    assert drift(20.0, min_agents=7) == (free_a, free_l)
    # anchor_max_agents, the converse: the 6-agent episode is held under a bound of 6 and free under one of 5
    assert drift(20.0, max_agents=6) == (held_a, held_l)
    assert drift(20.0, max_agents=5) == (free_a, free_l)
    assert drift(20.0, min_agents=6, max_agents=6) == (held_a, held_l)


def test_comm_goal_fine_tune_starts_from_the_same_policy(tmp_path):
    """A comm_goal run widens its paper-width start with zero weights: the first rollout is the start's own."""
    from dmca.training.train import init_state

    base = TrainConfig(nav_layers=[32, 32], seed=3)
    torch.manual_seed(0)
    start = make_net(base)
    path = tmp_path / "start.pt"
    torch.save({"model": start.state_dict()}, path)  # the trainer's format, as init_checkpoint reads it
    wide_cfg = TrainConfig(nav_layers=[32, 32], seed=3, comm_goal=True, init_checkpoint=str(path))
    wide = make_net(wide_cfg)
    wide.load_state_dict(init_state(wide_cfg))
    assert wide.comm_lstm.weight_ih.shape[1] == 12
    scen = [build("swap", n=4, trial=0), build("circle", n=6, trial=1)]
    a, sa = rollout(start, scen, 60, 0.99, 0.95, 0.0, torch.Generator().manual_seed(7))
    b, sb = rollout(wide, scen, 60, 0.99, 0.95, 0.0, torch.Generator().manual_seed(7))
    assert b.comm.shape[-1] == 12 and a.comm.shape[-1] == 10
    assert torch.equal(a.action, b.action) and torch.equal(a.links, b.links)
    assert sa.links_per_agent_step == sb.links_per_agent_step > 0
    assert bool((b.comm[..., 10:] != 0).any())  # the goals were communicated, and ignored so far


def test_select_checkpoint_counts_the_target_cells_by_the_evaluations_own_check():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "scripts" / "select_checkpoint.py"
    spec = importlib.util.spec_from_file_location("select_checkpoint", path)
    sel = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sel)
    limits = dict(zip((4, 6, 10, 20, 30), (111.1, 113.3, 138.6, 312.4, 343.2)))  # 1.1 x the steps
    cells = {f"circle:{n}:0.5": {"success_rate": 1.0, "collision_rate": 0.0, "makespan": limits[n] - 0.5}
             for n in limits}
    cells.update({f"swap:{n}:0.5": {"success_rate": 1.0, "collision_rate": 0.0, "makespan": float("nan")}
                  for n in limits})  # the swap target gives no steps
    cells["random:10:None"] = {"success_rate": 0.0, "collision_rate": 1.0, "makespan": float("nan")}
    assert sel.target_cells_passed(cells) == 10
    cells["circle:4:0.5"]["makespan"] = 112.0  # over 1.1 x 101
    cells["circle:30:0.5"].update(success_rate=0.98, collision_rate=0.02)  # SR meets 0.98, CR not <= 0.01
    cells["swap:30:0.5"]["success_rate"] = 0.92  # under 0.93
    cells["circle:20:0.5"]["makespan"] = float("nan")  # not every agent arrived
    assert sel.target_cells_passed(cells) == 6
    del cells["swap:4:0.5"]["makespan"]  # an entry scored before makespans were kept
    assert sel.target_cells_passed(cells) is None



def test_sample_temperature_draws_and_scores_the_sharpened_policy():
    """At temperature T the rollout samples softmax(logits / T) for actions and links, and the stored log-
    probabilities are those of that distribution (what the PPO ratio divides by); T < 1 picks likelier actions."""
    from dmca.training.rollout import link_logp

    torch.manual_seed(0)
    net = make_net(TrainConfig(nav_layers=[32, 32]))
    with torch.no_grad():  # a fresh net is near uniform, where every temperature looks alike: make it peaked
        net.policy_head.weight.mul_(30.0)
        net.link_mlp[-1].weight.mul_(30.0)
    scen = [build("circle", n=6, trial=0), build("swap", n=4, trial=1)]
    mean_logp = {}
    for t in (1.0, 0.4):
        s, _ = rollout(net, scen, 40, 0.99, 0.95, 0.0, torch.Generator().manual_seed(3), temperature=t)
        with torch.no_grad():
            logits, _ = net(s.ego, s.obs, s.obs_mask, s.comm, s.links.float() * s.cand_mask.float())
            want = torch.log_softmax(logits / t, -1).gather(-1, s.action[:, None]).squeeze(-1)
            want = want + link_logp(net.link_logits(s.cand) / t, s.links, s.cand_mask)
        assert torch.allclose(s.logp, want, atol=1e-5)
        with torch.no_grad():  # the action's own probability under the network's untempered distribution
            mean_logp[t] = float(torch.log_softmax(logits, -1).gather(-1, s.action[:, None]).mean())
    assert mean_logp[0.4] > mean_logp[1.0] + 0.1, mean_logp


def test_episode_weighting_shifts_the_update_towards_small_episodes():
    """Rows carry their episode's agent count; with episode_weight_power > 0 the policy-gradient term of a
    small episode's rows is weighted up, so the update moves its actions more than the unweighted one does,
    while a batch of equal-sized episodes is updated exactly as without weighting."""
    from dmca.training.train import ppo_update

    def run(power: float, scenarios) -> tuple[float, float]:
        cfg = TrainConfig(nav_layers=[32, 32], lr=3e-4, epochs=2, minibatch=10_000, episode_weight_power=power)
        torch.manual_seed(0)
        net = make_net(cfg)
        s, _ = rollout(net, scenarios, 30, 0.99, 0.95, 0.0, torch.Generator().manual_seed(0))
        with torch.no_grad():
            before = torch.log_softmax(net(s.ego, s.obs, s.obs_mask, s.comm, s.links.float())[0], -1)
        ppo_update(net, torch.optim.Adam(net.parameters(), lr=cfg.lr), s, cfg, torch.Generator().manual_seed(1))
        with torch.no_grad():
            after = torch.log_softmax(net(s.ego, s.obs, s.obs_mask, s.comm, s.links.float())[0], -1)
        kl = (before.exp() * (before - after)).sum(-1)
        small = s.episode_agents == s.episode_agents.min()
        return float(kl[small].mean()), float(kl[~small].mean()) if (~small).any() else float("nan")

    mixed = [build("swap", n=2, trial=0), build("circle", n=12, trial=0)]
    (even_small, even_big), (weighted_small, weighted_big) = run(0.0, mixed), run(1.0, mixed)
    assert weighted_small / weighted_big > 1.25 * (even_small / even_big)
    same = [build("circle", n=6, trial=0), build("circle", n=6, trial=1)]
    assert run(0.0, same)[0] == pytest.approx(run(1.0, same)[0], rel=1e-5)


def test_scene_gamma_lengthens_the_horizon_of_the_named_scenario_only(tmp_path):
    # The discount does not touch sampling, so one seed gives the same actions in all three rollouts; only the
    # advantages of the episodes whose discount changed may move.
    cfg = _small(tmp_path)
    net = make_net(cfg)
    scen = [build("swap", n=2, trial=0), build("parked_column", n=6, trial=0)]
    runs = [rollout(net, scen, 60, g, 0.95, 0.0, torch.Generator().manual_seed(4))[0]
            for g in (0.98, np.array([0.98, 0.98]), np.array([0.98, 0.995]))]
    assert torch.equal(runs[0].action, runs[2].action)
    assert torch.equal(runs[0].adv, runs[1].adv)
    swap, column = runs[0].episode_agents == 2, runs[0].episode_agents == 6
    assert torch.equal(runs[0].adv[swap], runs[2].adv[swap])
    assert not torch.allclose(runs[0].adv[column], runs[2].adv[column])
    good = tmp_path / "good.toml"
    good.write_text("gamma = 0.98\nscene_gamma = { parked_column = 0.995 }\n")
    assert TrainConfig.load(good).scene_gamma == {"parked_column": 0.995}
