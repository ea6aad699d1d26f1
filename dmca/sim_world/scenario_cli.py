"""``dmca scenario``: list, show, save and check scenarios.

* ``dmca scenario list``: the built-in scenarios, their default and valid sizes;
* ``dmca scenario show NAME [--agents N] [--radius R] [--trial K] [--exact] [--param KEY=VALUE ...]``:
  print trial K of a built-in scenario as a scenario JSON file;
* ``dmca scenario save NAME ... --out FILE``: write it to FILE (edit it, then ``dmca eval --scenario FILE``);
* ``dmca scenario check FILE``: validate a scenario file (exit code 2 with a one-line reason if bad);
* ``dmca scenario suite``: the families of the general validation suite (``dmca eval --suite general``);
  ``dmca scenario show general/FAMILY --trial SEED`` prints scene SEED of a family (seeds: see
  ``dmca/evaluation/suite.py``; ``--agents``, ``--radius``, ``--exact`` and ``--param`` do not apply).
"""

from __future__ import annotations

import argparse
import math
import sys

from dmca.errors import UserError
from dmca.sim_world.scenario import Scenario


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION")
    sub.required = True
    sub.add_parser("list", help="list the built-in scenarios")
    sub.add_parser("suite", help="list the families of the general validation suite (general/FAMILY)")
    for name, text in (("show", "print a built-in scenario as JSON"),
                       ("save", "save a built-in scenario as JSON")):
        q = sub.add_parser(name, help=text)
        q.add_argument("name", help="scenario name (see: dmca scenario list) or general/FAMILY (see: dmca "
                                    "scenario suite)")
        q.add_argument("--agents", type=str, default=None, help="number of agents (default: the scenario's)")
        q.add_argument("--radius", type=str, default=None,
                       help="agent radius in metres (default: the scenario's)")
        q.add_argument("--trial", type=str, default="0",
                       help="trial id: layout and 5 cm start jitter seed (default 0)")
        q.add_argument("--exact", action="store_true", help="no start jitter (the exact, symmetric layout)")
        q.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                       help="a scenario parameter, e.g. R=7 for circle (repeatable)")
        if name == "save":
            q.add_argument("--out", required=True, help="output .json file")
    q = sub.add_parser("check", help="validate a scenario .json file")
    q.add_argument("file")


def _number(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise UserError(f"{what}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise UserError(f"{what}: must be finite, got {text}")
    return v


GENERAL_PREFIX = "general/"


def _build_general(args: argparse.Namespace) -> Scenario:
    from dmca.sim_world.scenarios.general import scene

    for flag, val in (("--agents", args.agents), ("--radius", args.radius), ("--exact", args.exact or None),
                      ("--param", args.param or None)):
        if val is not None:
            raise UserError(f"{flag} does not apply to {args.name} (a family draws its own scene); use --trial "
                            "SEED")
    try:
        seed = int(args.trial)
    except ValueError:
        raise UserError(f"--trial: {args.trial!r} is not an integer") from None
    return scene(args.name[len(GENERAL_PREFIX):], seed)


def _build(args: argparse.Namespace) -> Scenario:
    from dmca.sim_world.scenarios import build

    if args.name.startswith(GENERAL_PREFIX):
        return _build_general(args)
    n = None
    if args.agents is not None:
        try:
            n = int(args.agents)
        except ValueError:
            raise UserError(f"--agents: {args.agents!r} is not an integer") from None
    radius = None if args.radius is None else _number(args.radius, "--radius")
    try:
        trial = int(args.trial)
    except ValueError:
        raise UserError(f"--trial: {args.trial!r} is not an integer") from None
    params: dict[str, float] = {}
    for item in args.param:
        if "=" not in item:
            raise UserError(f"--param {item!r}: expected KEY=VALUE, e.g. R=7")
        key, val = item.split("=", 1)
        v = _number(val, f"--param {key}")
        params[key.strip()] = int(v) if v.is_integer() and "." not in val else v
    kw = {"jitter": 0.0} if args.exact else {}
    return build(args.name, n, radius, trial, **kw, **params)


def _list() -> None:
    from dmca.sim_world.scenarios import SCENARIOS

    print(f"{'name':<16} {'N':>4} {'radius':>8}  {'valid N':<44} description")
    for spec in SCENARIOS.values():
        r = "U[.2,.5]" if spec.default_radius is None else f"{spec.default_radius:g}"
        print(f"{spec.name:<16} {spec.default_n:>4} {r:>8}  {spec.valid_n:<44} {spec.description}")
    print("\nParameters (--param KEY=VALUE):")
    for spec in SCENARIOS.values():
        if spec.params:
            ps = ", ".join(k if v != v else f"{k}={v:g}" for k, v in spec.params.items())
            print(f"  {spec.name:<16} {ps}")
    print("\nThe general validation suite's procedural families (general/FAMILY): dmca scenario suite")


def _suite() -> None:
    from dmca.sim_world.scenarios.general import FAMILIES

    print(f"{'family':<28} {'N':>6} {'obstacles':>9}  description")
    for f in FAMILIES.values():
        print(f"{GENERAL_PREFIX + f.name:<28} {f'{f.n_range[0]}-{f.n_range[1]}':>6} "
              f"{'yes' if f.obstacles else 'no':>9}  {f.description}")
    print("\nEvery family: radius U[0.2, 0.5] m, v_pref U[0.5, 1.5] m/s per robot. Show one scene: dmca scenario "
          "show general/FAMILY --trial SEED. Run them: dmca eval --suite general (seeds: dmca/evaluation/suite.py).")


def run(args: argparse.Namespace) -> int:
    from dmca.sim_world.scenario_io import dumps_scenario, load_scenario, save_scenario

    if args.action == "list":
        _list()
    elif args.action == "suite":
        _suite()
    elif args.action == "show":
        sys.stdout.write(dumps_scenario(_build(args)))
    elif args.action == "save":
        s = _build(args)
        save_scenario(s, args.out)
        print(f"wrote {args.out}: {s.name}, {s.n_agents} agents, {s.n_obstacles} obstacles")
    elif args.action == "check":
        s = load_scenario(args.file)
        print(f"ok: {args.file}: {s.name}, {s.n_agents} agents, {s.n_obstacles} obstacles, "
              f"max_steps {s.max_steps}")
    return 0
