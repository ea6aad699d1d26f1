"""Crossing: two single-file streams meet at the origin at an angle drawn per trial (not in the paper).

Stream A travels along +x, stream B along a direction turned by ``theta`` from it, with ``|theta|`` uniform in
``[angle_min, angle_max]`` degrees and its sign (B from the left or the right) a coin flip. The first agent
of each stream starts ``distance`` m before the origin (stream B's shifted by an offset uniform in
``[-offset, offset]`` m, so the two do not always arrive together); the others follow ``spacing`` m apart,
and each agent's goal is its start mirrored through the origin. With two agents this is the plain
two-robot crossing that a random crowd is made of, at every angle a robot meets; with ``theta`` near 180
degrees it becomes the head-on swap.
"""

from __future__ import annotations

import numpy as np

from dmca.sim_world.scenario import Scenario
from dmca.sim_world.scenarios._common import ScenarioSpec, require


def crossing(n: int, radius: float, rng: np.random.Generator | None = None, angle_min: float = 30.0,
             angle_max: float = 150.0, distance: float = 5.0, spacing: float = 1.5,
             offset: float = 1.0) -> Scenario:
    """``n`` even, half per stream; angles in degrees, lengths in metres."""
    assert rng is not None
    require(n >= 2 and n % 2 == 0, f"crossing: needs an even number of agents >= 2, got {n}")
    require(10.0 <= angle_min <= angle_max <= 180.0,
            f"crossing: need 10 <= angle_min <= angle_max <= 180 degrees, got {angle_min:g} and {angle_max:g}")
    require(spacing >= 2.0 * radius + 0.2,
            f"crossing: agents of radius {radius:g} m overlap {spacing:g} m apart in a stream; "
            f"use spacing >= {2.0 * radius + 0.2:.2f}")
    require(0.0 <= offset < distance - 2.0 * radius,
            f"crossing: offset {offset:g} m must be >= 0 and below distance - 2 r = {distance - 2.0 * radius:g} m")
    theta = np.deg2rad(rng.uniform(angle_min, angle_max)) * (1.0 if rng.random() < 0.5 else -1.0)
    shift = rng.uniform(-offset, offset)
    m = n // 2
    back = np.arange(m) * spacing
    starts, goals = [], []
    for direction, lead in ((0.0, distance), (theta, distance + shift)):
        u = np.array([np.cos(direction), np.sin(direction)])
        d = (lead + back)[:, None]
        starts.append(-d * u)
        goals.append(d * u)
    return Scenario.make(f"crossing-{n}", np.concatenate(starts), np.concatenate(goals), radius)


SPEC = ScenarioSpec(
    name="crossing",
    builder=crossing,
    default_n=2,
    default_radius=0.3,
    valid_n="even N >= 2 (half per stream)",
    check_n=lambda n: n >= 2 and n % 2 == 0,
    description="two single-file streams cross at the origin at a random angle in [30, 150] degrees",
    paper="none (the two-robot crossing that random crowds are made of)",
    randomised=True,
    stream=3,
    params={"angle_min": 30.0, "angle_max": 150.0, "distance": 5.0, "spacing": 1.5, "offset": 1.0},
)
