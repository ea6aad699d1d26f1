"""``dmca router``: a Zenoh router for a multi-machine fleet (a Python session in router mode; PyPI has no
``zenohd``).

::

    dmca router --listen tcp/0.0.0.0:7447                          # trusted LAN (plain TCP)
    dmca router --listen tcp/0.0.0.0:7447 --profile secure --certs /etc/dmca/certs
                                                                   # TLS + mTLS + ACL, port 7447 over TLS

Profiles (``--profile``, old name ``--zenoh``): ``lan`` (default; plain TCP, multicast scouting on so LAN
peers find it), ``local`` (plain TCP, multicast off), ``secure`` (see :mod:`dmca.protocol.secure_config`:
``tcp/`` endpoints are served over TLS, other protocols are refused, clients must present a certificate of
the fleet CA, the ACL lets only fleet members in), or a json5 config file whose ``mode`` is ``router``
(``--listen`` / ``--connect`` / ``--lease-ms``, when given, override it). The secure ACL is
built at start from the certificates in ``--certs`` (plus ``--agents`` / ``--member``): restart the router
after adding a robot.

Runs until SIGINT or SIGTERM, then closes its session (exit 0). Logs the connected sessions (count, and the
certificate names under ``secure``) every ``--status-interval`` seconds and whenever they change.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dmca.errors import UserError
from dmca.signals import on_stop_signals

log = logging.getLogger("dmca.router")

ROUTER_PROFILES: tuple[str, ...] = ("lan", "local", "secure")
DEFAULT_LISTEN = "tcp/0.0.0.0:7447"

__all__ = ["ROUTER_PROFILES", "Router", "RouterStatus", "build_router_config", "add_arguments", "run"]


@dataclass(frozen=True)
class RouterStatus:
    """Sessions connected to the router right now."""

    clients: int = 0
    peers: int = 0
    routers: int = 0
    names: tuple[str, ...] = field(default=())  # certificate names (secure) or zids

    @property
    def total(self) -> int:
        return self.clients + self.peers + self.routers

    def line(self) -> str:
        parts = [f"{self.clients} client{'s' * (self.clients != 1)}"]
        if self.peers:
            parts.append(f"{self.peers} peer{'s' * (self.peers != 1)}")
        if self.routers:
            parts.append(f"{self.routers} router{'s' * (self.routers != 1)}")
        names = ""
        if self.names:
            shown = ", ".join(self.names[:20])
            names = f": {shown}" + (f" (+{len(self.names) - 20} more)" if len(self.names) > 20 else "")
        return f"{self.total} session{'s' * (self.total != 1)} ({', '.join(parts)}){names}"


def _parse_agents(text: str | None) -> list[int]:
    """``"0-29"``, ``"0,2,5"`` or ``"0-3,7"`` -> ids."""
    if not text:
        return []
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo or hi - lo > 100_000:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise UserError(
                f"invalid --agents {text!r}: expected ids and ranges like '0-29' or '0,2,5'"
            ) from None
    return out


def _infer_router_id(certs_dir: Path, fleet: str | None) -> tuple[str, str]:
    """(fleet, id) of the single router certificate in ``certs_dir``."""
    from dmca.protocol.secure_config import parse_common_name

    found = []
    for p in sorted(certs_dir.glob("*-router-*.pem")):
        try:
            m = parse_common_name(p.stem)
        except ValueError:
            continue
        if (fleet is None or m.fleet == fleet) and (certs_dir / f"{p.stem}.key").is_file():
            found.append((m.fleet, m.id))
    if len(found) != 1:
        what = "no" if not found else f"{len(found)}"
        raise UserError(
            f"{what} router certificate{'s' * (len(found) != 1)} with a key in {certs_dir}: "
            "issue one with 'dmca certs issue --role router --id 0 --san <router address>', "
            "or name it with --fleet and --id"
        )
    return found[0]


def build_router_config(
    profile: str,
    listen: Sequence[str],
    connect: Sequence[str] = (),
    *,
    certs: str | Path | None = None,
    fleet: str | None = None,
    router_id: str | None = None,
    members: Sequence[str] = (),
    lease_ms: int | None = None,
) -> tuple[Any, str]:
    """``(zenoh.Config, description)`` of a router. Bad input raises :class:`UserError`.

    ``profile``: one of :data:`ROUTER_PROFILES` or the path of a json5 config file (then ``listen`` may be
    empty: the file's endpoints are used).
    """
    from dmca.protocol.zenoh_config import router_config

    if profile not in ROUTER_PROFILES:
        if Path(profile).is_file():
            return _file_router_config(profile, listen, connect, certs=certs, lease_ms=lease_ms)
        raise UserError(
            f"unknown router profile {profile!r}: expected one of {', '.join(ROUTER_PROFILES)} "
            "or the path of a json5 config file"
        )
    if not listen:
        raise UserError("the router needs at least one --listen endpoint")
    try:
        if profile in ("lan", "local"):
            if certs is not None:
                raise UserError(f"--certs is for the secure profile (got --profile {profile})")
            conf = router_config(
                list(listen), connect=list(connect), multicast=profile == "lan", lease_ms=lease_ms
            )
            scouting = ", multicast scouting" if profile == "lan" else ""
            return conf, f"{profile} (plain TCP{scouting}) on {', '.join(listen)}"
        from dmca.protocol.secure_config import (
            common_name,
            fleet_members,
            secure_config,
            tls_endpoints,
        )

        if certs is None:
            raise UserError("the secure profile needs --certs DIR (ca.pem, the router's certificate and key)")
        certs_dir = Path(certs)
        if not certs_dir.is_dir():
            raise UserError(f"certificates folder {certs_dir} does not exist")
        if fleet is None or router_id is None:
            f, i = _infer_router_id(certs_dir, fleet)
            fleet = fleet or f
            router_id = router_id or i
        names = sorted(set(fleet_members(certs_dir, fleet)) | set(members))
        conf = secure_config(
            "router", router_id, certs_dir, fleet, listen=list(listen), connect=list(connect),
            members=names, lease_ms=lease_ms,
        )  # fmt: skip
        eps = ", ".join(tls_endpoints("listen", list(listen)))
        cn = common_name(fleet, "router", router_id)
        return conf, f"secure as {cn} on {eps} (mTLS, ACL of fleet {fleet}: {len(names)} members)"
    except ValueError as e:
        raise UserError(str(e)) from None


def _file_router_config(
    path: str,
    listen: Sequence[str],
    connect: Sequence[str],
    *,
    certs: str | Path | None,
    lease_ms: int | None,
) -> tuple[Any, str]:
    import json

    from dmca.protocol.zenoh_config import config_from_profile

    if certs is not None:
        raise UserError("--certs is for the secure profile (a config file names its own certificates)")
    try:
        conf = config_from_profile(
            path, listen=list(listen) or None, connect=list(connect) or None, lease_ms=lease_ms
        )
        mode = json.loads(conf.get_json("mode"))
        eps = json.loads(conf.get_json("listen/endpoints"))
    except ValueError as e:
        raise UserError(str(e)) from None
    except Exception as e:  # zenoh.ZError from get_json
        raise UserError(f"config file {path}: {e}") from None
    if mode != "router":
        raise UserError(f"config file {path}: mode is {mode!r}; a router's config needs mode: 'router'")
    if isinstance(eps, dict):  # per-mode listen endpoints: {router: [...], peer: [...]}
        eps = eps.get("router", [])
    return conf, f"config file {path} on {', '.join(map(str, eps)) or 'no endpoint'}"


class Router:
    """A router session; ``with Router(conf) as r: r.serve(stop)``."""

    def __init__(self, conf: Any) -> None:
        import zenoh

        try:
            self.session = zenoh.open(conf)
        except Exception as e:  # zenoh.ZError: address in use, bad certificate, ...
            raise UserError(f"cannot start the router: {str(e).splitlines()[0][:300]}") from None
        self.zid = str(self.session.info.zid())
        self._closed = False
        self._peers: dict[str, dict[str, str]] = {}  # zid -> kind, name, addr (from the events)
        self._events_lock = threading.Lock()
        self._listeners: list[Any] = []
        try:
            self._listeners = [
                self.session.info.declare_transport_events_listener(self._on_transport),
                self.session.info.declare_link_events_listener(self._on_link),
            ]
        except Exception:  # an older wheel without events: the periodic status still works
            log.debug("no transport/link events in this zenoh wheel", exc_info=True)

    def _joined(self, zid: str, **info: str) -> None:
        """Log a join once both the transport (kind) and its link (name, address) are known."""
        with self._events_lock:
            entry = self._peers.setdefault(zid, {})
            entry.update(info)
            if "kind" not in entry or "addr" not in entry or entry.get("logged"):
                return
            entry["logged"] = "1"
        log.info("router %s: %s %s joined from %s", self.zid[:8], entry["kind"], entry["name"], entry["addr"])

    def _on_transport(self, event: Any) -> None:
        zid = str(event.transport.zid)
        if str(event.kind).endswith("PUT"):
            self._joined(zid, kind=str(event.transport.whatami).lower())
            return
        with self._events_lock:
            entry = self._peers.pop(zid, {})
        log.info(
            "router %s: %s %s left", self.zid[:8], entry.get("kind", "session"), entry.get("name", zid[:8])
        )

    def _on_link(self, event: Any) -> None:
        if not str(event.kind).endswith("PUT"):
            return
        link = event.link
        zid = str(link.zid)
        name = str(link.auth_identifier) if getattr(link, "auth_identifier", None) else zid[:8]
        self._joined(zid, name=name, addr=str(link.dst))

    def status(self) -> RouterStatus:
        counts = {"client": 0, "peer": 0, "router": 0}
        ids: dict[str, str] = {}
        for t in self.session.info.transports():
            kind = str(t.whatami).lower()
            counts[kind if kind in counts else "peer"] += 1
            ids[str(t.zid)] = str(t.zid)[:8]
        for link in self.session.info.links():
            auth = getattr(link, "auth_identifier", None)
            if auth and str(link.zid) in ids:
                ids[str(link.zid)] = str(auth)
        return RouterStatus(counts["client"], counts["peer"], counts["router"], tuple(sorted(ids.values())))

    def serve(self, stop: threading.Event, interval_s: float = 30.0, poll_s: float = 1.0) -> None:
        """Log the status every ``interval_s`` and on every change, until ``stop`` is set."""
        last: RouterStatus | None = None
        last_log = 0.0
        while True:
            now = time.monotonic()
            st = self.status()
            if st != last or now - last_log >= interval_s:
                log.info("router %s: %s", self.zid[:8], st.line())
                last, last_log = st, now
            if stop.wait(min(poll_s, interval_s)):
                return

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.session.close()

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--listen", action="append", default=None, metavar="EP",
        help=f"endpoint to listen on (repeatable; default {DEFAULT_LISTEN})",
    )  # fmt: skip
    p.add_argument("--connect", action="append", default=[], metavar="EP", help="another router to link to")
    p.add_argument(
        "--profile", "--zenoh", dest="profile", default="lan", metavar="PROFILE",
        help="lan (default) | local | secure, or a json5 config file with mode 'router'",
    )  # fmt: skip
    p.add_argument("--certs", default=None, metavar="DIR", help="certificates folder (secure profile)")
    p.add_argument("--fleet", default=None, help="fleet (secure; default: from the router certificate)")
    p.add_argument("--id", default=None, help="router id in its certificate name (default: the one found)")
    p.add_argument("--agents", default=None, metavar="IDS", help="secure: also admit agents, e.g. '0-29'")
    p.add_argument(
        "--member", action="append", default=[], metavar="CN", help="secure: also admit this common name"
    )
    p.add_argument(
        "--lease-ms", type=int, default=None, help="zenoh lease, ms (how soon a silent node is gone)"
    )
    p.add_argument(
        "--status-interval", type=float, default=30.0, metavar="S", help="status log period (30 s)"
    )
    p.add_argument("--log-level", default="INFO", help="logging level (default INFO)")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        stream=sys.stderr,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    if args.status_interval <= 0:
        raise UserError("--status-interval must be positive")
    members = list(args.member)
    fleet = args.fleet
    if (args.agents or members) and args.profile != "secure":
        raise UserError("--agents and --member are for the secure profile")
    if args.agents:
        if fleet is None and args.certs is not None:
            fleet = _infer_router_id(Path(args.certs), None)[0]
        from dmca.protocol.secure_config import common_name

        try:
            members += [common_name(fleet or "", "agent", i) for i in _parse_agents(args.agents)]
        except ValueError as e:
            raise UserError(str(e)) from None
    listen = args.listen or ([] if args.profile not in ROUTER_PROFILES else [DEFAULT_LISTEN])
    conf, desc = build_router_config(
        args.profile, listen, args.connect, certs=args.certs, fleet=fleet,
        router_id=args.id, members=members, lease_ms=args.lease_ms,
    )  # fmt: skip
    stop = threading.Event()
    with on_stop_signals(lambda signum: stop.set()), Router(conf) as router:
        log.info("router %s up: %s", router.zid[:8], desc)
        router.serve(stop, interval_s=args.status_interval)
        log.info("router %s: stopping", router.zid[:8])
    return 0
