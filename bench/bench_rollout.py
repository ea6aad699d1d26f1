"""Training rollout throughput: one PPO iteration's worth of episodes through ``dmca.training.rollout``, in
agent-steps per second, one torch thread.

The batch is fixed by (curriculum, seed, iteration), as in training, and the network is a checkpoint's, so two
commits can be compared on exactly the same samples (the printed agent-step count must agree between them).

Usage: ``.venv/bin/python bench/bench_rollout.py [--checkpoint models/checkpoints/dmca.shipped.pt]
[--curriculum stage17] [--seed 58] [--iteration 7] [--episodes 16] [--repeats 2]``; prints one JSON object.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

from dmca.training.curriculum import training_batch  # noqa: E402
from dmca.training.model import load_checkpoint  # noqa: E402
from dmca.training.rollout import rollout  # noqa: E402


def main(checkpoint: str, curriculum: str, seed: int, iteration: int, episodes: int, repeats: int) -> dict:
    torch.set_num_threads(1)
    net, _ = load_checkpoint(checkpoint)
    scenarios = training_batch(iteration, episodes, seed, phase1_iters=0, max_agents=30, curriculum=curriculum)
    walls, steps = [], 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        _, stats = rollout(net, scenarios, 500, 0.98, 0.95, 0.0, torch.Generator().manual_seed(0))
        walls.append(time.perf_counter() - t0)
        steps = stats.agent_steps
    return {"checkpoint": checkpoint, "curriculum": curriculum, "seed": seed, "iteration": iteration,
            "episodes": episodes, "agent_steps": steps, "best_wall_s": round(min(walls), 3),
            "agent_steps_per_s": round(steps / min(walls)), "machine": platform.processor() or platform.machine()}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default="models/checkpoints/dmca.shipped.pt")
    ap.add_argument("--curriculum", default="stage17")
    ap.add_argument("--seed", type=int, default=58)
    ap.add_argument("--iteration", type=int, default=7)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()
    print(json.dumps(main(a.checkpoint, a.curriculum, a.seed, a.iteration, a.episodes, a.repeats)))
