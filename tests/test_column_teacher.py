"""The teacher of the way round a parked column (training/column_teacher.py), driven in the real engine."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dmca.agent.orca import OrcaPolicy
from dmca.sim_world.dynamics import discrete_to_command
from dmca.sim_world.engine import BatchedEngine
from dmca.sim_world.scenarios import build
from dmca.training.column_teacher import ColumnEndTeacher, find_column, velocity_action
from dmca.training.config import TrainConfig
from dmca.training.rollout import rollout
from dmca.training.train import make_net

N = 10
TRIALS = range(300, 310)


def _drive(label_fn) -> tuple[int, int]:
    """Trapped robots home and collided when ``label_fn(engine, rows, obs)`` gives every moving robot's action."""
    scen = [build("parked_column", n=N, trial=t, docking=0, trapped=2) for t in TRIALS]
    engine = BatchedEngine(scen, record=False)
    while not engine.done:
        rows = np.flatnonzero(engine.active_agents().reshape(-1))
        obs = engine.observation.take(rows)
        speed, dpsi = discrete_to_command(label_fn(scen, rows, obs), obs.v_pref)
        engine.apply(rows, speed, dpsi)
    trapped = np.zeros_like(engine.at_goal)
    trapped[:, N - 2:] = True
    return int((engine.at_goal & trapped).sum()), int((engine.collided & trapped).sum())


@pytest.mark.parametrize("end_rule", ["nearer", "right", "left"])
def test_the_teacher_brings_the_trapped_robots_round_the_column_where_orca_stays_stuck(end_rule):
    teacher = ColumnEndTeacher(end_rule)
    home, collided = _drive(lambda scen, rows, obs: teacher.labels(obs, scen, rows // N, rows % N))
    assert (home, collided) == (20, 0)
    orca = OrcaPolicy()
    v = lambda obs: orca.velocities(obs)  # noqa: E731
    home_orca, _ = _drive(lambda scen, rows, obs: np.array(
        [velocity_action(u, h, p) for u, h, p in zip(v(obs), obs.heading, obs.v_pref)]))
    assert home_orca <= 2


def test_the_column_is_read_off_the_scenario_and_only_robots_across_it_are_trapped():
    sc = build("parked_column", n=N, trial=0)  # 6 parked, 2 docking, 2 trapped
    col = find_column(sc)
    assert col is not None and abs(col.x) < 1e-9
    assert col.trapped.tolist() == [False] * 8 + [True] * 2
    assert col.y_hi - col.y_lo == (N - 2 - 1) * 1.5  # the empty slots are part of the column
    assert find_column(build("swap", n=6, trial=0)) is None


def test_rollout_labels_only_the_trapped_robots_of_the_marked_episodes(tmp_path):
    cfg = TrainConfig(out_dir=str(tmp_path), threads=1)
    scen = [build("parked_column", n=N, trial=1), build("swap", n=4, trial=1)]
    s, _ = rollout(make_net(cfg), scen, 40, 0.98, 0.95, 0.0, torch.Generator().manual_seed(0),
                   teacher=ColumnEndTeacher(), teacher_episodes=np.array([True, True]))
    labelled = s.bc_label >= 0
    assert 0 < int(labelled.sum()) <= 2 * 40
    assert bool((s.episode_agents[labelled] == N).all())
