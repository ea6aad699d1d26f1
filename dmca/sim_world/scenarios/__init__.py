"""Built-in scenarios (DESIGN §5), one module each, behind one registry.

``build(name, n, radius, trial)`` returns trial ``trial`` of a scenario: the layout (drawn from the trial's
seed for the randomised ones) with every start jittered by up to 5 cm (seed ``trial``, trial 0 included;
``jitter=0`` for the exact layout). Headings point at the goals, ``v_pref`` is 1 m/s, the limit 500 steps.
Every built scenario passes :func:`dmca.sim_world.scenario_io.validate_scenario` (no overlapping starts or
goals, no start or goal inside an obstacle).

=================  ==========  ======  ==================================================================
name               default N   r (m)   what
=================  ==========  ======  ==================================================================
circle             10          0.5     evenly on a circle (R = 5 m for N <= 10, else 10 m), antipodal goals
swap               10          0.5     two columns 10 m apart, rows 1.5 m apart, swap row by row
formation          16          0.5     k x k grid (2 m), (row, col) -> (k-row+1, k-col+1)
random             10          U[.2,.5] 10 m square, start-goal >= 4 m
selcomm_random     8           0.3     10 m arena with 8 random disk obstacles, start-goal 8-10 m
group_swap         12          0.3     two groups of 6 swap past a slender wall (a line of disks)
obstacle_swap      8           0.3     swap with disk obstacles on the centre line
crossing           2           0.3     two single-file streams cross at a random angle in [30, 150] degrees
parked_column      17          0.5     a column parked at its goals; 2 robots dock into it, 2 go round it
=================  ==========  ======  ==================================================================
"""

from __future__ import annotations

import inspect
import math
from dataclasses import replace

from dmca.errors import UserError
from dmca.sim_world.scenario import Scenario
from dmca.sim_world.scenarios import (
    circle,
    crossing,
    formation,
    group_swap,
    obstacle_swap,
    parked_column,
    random,
    selcomm_random,
    swap,
)
from dmca.sim_world.scenarios._common import JITTER, ScenarioSpec, jitter_starts, layout_rng

SCENARIOS: dict[str, ScenarioSpec] = {
    m.SPEC.name: m.SPEC
    for m in (circle, swap, formation, random, selcomm_random, group_swap, obstacle_swap, crossing, parked_column)
}
"""Registry: scenario name -> :class:`ScenarioSpec`."""


def get_spec(name: str) -> ScenarioSpec:
    if name not in SCENARIOS:
        raise UserError(f"unknown scenario {name!r}; choose one of: {', '.join(SCENARIOS)} "
                        "(or give a scenario .json file)")
    return SCENARIOS[name]


def build(
    name: str,
    n: int | None = None,
    radius: float | None = None,
    trial: int = 0,
    jitter: float = JITTER,
    **kw: float,
) -> Scenario:
    """Trial ``trial`` of the built-in scenario ``name`` with ``n`` agents of ``radius`` metres (defaults from
    the registry). Extra keywords are the scenario's own parameters (e.g. ``R`` for ``circle``). Bad
    arguments raise a one-line :class:`UserError`."""
    spec = get_spec(name)
    n = spec.default_n if n is None else n
    if isinstance(n, bool) or not isinstance(n, int) or not spec.check_n(n):
        raise UserError(f"{name}: {n!r} agents is not valid; {name} takes {spec.valid_n}")
    if radius is None:
        radius = spec.default_radius
    elif not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0.0):
        raise UserError(f"{name}: agent radius must be a positive number of metres, got {radius!r}")
    if isinstance(trial, bool) or not isinstance(trial, int) or trial < 0:
        raise UserError(f"{name}: trial must be an integer >= 0, got {trial!r}")
    if not (math.isfinite(jitter) and jitter >= 0.0):
        raise UserError(f"{name}: jitter must be >= 0 metres, got {jitter!r}")
    params = inspect.signature(spec.builder).parameters
    allowed = [p for p in params if p not in ("n", "radius", "rng")]
    for key, val in kw.items():
        if key not in allowed:
            raise UserError(f"{name}: unknown parameter {key!r}; parameters: {', '.join(allowed) or 'none'}")
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
            raise UserError(f"{name}: parameter {key} must be a finite number, got {val!r}")
    rng = layout_rng(spec, trial) if spec.randomised else None
    s = spec.builder(n, None if radius is None else float(radius), rng, **kw)
    s = jitter_starts(s, trial, jitter)
    s = replace(s, name=f"{s.name}-t{trial}")
    from dmca.sim_world.scenario_io import validate_scenario

    validate_scenario(s, source=name)
    return s


__all__ = ["SCENARIOS", "ScenarioSpec", "build", "get_spec", "JITTER", "jitter_starts"]
