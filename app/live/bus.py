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
TLS_LOOPBACK_ANY_PORT = "tls/127.0.0.1:0"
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


ROLES = ("game", "reaction", "agent", "recorder", "hub")
"""The roles of a session's processes: a node's certificate names its role (``--tls``)."""

CONNECT_TIMEOUT_S = 10.0


@dataclass(frozen=True)
class BusConfig:
    """Where a node's zenoh session listens, what it connects to and how it proves who it is.

    ``mode`` "" picks the mode from the endpoints: a node that only connects is a zenoh
    *client* - it reaches everyone through the node it connects to (the session's hub, a
    router; a peer routes for its clients too) and listens nowhere; otherwise a *peer*, which
    listens on 127.0.0.1 only unless ``listen`` says where. Peers that only connect to a
    third would exchange nothing across machines (peers do not route for other peers), which
    is why a connecting node is a client unless told otherwise.
    """

    mode: str = ""
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    tls: str | None = None
    """A keys folder (``empathic keys``): its ``ca.pem`` and this role's certificate and key."""
    role: str = ""
    zenoh_config: str | None = None
    """A zenoh JSON5 config file read first; the fields above are set over it."""
    guard_session: str | None = None
    """The hub only: the session whose keys its access control guards (needs ``tls``)."""
    connect_timeout: float = CONNECT_TIMEOUT_S

    def __post_init__(self) -> None:
        if self.mode not in ("", "peer", "client", "router"):
            raise BusError(f"--mode: must be peer, client or router, got {self.mode!r}")
        if not self.mode:
            object.__setattr__(
                self, "mode", "client" if self.connect and not self.listen else "peer"
            )
        if self.mode != "client" and not self.listen and not self.tls:
            object.__setattr__(self, "listen", (LOOPBACK_ANY_PORT,))
        for e in self.listen:
            check_endpoint(e, "--listen")
        for e in self.connect:
            check_endpoint(e, "--connect")
        if self.mode == "client" and not self.connect:
            raise BusError("--mode client: a client only connects; give --connect ENDPOINT")
        if self.mode == "client" and self.listen:
            raise BusError("--listen: a client listens nowhere; use --mode peer or router")
        if self.tls is not None:
            if self.role not in ROLES:
                raise BusError(f"--tls: no role for this process ({self.role!r})")
            for option, endpoints in (("--listen", self.listen), ("--connect", self.connect)):
                for e in endpoints:
                    if not e.startswith("tls/"):
                        raise BusError(f"{option} {e}: with --tls every endpoint is tls/HOST:PORT")
        if self.guard_session is not None and self.tls is None:
            raise BusError("--tls: access control keys on certificates: give --tls DIR")
        if not self.connect_timeout > 0:
            raise BusError(f"--connect-timeout: must be > 0 s, got {self.connect_timeout}")

    def to_zenoh(self) -> Any:
        import zenoh

        if self.zenoh_config is not None:
            config = _zenoh_config_from_file(self.zenoh_config)
        else:
            config = zenoh.Config()
        config.insert_json5("mode", json.dumps(self.mode))
        config.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        # A client never listens; a peer or router with no endpoint would listen everywhere.
        if self.mode != "client":
            config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.tls is not None:
            from app.live import security

            security.apply_tls(config, self.tls, self.role)
            if self.guard_session is not None:
                security.apply_access_control(config, self.guard_session)
        return config

    def to_args(self) -> list[str]:
        """The command-line flags that give a child process this config."""
        out = ["--mode", self.mode]
        for e in self.listen:
            out += ["--listen", e]
        for e in self.connect:
            out += ["--connect", e]
        if self.tls is not None:
            out += ["--tls", self.tls]
        if self.zenoh_config is not None:
            out += ["--zenoh-config", self.zenoh_config]
        if self.connect_timeout != CONNECT_TIMEOUT_S:
            out += ["--connect-timeout", repr(self.connect_timeout)]
        return out


def add_bus_options(p: argparse.ArgumentParser) -> None:
    """``--mode``, ``--listen``/``--connect ENDPOINT`` (repeatable), ``--connect-timeout``,
    ``--tls DIR`` and ``--zenoh-config FILE``."""
    g = p.add_argument_group(
        "network (zenoh)",
        "By default a node that connects is a client of the node it connects to (the"
        " session's hub) and listens nowhere; one that does not connect listens on"
        " 127.0.0.1 only. Nothing listens beyond this machine unless --listen says so.",
    )
    g.add_argument(
        "--mode",
        choices=("peer", "client", "router"),
        default="",
        help="(default: client when only --connect is given, else peer)",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"listen here, e.g. tcp/192.168.1.5:7447 (a peer's default {LOOPBACK_ANY_PORT}:"
        " this machine only); repeatable",
    )
    g.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="connect to the session's hub, e.g. tcp/192.168.1.5:7447; repeatable",
    )
    g.add_argument(
        "--connect-timeout",
        type=float,
        default=CONNECT_TIMEOUT_S,
        metavar="S",
        help="give up (exit 2, naming the endpoint) when no --connect endpoint answers"
        f" within S real seconds (default {CONNECT_TIMEOUT_S:g})",
    )
    g.add_argument(
        "--tls",
        default=None,
        metavar="DIR",
        help="mutual TLS: DIR holds ca.pem and this node's certificate and key, made by"
        " 'empathic keys' (every endpoint is then tls/HOST:PORT)",
    )
    g.add_argument(
        "--zenoh-config",
        default=None,
        metavar="FILE",
        help="a zenoh JSON5 config file for anything else zenoh offers (the options above"
        " are set over it)",
    )


def bus_config_from_args(args: argparse.Namespace) -> BusConfig:
    """The BusConfig of the bus options, checked before anything is written or opened: a
    malformed endpoint, a client with nothing to connect to, a host this machine cannot
    listen on or a keys folder without this role's certificate is a CommandError naming the
    option or the file (exit 2). The role comes from the parser (``bus_role``)."""
    from app.errors import CommandError

    role = getattr(args, "bus_role", "")
    try:
        config = BusConfig(
            mode=getattr(args, "mode", "") or "",
            listen=tuple(args.listen or ()),
            connect=tuple(args.connect or ()),
            tls=getattr(args, "tls", None),
            role=role,
            zenoh_config=getattr(args, "zenoh_config", None),
            guard_session=args.session if role == "hub" and getattr(args, "tls", None) else None,
            connect_timeout=getattr(args, "connect_timeout", CONNECT_TIMEOUT_S),
        )
        if config.mode != "client":
            for e in config.listen:
                check_listen_host(e)
        if config.zenoh_config is not None:
            _check_zenoh_config_file(config.zenoh_config)
        if config.tls is not None:
            config.to_zenoh()  # the certificates are read (and checked) here, before any node opens
    except BusError as e:
        where, _, what = str(e).partition(": ")
        raise CommandError(where, what) from None
    except ValueError as e:  # security.SecurityError: "<file>: <what>"
        where, _, what = str(e).partition(": ")
        raise CommandError(where, what or "unusable") from None
    return config


MAX_CONFIG_BYTES = 1 << 20
MAX_CONFIG_DEPTH = 64


def read_zenoh_config(path: str) -> str:
    """The text of a zenoh JSON5 config file, checked before zenoh parses it: a regular file
    (a FIFO would hang the node), at most 1 MiB of UTF-8, nested at most 64 deep (zenoh's
    parser recurses: a deeply nested file crashes the process). Raises BusError "<file>: ..."."""
    from app.errors import CommandError
    from app.outputs import open_input

    try:
        with open_input(path, "zenoh config") as f:
            data = f.read(MAX_CONFIG_BYTES + 1)
    except CommandError as e:
        raise BusError(str(e)) from None
    except OSError as e:
        raise BusError(f"{path}: cannot read the zenoh config ({e.strerror or e})") from None
    if len(data) > MAX_CONFIG_BYTES:
        raise BusError(f"{path}: a zenoh config of more than {MAX_CONFIG_BYTES} bytes")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise BusError(f"{path}: not UTF-8 text (byte {e.start})") from None
    if _depth(text) > MAX_CONFIG_DEPTH:
        raise BusError(f"{path}: nested more than {MAX_CONFIG_DEPTH} deep")
    return text


def _depth(text: str) -> int:
    """The deepest nesting of brackets outside strings and comments (JSON5)."""
    depth = deepest = 0
    i, n, quote = 0, len(text), ""
    while i < n:
        c = text[i]
        if quote:
            if c == "\\":
                i += 1
            elif c == quote:
                quote = ""
        elif c in "\"'":
            quote = c
        elif text.startswith("//", i):
            i = text.find("\n", i)
            i = n if i < 0 else i
        elif text.startswith("/*", i):
            i = text.find("*/", i + 2)
            i = n if i < 0 else i + 1
        elif c in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif c in "]}":
            depth -= 1
        i += 1
    return deepest


def _zenoh_config_from_file(path: str) -> Any:
    import zenoh

    text = read_zenoh_config(path)
    try:
        return zenoh.Config.from_json5(text)
    except (zenoh.ZError, ValueError) as e:
        what = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise BusError(f"{path}: not a zenoh config file ({what.split(' at /', 1)[0]})") from None


def _check_zenoh_config_file(path: str) -> None:
    _zenoh_config_from_file(path)


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for the session's meeting point)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def open_session(config: BusConfig) -> Any:
    """An open zenoh session for ``config`` (close it, or use it as a context manager).

    A session that connects must reach one of its endpoints within ``connect_timeout`` real
    seconds (a client's open fails at once while its router is not up: it is retried), or
    this raises a CommandError naming the endpoints - a node that cannot reach its session
    says so and exits instead of running alone."""
    import time

    import zenoh

    from app.errors import CommandError

    endpoints = " ".join((*config.listen, *config.connect)) or config.mode
    deadline = time.monotonic() + config.connect_timeout
    while True:
        try:
            session = zenoh.open(config.to_zenoh())
        except zenoh.ZError as e:
            # zenoh's message ends in its source location: keep the first line, drop that
            what = str(e).splitlines()[0] if str(e) else type(e).__name__
            what = what.split(" at /", 1)[0].strip()
            if config.mode == "client" and time.monotonic() < deadline:
                time.sleep(0.1)
                continue
            if config.mode == "client":
                what = f"no session answered within {config.connect_timeout:g} s ({what})"
            where = f"zenoh ({endpoints})"
            raise CommandError(where, f"the session did not open: {what}") from None
        if config.mode == "client" or not config.connect:
            return session
        # A peer opens at once and connects in the background: wait until it met someone.
        while time.monotonic() < deadline:
            if list(session.info.peers_zid()) or list(session.info.routers_zid()):
                return session
            time.sleep(0.05)
        with contextlib.suppress(Exception):
            session.close()
        raise CommandError(
            f"zenoh ({' '.join(config.connect)})",
            f"no session answered within {config.connect_timeout:g} s",
        )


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
