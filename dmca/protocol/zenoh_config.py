"""Builders of ``zenoh.Config`` for the distributed runtime (DESIGN.md §7, notes/zenoh.md).

- :func:`local_config`: peer mode, multicast scouting off, explicit loopback endpoints (tests, launcher).
- :func:`lan_config`: peer mode with multicast scouting, for a trusted LAN.
- :func:`router_config`: a Python session in router mode (there is no ``zenohd`` on PyPI).
- :func:`router_client_config`: a client (or peer) that reaches the fleet through routers.
- :func:`config_from_profile`: ``'local'``, ``'lan'``, ``'secure'`` (TLS with client certificates and the
  fleet ACL, :func:`dmca.protocol.secure_config.secure_profile_config`) or a json5 file.
- :func:`node_config`: what the ``dmca`` processes call with their ``--profile`` / ``--certs`` options.

Every builder takes ``lease_ms`` (``transport/link/tx/lease``: how soon a silent peer, and its liveliness
tokens, are declared gone; zenoh's default is 10000 ms) and ``extra`` (more ``key -> JSON value`` pairs
inserted as-is). Bad arguments raise ``ValueError``.
"""

from __future__ import annotations

import json
import os
import re
import socket
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

__all__ = [
    "LOOPBACK",
    "free_tcp_port",
    "loopback_endpoint",
    "validate_endpoint",
    "local_config",
    "lan_config",
    "router_config",
    "router_client_config",
    "config_from_profile",
    "node_config",
    "PROFILES",
]

LOOPBACK = "127.0.0.1"
PROFILES: tuple[str, ...] = ("local", "lan", "secure")
SECURE_REQUIRED: tuple[str, ...] = ("fleet", "role", "agent_id", "certs_dir")

_EP_RE = re.compile(r"(?P<proto>[a-z][a-z0-9+-]*)/(?P<addr>[^\s?#]+)(?P<meta>[?#]\S*)?")
_HOSTPORT_RE = re.compile(r"(?:\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>[0-9]{1,5})")
_HOSTPORT_PROTOS = {"tcp", "udp", "tls", "quic", "ws"}


def free_tcp_port(host: str = LOOPBACK) -> int:
    """A TCP port that was free on ``host`` a moment ago (bind to port 0, read it, close)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def loopback_endpoint(port: int, proto: str = "tcp") -> str:
    """``tcp/127.0.0.1:<port>``."""
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"invalid port {port!r}")
    return f"{proto}/{LOOPBACK}:{port}"


def validate_endpoint(endpoint: str) -> str:
    """Return ``endpoint`` if it looks like a zenoh locator (``tcp/127.0.0.1:7447``, ``tls/host:port`` …)."""
    if not isinstance(endpoint, str):
        raise ValueError(f"invalid zenoh endpoint {endpoint!r}: expected a string like 'tcp/127.0.0.1:7447'")
    m = _EP_RE.fullmatch(endpoint)
    if m is None:
        raise ValueError(
            f"invalid zenoh endpoint {endpoint!r}: expected '<proto>/<address>', e.g. 'tcp/127.0.0.1:7447'"
        )
    if m["proto"] in _HOSTPORT_PROTOS:
        hp = _HOSTPORT_RE.fullmatch(m["addr"])
        if hp is None or int(hp["port"]) > 65535:
            raise ValueError(f"invalid zenoh endpoint {endpoint!r}: expected '{m['proto']}/<host>:<port>'")
    return endpoint


def _endpoints(name: str, value: Sequence[str] | str | None) -> list[str] | None:
    if value is None:
        return None
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, Sequence):
        raise ValueError(f"{name}: expected a list of endpoints, got {type(value).__name__}")
    return [validate_endpoint(e) for e in value]


def _insert(conf: zenoh.Config, key: str, value: Any) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except Exception as e:  # zenoh.ZError
        raise ValueError(f"zenoh config: cannot set {key!r} to {value!r}: {e}") from None


def _apply(
    conf: zenoh.Config,
    *,
    mode: str | None = None,
    multicast: bool | None = None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    lease_ms: int | None = None,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    if mode is not None:
        _insert(conf, "mode", mode)
    if multicast is not None:
        _insert(conf, "scouting/multicast/enabled", bool(multicast))
    if listen is not None:
        _insert(conf, "listen/endpoints", listen)
    if connect is not None:
        _insert(conf, "connect/endpoints", connect)
    if lease_ms is not None:
        if isinstance(lease_ms, bool) or not isinstance(lease_ms, int) or lease_ms <= 0:
            raise ValueError(f"lease_ms: expected a positive int (milliseconds), got {lease_ms!r}")
        _insert(conf, "transport/link/tx/lease", lease_ms)
    for key, value in (extra or {}).items():
        _insert(conf, key, value)
    return conf


def local_config(
    listen: Sequence[str] | str | None = None,
    connect: Sequence[str] | str | None = None,
    *,
    lease_ms: int | None = None,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """Peer mode, multicast scouting off, explicit endpoints.

    ``listen`` defaults to ``['tcp/127.0.0.1:0']`` (an ephemeral loopback port, never all interfaces); give
    explicit ports (:func:`free_tcp_port`, :func:`loopback_endpoint`) for a seed peer others ``connect`` to.
    With multicast off, peers that connect to one seed peer still form a full mesh through gossip.
    """
    listen_eps = _endpoints("listen", listen)
    return _apply(
        zenoh.Config(),
        mode="peer",
        multicast=False,
        listen=listen_eps if listen_eps is not None else [f"tcp/{LOOPBACK}:0"],
        connect=_endpoints("connect", connect) or [],
        lease_ms=lease_ms,
        extra=extra,
    )


def lan_config(
    listen: Sequence[str] | str | None = None,
    connect: Sequence[str] | str | None = None,
    *,
    lease_ms: int | None = None,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """Peer mode with multicast scouting on (peers find each other on a trusted LAN; no security).

    ``listen`` defaults to ``['tcp/0.0.0.0:0']`` (every interface, ephemeral port, advertised by scouting).
    """
    listen_eps = _endpoints("listen", listen)
    return _apply(
        zenoh.Config(),
        mode="peer",
        multicast=True,
        listen=listen_eps if listen_eps is not None else ["tcp/0.0.0.0:0"],
        connect=_endpoints("connect", connect) or [],
        lease_ms=lease_ms,
        extra=extra,
    )


def router_config(
    listen: Sequence[str] | str,
    *,
    connect: Sequence[str] | str | None = None,
    multicast: bool = False,
    lease_ms: int | None = None,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """Router mode listening on ``listen`` (required, e.g. ``['tcp/0.0.0.0:7447']``).

    ``connect`` links this router to other routers.
    """
    listen_eps = _endpoints("listen", listen)
    if not listen_eps:
        raise ValueError("router_config: at least one listen endpoint is required")
    return _apply(
        zenoh.Config(),
        mode="router",
        multicast=multicast,
        listen=listen_eps,
        connect=_endpoints("connect", connect) or [],
        lease_ms=lease_ms,
        extra=extra,
    )


def router_client_config(
    router_endpoints: Sequence[str] | str,
    *,
    mode: str = "client",
    listen: Sequence[str] | str | None = None,
    connect_timeout_ms: int | None = None,
    lease_ms: int | None = None,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A session that reaches the fleet through the routers at ``router_endpoints``.

    ``mode='client'`` (default): all traffic goes through a router; ``open()`` fails after
    ``connect_timeout_ms`` if no router answers. ``mode='peer'``: a peer that connects to the router (and
    listens on ``listen``, default nowhere), multicast scouting off.
    """
    if mode not in ("client", "peer"):
        raise ValueError(f"router_client_config: mode must be 'client' or 'peer', got {mode!r}")
    connect_eps = _endpoints("router_endpoints", router_endpoints)
    if not connect_eps:
        raise ValueError("router_client_config: at least one router endpoint is required")
    listen_eps = _endpoints("listen", listen)
    if mode == "client" and listen_eps:
        raise ValueError("router_client_config: a client does not listen; use mode='peer'")
    conf = _apply(
        zenoh.Config(),
        mode=mode,
        multicast=False,
        listen=listen_eps if listen_eps is not None else [],
        connect=connect_eps,
        lease_ms=lease_ms,
    )
    if connect_timeout_ms is not None:
        if (
            isinstance(connect_timeout_ms, bool)
            or not isinstance(connect_timeout_ms, int)
            or connect_timeout_ms < 0
        ):
            raise ValueError(f"connect_timeout_ms: expected a non-negative int, got {connect_timeout_ms!r}")
        _insert(conf, "connect/timeout_ms", connect_timeout_ms)
    return _apply(conf, extra=extra)


def config_from_profile(name_or_file: str | os.PathLike[str], **kw: Any) -> zenoh.Config:
    """The config of a named profile (``'local'``, ``'lan'``, ``'secure'``) or of a json5 file.

    ``kw`` goes to :func:`local_config` / :func:`lan_config`, or, for ``'secure'``, to
    :func:`~dmca.protocol.secure_config.secure_profile_config` (keywords ``fleet``, ``role``, ``agent_id``
    and ``certs_dir`` required; ``tcp/`` endpoints become ``tls/``, other protocols raise); for a file,
    ``listen``, ``connect``, ``lease_ms`` and ``extra`` override what the file says.
    """
    if isinstance(name_or_file, str) and name_or_file == "secure":
        missing = [k for k in SECURE_REQUIRED if kw.get(k) is None]
        if missing:
            raise ValueError(
                f"zenoh profile 'secure' (TLS with client certificates, fleet ACL) needs {', '.join(missing)}"
                " (the processes take --fleet, --id and --certs DIR; see deploy/README.md)"
            )
        from .secure_config import secure_profile_config

        try:
            return secure_profile_config(**kw)
        except TypeError as e:
            raise ValueError(f"profile 'secure': {e}") from None
    if isinstance(name_or_file, str) and name_or_file in PROFILES:
        builder = local_config if name_or_file == "local" else lan_config
        try:
            return builder(**kw)
        except TypeError as e:
            raise ValueError(f"profile {name_or_file!r}: {e}") from None
    if not isinstance(name_or_file, (str, os.PathLike)):
        raise ValueError(f"expected a profile name or a file path, got {type(name_or_file).__name__}")
    path = Path(name_or_file)
    if not path.is_file():
        raise ValueError(
            f"unknown zenoh profile {str(name_or_file)!r}: expected one of {', '.join(PROFILES)} "
            "or the path of an existing json5 config file"
        )
    unknown = set(kw) - {"listen", "connect", "lease_ms", "extra"}
    if unknown:
        raise ValueError(f"config file {path}: unsupported overrides {sorted(unknown)}")
    try:
        conf = zenoh.Config.from_file(str(path))
    except Exception as e:  # zenoh.ZError: syntax error, unknown key, ... (its text runs over several lines)
        what = " ".join(str(e).split())[:300]
        raise ValueError(f"bad zenoh config file {path}: {what}") from None
    return _apply(
        conf,
        listen=_endpoints("listen", kw.get("listen")),
        connect=_endpoints("connect", kw.get("connect")),
        lease_ms=kw.get("lease_ms"),
        extra=kw.get("extra"),
    )


def node_config(
    profile: str | os.PathLike[str],
    *,
    fleet: str,
    role: str,
    member_id: int | str,
    certs_dir: str | os.PathLike[str] | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    lease_ms: int | None = None,
) -> zenoh.Config:
    """The session config of a ``dmca`` process from its ``--profile``, ``--certs``, ``--listen``,
    ``--connect`` and ``--lease-ms`` options (empty lists mean "not given").

    ``'secure'`` needs ``certs_dir`` and names the process ``<fleet>-<role>-<member_id>`` (its certificate);
    the other profiles refuse ``certs_dir`` (a forgotten ``--profile secure`` must not silently run in
    plain TCP). Raises ``ValueError`` with a one-line message.
    """
    listen_eps = list(listen) if listen else None
    connect_eps = list(connect) if connect else None
    if isinstance(profile, str) and profile == "secure":
        if certs_dir is None:
            raise ValueError("--profile secure needs --certs DIR (ca.pem, this member's certificate and key)")
        return config_from_profile(
            "secure", fleet=fleet, role=role, agent_id=member_id, certs_dir=certs_dir, listen=listen_eps,
            connect=connect_eps, lease_ms=lease_ms,
        )  # fmt: skip
    if certs_dir is not None:
        raise ValueError(f"--certs is for --profile secure (got --profile {profile})")
    return config_from_profile(profile, listen=listen_eps, connect=connect_eps, lease_ms=lease_ms)


_IN_USE = re.compile(r"bound to (\S+?):? \[.*Address already in use")


def listen_in_use(error: BaseException) -> str | None:
    """The endpoint of a ``zenoh.open`` failure because a ``listen`` port is taken by another process, if that
    is what it is (a configuration error: exit 2, not a transient one to retry)."""
    m = _IN_USE.search(" ".join(str(error).split()))
    return m.group(1) if m else None
