"""``dmca launch``: a world and N agent processes on this machine, over Zenoh on loopback.

Zenoh: peer mode, multicast scouting off, explicit free TCP ports. The world listens on its port; each
agent listens on its own and connects to the world's; gossip completes the mesh (the world starts ticking only
once every robot sees every other one).

Processes: every child gets its own process group (so a Ctrl-C at the terminal reaches the launcher only) and
dies with the launcher (``PR_SET_PDEATHSIG``, SIGKILL) if the launcher itself is killed. On any exit of the launcher
(the run ended, Ctrl-C, SIGTERM, an error) every child it started is stopped: SIGTERM to its group, then
SIGKILL after a grace period. Agents' output goes to ``OUT/logs/agent_<id>.log``, the world's progress to the
terminal (and ``OUT/logs/world.log``).

:class:`Fleet` is the reusable part (the tests and ``bench/bench_runtime.py`` use it). With ``via=ROUTER_EP``
it runs the world and the agents as clients of a router instead (nobody listens; every process connects to
the router), and ``node_args`` (e.g. ``["--profile", "secure", "--certs", DIR]``) go to every process.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from dmca.agent.safety import SAFETY_MODES
from dmca.errors import UserError

CHILD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
    "PYTHONUNBUFFERED": "1",
}


try:  # resolved here, in the parent: dlopen between fork and exec is not safe with threads around
    _PRCTL: Any = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):  # not Linux
    _PRCTL = None


def _die_with_parent() -> None:  # runs in the child between fork and exec
    # SIGKILL, not SIGTERM: the launcher is gone without its own orderly stop, and a child that is still
    # starting up (or blocked in a Zenoh call) could otherwise outlive it; peers notice through liveliness.
    if _PRCTL is not None:
        _PRCTL(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG


class Fleet:
    """Starts and reaps the processes of one local fleet."""

    def __init__(
        self,
        out_dir: str | Path,
        fleet: str = "demo",
        python: str = sys.executable,
        env: dict[str, str] | None = None,
        echo_world: bool = True,
        world_port: int | None = None,
        via: str | None = None,
        node_args: Sequence[str] = (),
    ) -> None:
        from dmca.protocol.zenoh_config import free_tcp_port, loopback_endpoint

        self.out = Path(out_dir)
        self.logs = self.out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.fleet = fleet
        self.python = python
        self.env = {**os.environ, **CHILD_ENV, **(env or {})}
        self.echo_world = echo_world
        self.via = via
        self.node_args = list(node_args)
        self.world_port = world_port or free_tcp_port()
        self.world_endpoint = via or loopback_endpoint(self.world_port)
        self._ports: set[int] = {self.world_port}
        self.world: subprocess.Popen[bytes] | None = None
        self.agents: dict[int, subprocess.Popen[bytes]] = {}
        self.others: list[subprocess.Popen[bytes]] = []
        self.world_lines: list[str] = []
        self.last_tick = -1
        self.ready = threading.Event()
        self._files: list[IO[Any]] = []
        self._reader: threading.Thread | None = None

    def free_endpoint(self) -> str:
        from dmca.protocol.zenoh_config import free_tcp_port, loopback_endpoint

        while True:
            p = free_tcp_port()
            if p not in self._ports:
                self._ports.add(p)
                return loopback_endpoint(p)

    def _spawn(self, argv: Sequence[str], log_name: str, capture: bool = False) -> subprocess.Popen[bytes]:
        f: IO[Any] | None = None
        if not capture:
            f = open(self.logs / log_name, "wb")  # noqa: SIM115 - closed in stop_all
            self._files.append(f)
        return subprocess.Popen(
            list(argv),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE if capture else f,
            stderr=subprocess.STDOUT if capture else f,
            env=self.env,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )

    def cli(self, *args: str) -> list[str]:
        return [self.python, "-m", "dmca.deploy.cli", *args]

    def start_world(self, args: Sequence[str], connect: Sequence[str] = ()) -> subprocess.Popen[bytes]:
        where = ["--connect", self.via] if self.via else ["--listen", self.world_endpoint]
        argv = self.cli("world", "--fleet", self.fleet, *where, *self.node_args, *args)
        for ep in connect:
            argv += ["--connect", ep]
        self.world = self._spawn(argv, "world.log", capture=True)
        self._reader = threading.Thread(target=self._read_world, daemon=True)
        self._reader.start()
        return self.world

    def _read_world(self) -> None:
        assert self.world is not None and self.world.stdout is not None
        f = open(self.logs / "world.log", "ab")  # noqa: SIM115
        self._files.append(f)
        for raw in self.world.stdout:
            f.write(raw)
            f.flush()
            line = raw.decode(errors="replace").rstrip()
            self.world_lines.append(line)
            if " ready;" in line:
                self.ready.set()
            if line.startswith("[world] tick "):
                try:
                    self.last_tick = int(line.split()[2].split("/")[0])
                except (IndexError, ValueError):
                    pass
            if self.echo_world:
                print(line, flush=True)

    def start_agent(
        self, agent_id: int, args: Sequence[str], connect: Sequence[str] = ()
    ) -> subprocess.Popen[bytes]:
        where = ["--connect", self.world_endpoint]
        if not self.via:
            where += ["--listen", self.free_endpoint()]
        argv = self.cli("agent", "--id", str(agent_id), "--fleet", self.fleet, *where, *self.node_args, *args)
        for ep in connect:
            argv += ["--connect", ep]
        p = self._spawn(argv, f"agent_{agent_id}.log")
        self.agents[agent_id] = p
        return p

    def start_other(self, argv: Sequence[str], log_name: str) -> subprocess.Popen[bytes]:
        p = self._spawn(argv, log_name)
        self.others.append(p)
        return p

    def wait_world(self, timeout: float | None = None) -> int:
        assert self.world is not None
        rc = self.world.wait(timeout=timeout)
        if self._reader is not None:
            self._reader.join(timeout=5.0)
        return rc

    def children(self) -> list[subprocess.Popen[bytes]]:
        return ([self.world] if self.world else []) + list(self.agents.values()) + self.others

    def stop_all(self, grace: float = 5.0, world_first: bool = False) -> None:
        """SIGTERM every child's process group (world first), then SIGKILL what is left after ``grace``.
        With ``world_first``, the world is given ``grace`` to write its outputs before the others are
        signalled.

        Only groups whose leader has not been reaped yet are signalled (a reaped pid may be reused)."""
        if world_first and self.world is not None and self.world.poll() is None:
            _signal_group(self.world, signal.SIGTERM)
            try:
                self.world.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                pass
        procs = [p for p in self.children() if p.poll() is None]
        for p in procs:
            _signal_group(p, signal.SIGTERM)
        deadline = time.monotonic() + grace
        for p in procs:
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 0.01))
            except subprocess.TimeoutExpired:
                pass
        for p in procs:
            if p.poll() is None:
                _signal_group(p, signal.SIGKILL)
                try:
                    p.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    pass
        for f in self._files:
            try:
                f.close()
            except Exception:
                pass
        self._files.clear()

    def __enter__(self) -> Fleet:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop_all()


def _signal_group(p: subprocess.Popen[bytes], sig: int) -> None:
    try:
        os.killpg(p.pid, sig)  # start_new_session: the group id is the child's pid
    except (ProcessLookupError, PermissionError):
        pass


STAGGER_FRACTION = 0.5
"""Realtime default: decisions are spread over this fraction of the tick period, leaving the rest for the
last robot's decision and its command's trip to the world."""


def stagger_phases(n: int, stagger_ms: float) -> list[float]:
    """Decision phase of each of ``n`` robots, ms: evenly spread over ``[0, stagger_ms)``."""
    return [stagger_ms * i / n for i in range(n)]


def phase_args(n: int, stagger_ms: float) -> list[list[str]]:
    """The ``dmca agent`` arguments that give each of ``n`` robots its phase of :func:`stagger_phases`."""
    return [["--phase-ms", f"{ph:.3f}"] if ph > 0 else [] for ph in stagger_phases(n, stagger_ms)]


def agent_args(
    policy: str, comm: str, model: str | None, query_timeout_ms: float, extra: Sequence[str] = (),
    safety: str = "orca", safety_horizon_s: float = 2.0,
) -> list[str]:
    a = ["--policy", policy, "--comm", comm, "--query-timeout-ms", f"{query_timeout_ms:g}", "--safety", safety,
         "--safety-horizon", f"{safety_horizon_s:g}"]
    if model:
        a += ["--model", model]
    return a + list(extra)


def default_model() -> str:
    from dmca.agent.onnx_policy import MODELS_DIR

    return "dmca" if (MODELS_DIR / "dmca.json").is_file() else "untrained"


# --- CLI -------------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario", default="circle", help="built-in scenario name or a .json file (default circle)"
    )
    p.add_argument("--agents", type=int, default=None, help="number of robots (default: the scenario's)")
    p.add_argument("--radius", type=float, default=None, help="robot radius, m")
    p.add_argument("--trial", type=int, default=0, help="trial (start jitter seed)")
    p.add_argument("--max-steps", type=int, default=None, help="episode limit in steps")
    p.add_argument("--policy", default="dmca", choices=("dmca", "orca", "bvc", "straight", "ga3c-cadrl"))
    p.add_argument("--comm", default="learned", help="learned | none | broadcast | distance:D")
    p.add_argument(
        "--safety", default="orca", choices=SAFETY_MODES,
        help="safety layer under every robot's policy: orca (default) or none (dmca/agent/safety.py)",
    )  # fmt: skip
    p.add_argument("--safety-horizon", type=float, default=2.0, metavar="S",
                   help="how far ahead the safety layer checks a command, s (default 2)")
    p.add_argument(
        "--model", default=None, help="model name or path (default: dmca if shipped, else untrained)"
    )
    p.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"))
    p.add_argument("--rate", type=float, default=10.0, help="realtime tick rate, Hz")
    p.add_argument("--deadline-ms", type=float, default=2000.0, help="lockstep command deadline, ms")
    p.add_argument(
        "--cmd-timeout-ticks", type=int, default=2, metavar="K",
        help="realtime: the world stops a robot whose latest command is more than K ticks old (default 2)",
    )  # fmt: skip
    p.add_argument(
        "--lost-grace-s", type=float, default=2.0, metavar="S",
        help="a robot out of touch is declared lost only if it is not back within S seconds (default 2)",
    )  # fmt: skip
    p.add_argument(
        "--stagger-ms", type=float, default=None, metavar="MS",
        help="spread the robots' decisions over the first MS of each tick, robot i at i*MS/N "
        f"(default: realtime {STAGGER_FRACTION:g} of the period, lockstep 0)",
    )  # fmt: skip
    p.add_argument("--query-timeout-ms", type=float, default=50.0, help="intent query timeout, ms")
    p.add_argument("--fleet", default="demo", help="fleet name")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="EP",
        help="extra zenoh endpoint every process connects to (e.g. a monitor)",
    )
    p.add_argument("--startup-timeout", type=float, default=180.0, help="seconds to wait for the robots")
    p.add_argument("--progress-every", type=int, default=50, help="progress line every K ticks")
    p.add_argument("--grace", type=float, default=5.0, help="seconds between SIGTERM and SIGKILL at shutdown")
    p.add_argument(
        "--force", action="store_true",
        help=f"start even when the robots need more memory than this machine has available (about "
        f"{AGENT_RSS_MB:g} MB each)",
    )  # fmt: skip
    from dmca.sim_world.world_node import add_recording_arguments

    add_recording_arguments(p)


def recording_args(args: argparse.Namespace) -> list[str]:
    """The world's recording and live-view options from ``dmca launch``'s."""
    out: list[str] = []
    if args.no_record:
        out.append("--no-record")
    if args.record:
        out += ["--record", str(args.record)]
    if args.view:
        out += ["--view", "--view-host", args.view_host, "--view-port", str(args.view_port)]
    return out


class _Terminated(Exception):
    pass


AGENT_RSS_MB = 120.0
"""Resident memory of one ``dmca agent --policy dmca`` process, MB (BENCHMARKS.md: 112-115 MB at N = 30)."""
WORLD_RSS_MB = 300.0
"""The world process and the launcher, MB (allowance)."""


def available_memory_mb() -> float | None:
    """MemAvailable of /proc/meminfo in MB (None where there is no such file)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def check_capacity(n: int, force: bool = False, available_mb: float | None = None) -> None:
    """Refuse (UserError) a fleet of ``n`` local robot processes that would not fit in available memory."""
    avail = available_memory_mb() if available_mb is None else available_mb
    need = n * AGENT_RSS_MB + WORLD_RSS_MB
    if avail is not None and need > avail and not force:
        raise UserError(f"{n} robot processes need about {need / 1024:.1f} GB ({AGENT_RSS_MB:g} MB each) but "
                        f"this machine has {avail / 1024:.1f} GB available; use at most "
                        f"{max(int((avail - WORLD_RSS_MB) // AGENT_RSS_MB), 0)} agents, or --force")


def _exit_text(rc: int) -> str:
    if rc < 0:
        try:
            return f"signal {signal.Signals(-rc).name}"
        except ValueError:
            pass
    return f"exit status {rc}"


def run(args: argparse.Namespace) -> int:
    from dmca.evaluation.comm_report import comm_cost_line

    if args.agents is not None and args.agents < 1:
        raise UserError("--agents must be >= 1")
    if args.rate <= 0:
        raise UserError(f"--rate must be > 0 Hz, got {args.rate:g}")
    if args.max_steps is not None and args.max_steps < 1:
        raise UserError(f"--max-steps must be >= 1, got {args.max_steps}")
    if not args.deadline_ms > 0:
        raise UserError(f"--deadline-ms must be > 0 ms, got {args.deadline_ms:g}")
    if not args.query_timeout_ms > 0:
        raise UserError(f"--query-timeout-ms must be > 0 ms, got {args.query_timeout_ms:g}")
    if args.cmd_timeout_ticks < 1:
        raise UserError(f"--cmd-timeout-ticks must be >= 1, got {args.cmd_timeout_ticks}")
    if not 0.0 < args.safety_horizon <= 10.0:
        raise UserError(f"--safety-horizon must be in (0, 10] s, got {args.safety_horizon:g}")
    if not args.lost_grace_s >= 0:
        raise UserError(f"--lost-grace-s must be >= 0 s, got {args.lost_grace_s:g}")
    stagger = args.stagger_ms
    if stagger is None:
        stagger = STAGGER_FRACTION * 1e3 / args.rate if args.mode == "realtime" else 0.0
    if not 0.0 <= stagger < 10_000.0:
        raise UserError(f"--stagger-ms must be in [0, 10000), got {stagger:g}")
    from dmca.sim_world.world_node import load_scenario_arg

    # the whole scenario is checked here, before any process starts (the world would only find out after
    # every agent had been spawned)
    n = load_scenario_arg(args.scenario, args.agents, args.radius, args.trial).n_agents
    check_capacity(n, force=args.force)
    model = args.model if args.model else (default_model() if args.policy == "dmca" else None)
    if args.policy == "dmca":
        from dmca.agent.onnx_policy import resolve_card

        resolve_card(model)  # a clear error now rather than N agent crashes
    out = Path(args.out)
    if args.no_record and args.record:
        raise UserError("--record and --no-record contradict each other")
    if args.view:
        import importlib.util

        if importlib.util.find_spec("foxglove") is None:
            raise UserError("--view needs the Foxglove SDK: pip install 'dmca[view]'")

    def _term(signum: int, frame: Any) -> None:
        raise _Terminated

    old = signal.signal(signal.SIGTERM, _term)
    fleet = Fleet(out, fleet=args.fleet)
    rc = 1
    interrupted = False
    started_at = time.time()
    try:
        wargs = [
            "--scenario",
            args.scenario,
            "--agents",
            str(n),
            "--trial",
            str(args.trial),
            "--out",
            str(out),
            "--mode",
            args.mode,
            "--rate",
            f"{args.rate:g}",
            "--deadline-ms",
            f"{args.deadline_ms:g}",
            "--cmd-timeout-ticks",
            str(args.cmd_timeout_ticks),
            "--lost-grace-s",
            f"{args.lost_grace_s:g}",
            "--startup-timeout",
            f"{args.startup_timeout:g}",
            "--progress-every",
            str(args.progress_every),
            "--policy",
            args.policy,
            "--comm",
            args.comm,
            "--model",
            model or "",
        ]
        if args.radius is not None:
            wargs += ["--radius", f"{args.radius:g}"]
        if args.max_steps is not None:
            wargs += ["--max-steps", str(args.max_steps)]
        wargs += recording_args(args)
        print(
            f"[launch] world on {fleet.world_endpoint}, {n} agents ({args.policy}/{args.comm}, safety {args.safety}"
            f"{', model ' + model if model else ''}); logs in {fleet.logs}",
            flush=True,
        )
        fleet.start_world(wargs, connect=args.connect)
        aargs = agent_args(args.policy, args.comm, model, args.query_timeout_ms, safety=args.safety,
                           safety_horizon_s=args.safety_horizon)
        for i, extra in enumerate(phase_args(n, stagger)):
            fleet.start_agent(i, [*aargs, *extra], connect=args.connect)
        while True:
            try:
                rc = fleet.wait_world(timeout=0.5)
                break
            except subprocess.TimeoutExpired:
                dead = [i for i, p in fleet.agents.items() if p.poll() not in (None, 0)]
                if dead and not fleet.ready.is_set():
                    raise UserError(
                        f"agent(s) {dead} exited during startup; see {fleet.logs}/agent_<id>.log"
                    ) from None
    except (KeyboardInterrupt, _Terminated):
        print("[launch] interrupted: stopping the world, then the robots", flush=True)
        interrupted = True
        rc = 130
    finally:
        # the world first, while its robots are still up: it reports the run interrupted with each robot's
        # real state, rather than every robot lost
        fleet.stop_all(grace=args.grace, world_first=True)
        signal.signal(signal.SIGTERM, old)
    summary_path = out / "summary.json"
    fresh = summary_path.is_file() and summary_path.stat().st_mtime >= started_at - 1.0
    if not interrupted and rc != 0:
        print(f"[launch] error: the world exited with {_exit_text(rc)}; see {fleet.logs / 'world.log'}",
              file=sys.stderr, flush=True)
        return 1
    if summary_path.is_file() and not fresh:
        print(f"[launch] no summary was written by this run ({summary_path} is an older run's); see "
              f"{fleet.logs / 'world.log'}", file=sys.stderr, flush=True)
        return rc or 1
    if fresh:
        s = json.loads(summary_path.read_text())
        ttg = s.get("time_to_goal")
        print(
            f"[launch] outcome: success {s['success_rate']:.2f}, collisions {s['collision_rate']:.2f}, "
            f"lost {s['agents_lost']}, time to goal {'NR' if ttg is None else f'{ttg:g} steps'}, "
            f"{s['ticks']} ticks, decision p50 {_ms(s['decision_ms']['p50'])} "
            f"p99 {_ms(s['decision_ms']['p99'])}"
        )
        if args.mode == "realtime" and s.get("cmd_age_ms", {}).get("n"):
            age = s["cmd_age_ms"]
            print(f"[launch] realtime: decisions staggered over {stagger:g} ms; command age at the world p50 "
                  f"{_ms(age['p50'])} p99 {_ms(age['p99'])}; {s['deadline_misses']} deadline misses")
        sf = s.get("safety") or {}
        if sf.get("mode") not in (None, "", "none"):
            print(f"[launch] safety layer ({sf['mode']}): {sf['overrides']} of {sf['decisions']} decisions "
                  f"overridden ({sf['overrides_per_1000']:.1f} per 1000), {sf['fallbacks']} by ORCA")
        print(f"[launch] {comm_cost_line(s)}")
        print(f"[launch] report: {out / 'comm_cost.md'}")
        if s.get("interrupted"):
            print("[launch] the run was interrupted: these are the numbers up to its last tick")
        rec = Path(args.record) if args.record else out / "run.mcap"
        if not args.no_record and rec.is_file():
            print(f"[launch] recording: {rec} (dmca replay {rec}; opens in Foxglove)")
    elif rc == 0:
        rc = 1
    return rc


def _ms(x: float | None) -> str:
    return "–" if x is None else f"{x:.2f} ms"


__all__ = ["Fleet", "CHILD_ENV", "agent_args", "add_arguments", "run", "default_model", "phase_args", "stagger_phases"]
