"""The ``dmca`` command line. Each subcommand lives next to the code it drives and is imported lazily, so a
robot running ``dmca agent`` never imports torch or matplotlib.

A subcommand module exposes ``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from dmca.errors import UserError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "scenario": ("dmca.sim_world.scenario_cli", "list, show or save built-in scenarios as JSON files"),
    "eval": ("dmca.evaluation.cli", "run an evaluation grid and write results.json, results.md and plots"),
    "train": ("dmca.training.cli", "train a DMCA (or GA3C-style) policy"),
    "export": ("dmca.training.export_cli", "export a checkpoint to the two ONNX graphs and a model card"),
    "world": ("dmca.sim_world.world_node", "run the world process of a distributed fleet"),
    "replay": ("dmca.sim_world.replay", "print a run's summary from its MCAP recording (run.mcap)"),
    "agent": ("dmca.agent.node", "run one robot's agent process"),
    "launch": ("dmca.deploy.launch", "launch a world and N agent processes locally over Zenoh"),
    "router": ("dmca.deploy.router", "run a Zenoh router for a multi-machine fleet"),
    "mission": ("dmca.deploy.mission", "send a mission (goal) to a robot"),
    "certs": ("dmca.deploy.certs", "create a fleet CA and per-robot certificates"),
}


class OneLineParser(argparse.ArgumentParser):
    """Bad arguments end in one line and exit code 2 (argparse's default prints the whole usage first)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


def _available() -> dict[str, tuple[str, str]]:
    out = {}
    for name, (mod, text) in COMMANDS.items():
        if importlib.util.find_spec(mod) is not None:
            out[name] = (mod, text)
    return out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cmds = _available()
    top = argparse.ArgumentParser(
        prog="dmca",
        description="Decentralised multi-robot navigation with learned selective communication.",
        epilog="commands:\n" + "\n".join(f"  {n:<10} {t}" for n, (_, t) in cmds.items()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    top.add_argument("command", nargs="?", help="one of: " + ", ".join(cmds))
    if not argv or argv[0] in ("-h", "--help"):
        top.print_help()
        return 0 if argv else 2
    name = argv[0]
    if name not in cmds:
        print(f"dmca: error: unknown command {name!r}; choose one of: {', '.join(cmds)}", file=sys.stderr)
        return 2
    module = importlib.import_module(cmds[name][0])
    parser = OneLineParser(prog=f"dmca {name}", description=cmds[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except UserError as exc:
        print(f"dmca {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
