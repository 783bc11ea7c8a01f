"""The zenoh session of a node: loopback-only unless asked, no multicast scouting.

The flag names follow zenoh-python's examples (``--listen``, ``--connect``, ``--mode``). With
none given a node listens on 127.0.0.1 only (port 0: any free port) and finds the others
through the endpoints it connects to (zenoh's gossip scouting); multicast scouting, which
would open UDP sockets on every interface, is off. Nothing listens beyond 127.0.0.1 unless an
endpoint says so.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import socket
from dataclasses import dataclass, field
from typing import Any

LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
"""Endpoint protocols whose address is HOST:PORT (checked here, before zenoh sees them)."""


class BusError(ValueError):
    """A bus option zenoh cannot use; ``str`` is ``"<option or endpoint>: <what>"``."""


def check_endpoint(endpoint: object, option: str = "endpoint") -> str:
    """``PROTOCOL/ADDRESS`` with, for an IP protocol, ``HOST:PORT`` (port 0-65535; ``[v6]``
    hosts in brackets). Raises BusError naming ``option`` and the endpoint."""
    if not isinstance(endpoint, str) or not endpoint.strip():
        raise BusError(f"{option} {endpoint!r}: empty; expected e.g. tcp/127.0.0.1:7447")
    where = f"{option} {endpoint}"
    proto, sep, address = endpoint.partition("/")
    address = address.split("?", 1)[0].split("#", 1)[0]  # zenoh's metadata and config parts
    if not sep or not proto or not address:
        raise BusError(f"{where}: expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447")
    if proto not in IP_PROTOCOLS:
        return endpoint  # unix sockets, serial ports...: zenoh's own rules
    host, colon, port = address.rpartition(":")
    if not colon or not host or host in ("[]",):
        raise BusError(f"{where}: expected {proto}/HOST:PORT, e.g. {proto}/127.0.0.1:7447")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise BusError(f"{where}: the port must be a number from 0 to 65535, got {port!r}")
    return endpoint


def _host_of(endpoint: str) -> tuple[str, int] | None:
    proto, _, address = endpoint.partition("/")
    if proto not in ("tcp", "udp"):
        return None
    host, _, port = address.split("?", 1)[0].split("#", 1)[0].rpartition(":")
    return host.strip("[]"), int(port)


def check_listen_host(endpoint: str, option: str = "--listen") -> None:
    """Whether this machine can listen at the endpoint's host: the name resolves and a socket
    binds to it (on any free port: the endpoint's own may be taken by the time zenoh binds).
    Raises BusError naming the option and the endpoint."""
    hp = _host_of(endpoint)
    if hp is None:
        return
    host, _ = hp
    kind = socket.SOCK_STREAM if endpoint.startswith("tcp/") else socket.SOCK_DGRAM
    try:
        infos = socket.getaddrinfo(host, 0, type=kind)
    except (OSError, UnicodeError) as e:
        raise BusError(f"{option} {endpoint}: unknown host {host!r} ({e})") from None
    errors = []
    for family, stype, proto, _, addr in infos:
        try:
            with socket.socket(family, stype, proto) as s:
                s.bind((*addr[:1], 0, *addr[2:]))
            return
        except OSError as e:
            errors.append(e.strerror or str(e))
    raise BusError(
        f"{option} {endpoint}: cannot listen on {host} here ({'; '.join(errors) or 'no address'})"
    )


@dataclass(frozen=True)
class BusConfig:
    """Where a node's zenoh session listens and what it connects to."""

    mode: str = "peer"
    listen: tuple[str, ...] = (LOOPBACK_ANY_PORT,)
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise BusError(f"--mode: must be peer, client or router, got {self.mode!r}")
        for e in self.listen:
            check_endpoint(e, "--listen")
        for e in self.connect:
            check_endpoint(e, "--connect")
        if self.mode == "client" and not self.connect:
            raise BusError("--mode client: a client only connects; give --connect ENDPOINT")

    def to_zenoh(self) -> Any:
        import zenoh

        config = zenoh.Config()
        config.insert_json5("mode", json.dumps(self.mode))
        config.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        # A client never listens; a peer or router with no endpoint would listen everywhere.
        if self.mode != "client":
            config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        return config

    def to_args(self) -> list[str]:
        """The command-line flags that give a child process this config."""
        out = ["--mode", self.mode]
        for e in self.listen:
            out += ["--listen", e]
        for e in self.connect:
            out += ["--connect", e]
        return out


def add_bus_options(p: argparse.ArgumentParser) -> None:
    """``--mode``, ``--listen ENDPOINT``, ``--connect ENDPOINT`` (repeatable)."""
    g = p.add_argument_group("network (zenoh)")
    g.add_argument(
        "--mode", choices=("peer", "client", "router"), default="peer", help="(default peer)"
    )
    g.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"listen here, e.g. tcp/192.168.1.5:7447 (default {LOOPBACK_ANY_PORT}: this"
        " machine only); repeatable",
    )
    g.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="connect to another node's endpoint, e.g. tcp/192.168.1.5:7447; repeatable",
    )


def bus_config_from_args(args: argparse.Namespace) -> BusConfig:
    """The BusConfig of the bus options, checked before anything is written or opened: a
    malformed endpoint, a client with nothing to connect to or a host this machine cannot
    listen on is a CommandError naming the option (exit 2)."""
    from app.errors import CommandError

    try:
        config = BusConfig(
            mode=args.mode,
            listen=tuple(args.listen) if args.listen is not None else (LOOPBACK_ANY_PORT,),
            connect=tuple(args.connect or ()),
        )
        if config.mode != "client":
            for e in config.listen:
                check_listen_host(e)
    except BusError as e:
        where, _, what = str(e).partition(": ")
        raise CommandError(where, what) from None
    return config


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for the session's meeting point)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def open_session(config: BusConfig) -> Any:
    """An open zenoh session for ``config`` (close it, or use it as a context manager)."""
    import zenoh

    from app.errors import CommandError

    try:
        return zenoh.open(config.to_zenoh())
    except zenoh.ZError as e:
        # zenoh's message ends in its source location: keep the first line, drop that
        what = str(e).splitlines()[0] if str(e) else type(e).__name__
        what = what.split(" at /", 1)[0].strip()
        endpoints = " ".join((*config.listen, *config.connect)) or config.mode
        raise CommandError(f"zenoh ({endpoints})", f"the session did not open: {what}") from None


LINGER_S = 0.3
"""Real seconds a node waits between its last publication and closing its session: zenoh has no
flush, and a session closed at once can lose the messages still queued (the tail of frames
after the end, the end itself)."""


@dataclass
class Publishers:
    """A node's publishers, declared once with the congestion control each topic needs:
    steps, events, actions, predictions and the belief must not be dropped (BLOCK); frames
    block too - the agent needs every frame of a window - but are sent without the express
    flag so that they batch."""

    session: Any
    _pubs: dict[str, Any] = field(default_factory=dict)

    def publisher(self, key: str, *, reliable: bool = True, express: bool = False) -> Any:
        import zenoh

        if key not in self._pubs:
            self._pubs[key] = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK
                if reliable
                else zenoh.CongestionControl.DROP,
                express=express,
            )
        return self._pubs[key]

    def put(self, key: str, payload: bytes, *, reliable: bool = True, express: bool = False):
        self.publisher(key, reliable=reliable, express=express).put(payload)

    def close(self) -> None:
        for p in self._pubs.values():
            with contextlib.suppress(Exception):  # already gone with its session
                p.undeclare()
        self._pubs.clear()
