"""The skill phase before PPO (training/skill_phase.py): a teacher's skill taught on its rows, the rest held."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dmca.training.column_teacher import ColumnEndTeacher
from dmca.training.config import TrainConfig
from dmca.training.curriculum import curriculum_entries
from dmca.training.skill_phase import skill_phase
from dmca.training.train import make_net, make_teacher, train

torch.set_num_threads(1)


def _cfg(tmp_path, start, **kw) -> TrainConfig:
    base = dict(name="skill", out_dir=str(tmp_path), seed=4, threads=1, nav_layers=[32, 32], bc_episodes=0,
                init_checkpoint=str(start), curriculum="stage35", phase2_max_agents=10, episodes_per_iter=6,
                train_max_steps=70, aux_bc_teacher="column_right", aux_bc_scenarios=["parked_column"],
                teacher_steps=120, teacher_rounds=2, teacher_hold_batches=2, teacher_lr=3e-3, iterations=0,
                validate_every=1000)
    base.update(kw)
    return TrainConfig(**base)


def _start(tmp_path):
    torch.manual_seed(0)
    net = make_net(TrainConfig(nav_layers=[32, 32], seed=4))
    path = tmp_path / "start.pt"
    torch.save({"model": net.state_dict()}, path)  # the trainer's format, as init_checkpoint reads it
    return net, path


def _drift(a, b) -> float:
    return max(float((pa - pb).abs().max()) for pa, pb in zip(a.parameters(), b.parameters()))


def test_the_skill_phase_teaches_the_labels_and_the_hold_keeps_the_rest_closer(tmp_path):
    start, path = _start(tmp_path)
    out = {}
    for hold in (0.0, 5.0):
        net = make_net(_cfg(tmp_path, path))
        net.load_state_dict(start.state_dict())
        st = skill_phase(net, _cfg(tmp_path, path, teacher_hold_coef=hold), ColumnEndTeacher("right"),
                         torch.Generator().manual_seed(1), lambda msg: None)
        assert st["round"] == 1 and st["labelled_rows"] > st["new_rows"] > 0
        assert st["agree_after"] > st["agree_start"] + 0.1, st
        out[hold] = st["hold_kl"]
    assert out[5.0] < out[0.0], out


def test_a_run_with_a_skill_phase_saves_it_and_ppo_starts_there(tmp_path):
    start, path = _start(tmp_path)
    cfg = _cfg(tmp_path, path)
    run = train(cfg)
    skill = torch.load(run / "skill_phase.pt", weights_only=False)["model"]
    last = torch.load(run / "last.pt", weights_only=False)["model"]
    assert all(torch.equal(skill[k], last[k]) for k in skill)  # no PPO iteration: the run ends where it taught
    assert not all(torch.equal(skill[k], v) for k, v in start.state_dict().items())
    assert "skill phase round 1" in (run / "train.log").read_text()


def test_a_policy_teacher_is_distilled_on_its_crowds_and_the_start_holds_the_smaller_ones(tmp_path):
    start, path = _start(tmp_path)
    torch.manual_seed(9)
    other = make_net(TrainConfig(nav_layers=[32, 32], seed=9))
    with torch.no_grad():  # a teacher that plainly differs from the start: a sharper action head of its own
        other.policy_head.weight.mul_(4.0)
    teacher_path = tmp_path / "teacher.pt"
    torch.save({"model": other.state_dict()}, teacher_path)
    cfg = _cfg(tmp_path, path, aux_bc_scenarios=["swap"], teacher_checkpoint=str(teacher_path),
               teacher_min_agents=10, teacher_hold_coef=1.0)
    net = make_net(cfg)
    net.load_state_dict(start.state_dict())
    st = skill_phase(net, cfg, make_teacher(cfg), torch.Generator().manual_seed(1), lambda msg: None)
    assert st["teacher_kl_after"] < 0.7 * st["teacher_kl_before"], st
    assert st["agree_after"] > st["agree_start"], st
    assert st["hold_kl"] < st["teacher_kl_before"], st  # the small crowds stay nearer the start than the teacher


def test_the_skill_phase_scenes_keep_only_the_agent_counts_asked_for():
    entries = curriculum_entries("stage35", ["swap"], min_agents=10, max_agents=24)
    assert entries and all(name == "swap" and ns and all(10 <= n <= 24 for n in ns) for name, ns, _, _ in entries)
    every = curriculum_entries("stage35", ["swap", "random"])
    assert {n for _, ns, _, _ in every for n in ns} > {n for _, ns, _, _ in entries for n in ns}
    assert curriculum_entries("stage35", ["swap"], min_agents=31) == []


def test_the_right_and_left_hand_teachers_pick_one_end_per_side_wherever_the_robot_stands():
    from dmca.sim_world.scenarios import build
    from dmca.training.column_teacher import detour_target, find_column

    col = find_column(build("parked_column", n=10, trial=0))
    ys = np.linspace(col.y_lo - 1.0, col.y_hi + 1.0, 9)
    for agent in np.flatnonzero(col.trapped):
        side = col.side[agent]
        mid = 0.5 * (col.y_lo + col.y_hi)
        # right hand of a robot facing -x (side +1) is +y; of one facing +x, -y; the left hand the other way
        for rule, sign in (("right", side), ("left", -side)):
            aims = [detour_target(col, agent, np.array([side * 3.0, y]), 0.5, rule) for y in ys]
            assert all(np.sign(a[1] - mid) == sign for a in aims)
        nearer = [detour_target(col, agent, np.array([side * 3.0, y]), 0.5) for y in ys]
        assert {np.sign(a[1] - mid) for a in nearer} == {-1.0, 1.0}
    with pytest.raises(ValueError, match="end_rule"):
        ColumnEndTeacher("up")
