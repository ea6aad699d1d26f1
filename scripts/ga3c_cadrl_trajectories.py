"""Same starts, both simulators: how far ``ga3c-cadrl`` in our engine drifts from GA3C-CADRL in its own.

Two steps, two virtual environments (the first needs gym-collision-avoidance and TensorFlow)::

    /work/peervenv/bin/python scripts/ga3c_cadrl_trajectories.py --peer FILE.json ... --npz OUT.npz
    .venv/bin/python scripts/ga3c_cadrl_trajectories.py FILE.json ... --npz OUT.npz

The first runs the package's simulator (``/work/shared/tools/ga3c_peer``'s agent construction) on each scenario
file with **no** start jitter and records every agent's position at every step; the second runs our engine on
the same exact layouts and prints, per file, the largest position difference over all agents at steps 10, 50,
100 and at the end, the first step at which any agent is more than 1 cm off, and both simulators' outcomes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

PEER = Path("/work/shared/tools/ga3c_peer")


def run_peer(files: list[str], out: Path) -> None:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    os.environ.setdefault("GYM_CONFIG_PATH", str(PEER / "ga3c_peer_config.py"))
    os.environ.setdefault("GYM_CONFIG_CLASS", "Peer")
    if not hasattr(np, "bool8"):
        np.bool8 = np.bool_
    sys.path.insert(0, str(PEER))
    from ga3c_peer import build
    from gym_collision_avoidance.experiments.src.env_utils import create_env

    env = create_env()
    data = {}
    for f in files:
        sc = json.loads(Path(f).read_text())
        n = len(sc["agents"])
        env.set_agents(build(sc, np.random.RandomState(0), jitter=0.0))
        env.reset()
        ags = env.unwrapped.agents
        traj = [np.array([a.pos_global_frame.copy() for a in ags[:n]])]
        for _ in range(sc.get("max_steps", 500)):
            _, _, done, _, _ = env.step(None)
            traj.append(np.array([a.pos_global_frame.copy() for a in ags[:n]]))
            if done:
                break
        key = Path(f).stem
        data[f"{key}/pos"] = np.asarray(traj)
        data[f"{key}/goal"] = np.array([a.is_at_goal for a in ags[:n]])
        data[f"{key}/collision"] = np.array([a.in_collision for a in ags[:n]])
        print(f"{key}: {len(traj) - 1} steps", file=sys.stderr)
    np.savez_compressed(out, **data)


def compare(files: list[str], npz: Path) -> None:
    from dmca.agent.ga3c_cadrl import MAX_OTHERS, Ga3cCadrlPolicy
    from dmca.sim_world.engine import run_episodes
    from dmca.sim_world.scenario_io import load_scenario
    from dmca.sim_world.sensing import SensingSpec

    peer = np.load(npz)
    policy = Ga3cCadrlPolicy()
    for sensing_name, spec in (("ours", SensingSpec()), ("package", SensingSpec(1000.0, MAX_OTHERS))):
        for f in files:
            key = Path(f).stem
            rec = run_episodes([load_scenario(f)], policy, seed=0, sensing=spec)[0]
            mine = np.asarray(rec.positions)
            theirs = peer[f"{key}/pos"]
            t = min(len(mine), len(theirs))
            err = np.hypot(*(mine[:t] - theirs[:t]).transpose(2, 0, 1)).max(axis=1)
            off = np.nonzero(err > 0.01)[0]
            print(json.dumps({
                "file": key, "sensing": sensing_name, "steps_compared": int(t),
                "max_err_m": {str(s): float(err[min(s, t - 1)]) for s in (10, 50, 100)} | {"end": float(err[-1])},
                "first_step_over_1cm": int(off[0]) if off.size else None,
                "ours_goal": int(np.sum(rec.goal_step >= 0)), "ours_collisions": int(np.sum(rec.collision_step >= 0)),
                "peer_goal": int(peer[f"{key}/goal"].sum()), "peer_collisions": int(peer[f"{key}/collision"].sum()),
            }), flush=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("files", nargs="+")
    p.add_argument("--npz", type=Path, required=True)
    p.add_argument("--peer", action="store_true", help="record the package's trajectories (its own venv)")
    a = p.parse_args()
    if a.peer:
        run_peer(a.files, a.npz)
    else:
        compare(a.files, a.npz)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
