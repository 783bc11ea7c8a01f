"""The hub of a session across machines: a zenoh router every other node connects to.

Peers do not route for other peers, so nodes on three machines that each connect to a fourth
would exchange nothing; a router does. The hub publishes and subscribes nothing of the session
itself: it relays, logs who joins and leaves (their liveliness tokens), and - with ``--tls
DIR`` - admits only nodes with a certificate of the session's CA, each to its own role's keys
(:func:`app.live.security.apply_access_control`). It runs until SIGTERM/SIGINT, or with
``--until-end`` until the game's ``end`` has been relayed.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
import threading
import time
from typing import Any

from app.errors import CommandError
from app.live.bus import LINGER_S, bus_config_from_args, open_session
from app.live.protocol import Keys
from app.live.signals import install_stop_signals


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--until-end",
        action="store_true",
        help="exit once the session's game has ended (default: run until Ctrl-C/SIGTERM)",
    )


def check_args(args: argparse.Namespace) -> None:
    if not args.listen:
        raise CommandError("--listen", "the hub needs an endpoint the nodes can reach")
    if args.mode not in ("", "router"):
        raise CommandError("--mode", f"the hub is a router, not a {args.mode}")


def run(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Relay the session until stopped (exit 0)."""
    check_args(args)
    config = dataclasses.replace(bus_config_from_args(args), mode="router")
    keys = Keys(args.session)
    stop = stop or threading.Event()
    restore = install_stop_signals(stop.set)
    ended = threading.Event()
    seen: dict[str, int] = {}

    def on_alive(sample: Any) -> None:
        node = str(sample.key_expr).rsplit("/", 1)[-1]
        joined = sample.kind == zenoh.SampleKind.PUT
        seen[node] = seen.get(node, 0) + joined
        print(f"hub: {node} {'joined' if joined else 'left'}", file=sys.stderr, flush=True)

    import zenoh

    session = open_session(config)
    declared = []
    try:
        guard = " (mutual TLS, access by role)" if config.tls else ""
        print(
            f"hub: session {args.session} on {' '.join(config.listen)}{guard}",
            file=sys.stderr,
            flush=True,
        )
        declared.append(
            session.liveliness().declare_subscriber(keys.alive_all, on_alive, history=True)
        )
        if args.until_end:
            declared.append(session.declare_subscriber(keys.end, lambda _s: ended.set()))
        while not stop.is_set() and not ended.is_set():
            stop.wait(0.1)
        if ended.is_set():
            time.sleep(LINGER_S * 3)  # the end, and what follows it, still on its way through
    finally:
        for d in reversed(declared):
            with contextlib.suppress(Exception):  # already gone with its session
                d.undeclare()
        session.close()
        restore()
        joined = ", ".join(f"{n} x{c}" for n, c in sorted(seen.items())) or "nobody"
        print(f"hub: session {args.session} over; joined: {joined}", flush=True)
    return 0
