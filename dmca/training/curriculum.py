"""Which scenarios training episodes are drawn from, by phase (paper §V-A: up to four agents first, then
more agents and mixed scenarios). Every draw is reproducible from (seed, iteration)."""

from __future__ import annotations

import numpy as np

from dmca.sim_world.scenario import Scenario
from dmca.sim_world.scenarios import build

# (scenario, agent counts, radii, weight)
PHASE1 = [
    ("circle", (2, 3, 4), (0.2, 0.5), 2.0),
    ("swap", (2, 4), (0.5,), 1.0),
    ("random", (2, 3, 4), (None,), 2.0),
]
PHASE2 = [
    ("circle", (4, 6, 8, 10, 12, 16, 20), (0.2, 0.5), 3.0),
    ("swap", (4, 6, 8, 10, 14, 20), (0.5,), 2.0),
    ("random", (4, 6, 8, 12, 16, 20), (None,), 2.0),
    ("obstacle_swap", (8,), (None,), 0.5),
    ("selcomm_random", (8, 16), (None,), 0.5),
    ("formation", (9,), (None,), 0.25),
    ("group_swap", (12,), (None,), 0.25),
]
# Fine-tuning table: the dense symmetric layouts where the first stage failed (circle r = 0.5 with 10+ agents,
# swaps) get most of the weight; the rest stays in so earlier skills are not forgotten.
PHASE2_DENSE = [
    ("circle", (10, 12, 16, 20, 24), (0.5,), 3.0),
    ("circle", (6, 10, 20), (0.2,), 0.75),
    ("swap", (6, 8, 10, 14, 20, 24), (0.5,), 3.0),
    ("random", (8, 12, 16, 20), (None,), 1.0),
    ("obstacle_swap", (8,), (None,), 0.25),
    ("selcomm_random", (8, 16), (None,), 0.25),
    ("formation", (9,), (None,), 0.25),
    ("group_swap", (12,), (None,), 0.25),
]
# Third stage: the dense table still holds the most weight and now reaches 30 agents (circle and swap at
# N = 30 were the cells left failing), and random crowds, SelComm and group swap, which the dense table had
# weighted down and which regressed, come back; small circles stay in for time to goal at N = 4 and 6.
PHASE3 = [
    ("circle", (4, 6), (0.5,), 1.0),
    ("circle", (10, 16, 20, 24, 30), (0.5,), 3.0),
    ("circle", (10, 20, 30), (0.2,), 0.5),
    ("swap", (10, 14, 20, 24, 30), (0.5,), 3.0),
    ("random", (8, 12, 16, 20, 24, 30), (None,), 1.5),
    ("selcomm_random", (8, 16, 24), (None,), 0.5),
    ("group_swap", (12,), (None,), 0.5),
    ("obstacle_swap", (8,), (None,), 0.25),
    ("formation", (9,), (None,), 0.25),
]
# Sixth stage: after stage 5 the cells left failing were swaps at N = 20 and 30 and the circle at N = 30, so
# the 20-30-agent swaps and circles carry over half the weight; small circles stay for time to goal at N = 4
# and 6, and the rest is kept at stage 3's level so it is not forgotten.
PHASE6 = [
    ("circle", (4, 6), (0.5,), 1.0),
    ("circle", (10, 16), (0.5,), 1.0),
    ("circle", (20, 24, 30), (0.5,), 2.5),
    ("circle", (10, 20, 30), (0.2,), 0.5),
    ("swap", (10, 14), (0.5,), 1.0),
    ("swap", (20, 24, 30), (0.5,), 3.5),
    ("random", (8, 12, 16, 20, 24, 30), (None,), 1.0),
    ("selcomm_random", (8, 16, 24), (None,), 0.25),
    ("group_swap", (12,), (None,), 0.5),
    ("obstacle_swap", (8,), (None,), 0.25),
    ("formation", (9,), (None,), 0.25),
]
# Eighth stage, an experiment: in the 30-agent swap the learned policy splits the columns round their ends where
# ORCA weaves them through each other; is it a habit the circles teach? No circle above the small ones of phase 1
# (a quarter of every batch). (Stage 8c: 45 iterations of it did not change the split; RESULTS.md §7.)
PHASE8_NO_CIRCLES = [
    ("swap", (4, 6, 10, 14), (0.5,), 1.5),
    ("swap", (20, 24, 30), (0.5,), 4.0),
    ("random", (8, 12, 16, 20, 24, 30), (None,), 1.5),
    ("selcomm_random", (8, 16, 24), (None,), 0.5),
    ("group_swap", (12,), (None,), 0.5),
    ("obstacle_swap", (8,), (None,), 0.5),
    ("formation", (9, 16), (None,), 0.5),
]
# Twelfth stage: stage 6's table with the small circles weighted up. Time to goal at N = 4 / 6 is the one pair of
# target cells no stage since 2 has moved; circles of 4-8 agents hold ~1.5 % of a stage-6 batch's agent-steps
# (9 % of its episodes, with phase 1's quarter), so the small roundabout barely reaches the gradient. Here they
# hold ~7.5 % (29 % of the episodes); everything else keeps stage 6's weights. (Stage 12a: 92 iterations of it did
# not move that time; RESULTS.md §7.)
PHASE12 = [("circle", (4, 6, 8), (0.5,), 7.0)] + [t for t in PHASE6 if not (t[0] == "circle" and t[1] == (4, 6))]
# Fifteenth stage: the shipped policy drives into a crossing neighbour in 10-12 % of 2-agent random crowds (ORCA
# and our ga3c: 0-5 %), the same collisions that cost it the dense random crowds and the 30-agent swap. Stage 6's
# table with random crowds weighted up, small ones (2-6 agents) added, and SelComm's crowds doubled; 'stage15b'
# weights them up further. (RESULTS.md §7, stage 15.)
_NOT_CROWDS = [t for t in PHASE6 if t[0] not in ("random", "selcomm_random")]
PHASE15 = _NOT_CROWDS + [
    ("random", (2, 3, 4, 6), (None,), 1.5),
    ("random", (8, 12, 16, 20, 24, 30), (None,), 2.0),
    ("selcomm_random", (8, 16, 24), (None,), 0.5),
]
PHASE15B = _NOT_CROWDS + [
    ("random", (2, 3, 4, 6), (None,), 3.0),
    ("random", (8, 12, 16, 20, 24, 30), (None,), 3.0),
    ("selcomm_random", (8, 16, 24), (None,), 0.75),
]
# Sixteenth stage: a controlled two-robot crossing (scenario `crossing`, 100 trials) showed what the random crowds
# hide: at crossing angles of 30-150 degrees 43 % of the shipped policy's agents collide (ORCA: none). Stage 6's
# table plus such crossings of 2-8 agents at three radii; 'stage16b' doubles their weight.
PHASE16 = PHASE6 + [("crossing", (2, 4, 6, 8), (0.2, 0.3, 0.5), 2.0)]
PHASE16B = PHASE6 + [("crossing", (2, 4, 6, 8), (0.2, 0.3, 0.5), 4.0)]
# Seventeenth stage: stage 16b's crossings (25 % of phase 2's episodes) halved the collisions of two crossing
# robots in 42 minutes (37 % -> 18 %) without losing a target cell; 'stage17' doubles them again (40 %).
PHASE17 = PHASE6 + [("crossing", (2, 4, 6, 8), (0.2, 0.3, 0.5), 8.0)]
# Thirty-second stage: from stage 27 to 29 the reported 30-agent swap fell (SR 0.905 -> 0.865, CR 0.010 -> 0.058)
# while the small circles sped up. In stage 17's table the 30-agent swap is ~5 % of a batch's episodes; here one
# more swap entry of 30 agents alone lifts it to ~13 %, everything else at stage 17's weights.
PHASE32 = PHASE17 + [("swap", (30,), (0.5,), 3.5)]
# Thirty-fourth stage: on held-out 30-agent swaps (trials 300-319) 31 of the shipped policy's 70 failed robots were
# stuck 14-21 m from their goals, 2-4 m behind the far team's column, which had parked and walled them in; 11 timed
# out; most of the 28 collisions were neighbours docking into adjacent slots. Scenario `parked_column` isolates both
# (at 17 robots its column has the swap-30's 15 rows; at 6 and 10 the way round is metres, not twenty). 'stage34'
# adds it to stage 32's table at ~7 % of a batch's episodes, 'stage34b' at ~14 %.
PHASE34 = PHASE32 + [("parked_column", (6, 10, 17), (0.5,), 2.6)]
PHASE34B = PHASE32 + [("parked_column", (6, 10, 17), (0.5,), 5.8)]
# Thirty-fifth stage: stage 34a's pick drove into the obstacle swap's disks (SR 0.94 -> 0.74 reported), a scene at
# ~1 % of stage 34's episodes; 'stage35' / 'stage35b' add obstacle swaps of 8 and 12 robots at ~6 % / ~11 % of a
# batch's episodes.
PHASE35 = PHASE34 + [("obstacle_swap", (8, 12), (None,), 2.0)]
PHASE35B = PHASE34 + [("obstacle_swap", (8, 12), (None,), 4.0)]
CURRICULA = {"mixed": PHASE2, "dense": PHASE2_DENSE, "stage3": PHASE3, "stage6": PHASE6,
             "no_circles": PHASE8_NO_CIRCLES,
             "stage12": PHASE12, "stage15": PHASE15, "stage15b": PHASE15B,
             "stage16": PHASE16, "stage16b": PHASE16B, "stage17": PHASE17, "stage32": PHASE32,
             "stage34": PHASE34, "stage34b": PHASE34B, "stage35": PHASE35, "stage35b": PHASE35B}

# Where ORCA does not deadlock: asymmetric layouts for the imitation data (the issue asks for this).
IMITATION = [
    ("random", (2, 3, 4, 6, 8, 10, 12), (None,), 3.0),
    ("swap", (2, 4, 6), (0.5,), 1.0),
    ("selcomm_random", (8,), (None,), 0.5),
    ("obstacle_swap", (8,), (None,), 0.5),
]


def draw_episodes(table, rng: np.random.Generator, count: int, max_agents: int | None = None) -> list[Scenario]:
    """``count`` episodes drawn from ``table`` (entries of (name, agent counts, radii, weight)): an entry by weight,
    then a count and a radius uniformly, a fresh trial each; draws above ``max_agents`` are drawn again."""
    w = np.array([t[3] for t in table], dtype=float)
    out = []
    while len(out) < count:
        name, ns, radii, _ = table[rng.choice(len(table), p=w / w.sum())]
        n = ns[rng.integers(len(ns))]
        if max_agents is not None and n is not None and n > max_agents:
            continue
        r = radii[rng.integers(len(radii))]
        trial = int(rng.integers(1 << 30))
        kw = {}
        if n is not None:
            kw["n"] = int(n)
        if r is not None:
            kw["radius"] = float(r)
        out.append(build(name, trial=trial, **kw))
    return out


def _fixed(spec: str, rng: np.random.Generator, count: int) -> list[Scenario]:
    """``count`` trials of one scenario given as 'NAME', 'NAME:N' or 'NAME:N:KEY=VALUE:...'."""
    name, *rest = spec.split(":")
    kw: dict = {}
    for part in rest:
        if "=" in part:
            key, _, value = part.partition("=")
            kw[key] = float(value)
        elif part:
            kw["n"] = int(part)
    return [build(name, trial=int(rng.integers(1 << 30)), **kw) for _ in range(count)]


def curriculum_entries(curriculum: str, scenarios: list[str], min_agents: int = 0,
                       max_agents: int | None = None) -> list:
    """The entries of table ``curriculum`` (a key of ``CURRICULA``) whose scenario is one of ``scenarios``, each
    keeping only its agent counts in [min_agents, max_agents] (an entry left with none is dropped; a count of None,
    a scene without one, is kept only when min_agents is 0)."""
    out = []
    for name, ns, radii, w in CURRICULA[curriculum]:
        if name not in scenarios:
            continue
        kept = tuple(n for n in ns if (min_agents == 0 if n is None else
                                       min_agents <= n and (max_agents is None or n <= max_agents)))
        if kept:
            out.append((name, kept, radii, w))
    return out


def training_batch(iteration: int, count: int, seed: int, phase1_iters: int, max_agents: int,
                   fixed: str = "", curriculum: str = "mixed") -> list[Scenario]:
    """The episodes of one PPO iteration (``fixed``: only that scenario, see TrainConfig.train_scenario;
    ``curriculum``: which phase-2 table, a key of ``CURRICULA``)."""
    rng = np.random.default_rng([seed, iteration, 1])
    if fixed:
        return _fixed(fixed, rng, count)
    if iteration < phase1_iters:
        return draw_episodes(PHASE1, rng, count)
    # Keep a quarter of small episodes so phase-1 skills are not forgotten.
    small = count // 4
    return draw_episodes(PHASE1, rng, small) + draw_episodes(CURRICULA[curriculum], rng, count - small, max_agents)


def imitation_batch(count: int, seed: int, fixed: str = "") -> list[Scenario]:
    """Episodes for the ORCA warm start."""
    rng = np.random.default_rng([seed, 2])
    return _fixed(fixed, rng, count) if fixed else draw_episodes(IMITATION, rng, count)


def validation_set() -> list[Scenario]:
    """Fixed scenarios for model selection (never used for the reported results' trials 0-19 choice)."""
    out = []
    for n in (4, 6, 10, 20):
        for trial in (100, 101):
            out.append(build("circle", n=n, radius=0.5, trial=trial))
    for n in (6, 10):
        out.append(build("swap", n=n, radius=0.5, trial=100))
    for trial in (100, 101):
        out.append(build("random", n=10, trial=trial))
    out.append(build("obstacle_swap", n=8, trial=100))
    return out
