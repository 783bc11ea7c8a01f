"""The zenoh bus of a live session (app/live/bus.py): loopback only, no multicast, and robust.

- ``BusConfig``'s defaults: multicast scouting off, listening on 127.0.0.1 only;
- two sessions on loopback exchange messages and queries;
- an open session, and a running ``empathic online`` session's nodes, have no socket bound
  beyond 127.0.0.1 (read from /proc/net for each process's own socket inodes);
- garbage published on every key of a running session: it completes, no node crashes, and
  the nodes count the drops.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from app.live.bus import LOOPBACK_ANY_PORT, BusConfig, Publishers, open_session
from app.live.protocol import Keys

zenoh = pytest.importorskip("zenoh")

ROOT = Path(__file__).resolve().parents[1]
SESSION_TIMEOUT = 120.0  # real seconds a 40-step session may take on a loaded 2-core machine


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def session_id(tag: str) -> str:
    return f"test-{tag}-{uuid.uuid4().hex[:8]}"


# --- sockets of a process, from /proc --------------------------------------------------------


def socket_inodes(pid: int | str = "self") -> set[str]:
    out = set()
    with contextlib.suppress(OSError):
        for fd in os.listdir(f"/proc/{pid}/fd"):
            with contextlib.suppress(OSError):
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
                if link.startswith("socket:["):
                    out.add(link[8:-1])
    return out


def _address(hex_addr: str) -> str:
    host, port = hex_addr.split(":")
    raw = bytes.fromhex(host)
    if len(raw) == 4:
        ip = socket.inet_ntop(socket.AF_INET, raw[::-1])
    else:  # four little-endian 32-bit words
        words = b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4))
        ip = socket.inet_ntop(socket.AF_INET6, words)
    return f"{ip}:{int(port, 16)}"


def inet_sockets(pid: int | str = "self") -> list[tuple[str, str, str]]:
    """``(protocol, local address, state)`` of every IP socket the process holds."""
    inodes = socket_inodes(pid)
    found = []
    for proto in ("tcp", "tcp6", "udp", "udp6", "raw", "raw6"):
        with contextlib.suppress(OSError):
            lines = Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]
            for line in lines:
                f = line.split()
                if len(f) > 9 and f[9] in inodes:
                    found.append((proto, _address(f[1]), f[3]))
    return found


def is_loopback(address: str) -> bool:
    ip = address.rsplit(":", 1)[0]
    return (
        ip.startswith("127.") or ip in ("::1", "::ffff:127.0.0.1") or ip.startswith("::ffff:127.")
    )


def beyond_loopback(pid: int | str = "self") -> list[tuple[str, str, str]]:
    return [s for s in inet_sockets(pid) if not is_loopback(s[1])]


# --- processes --------------------------------------------------------------------------------


def children_of(pid: int) -> list[int]:
    """Every live descendant of ``pid`` (read from /proc)."""
    parents: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        with contextlib.suppress(OSError, IndexError, ValueError):
            stat = Path(f"/proc/{entry}/stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            parents.setdefault(ppid, []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        for c in parents.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def cmdline(pid: int) -> str:
    with contextlib.suppress(OSError):
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    return ""


class Online:
    """``empathic online ...`` as a subprocess in its own process group; :meth:`close` stops it
    and every process it started, by PID, on every path."""

    def __init__(self, args: list[str], out: Path) -> None:
        self.out = out
        self.known: set[int] = set()
        self.log = out.parent / f"{out.name}.stderr"
        self._err = open(self.log, "wb")  # noqa: SIM115 - closed in close()
        self.process = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "online", *args, "--out", str(out)],
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=self._err,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    def nodes(self) -> list[int]:
        kids = children_of(self.process.pid)
        self.known.update(kids)
        return kids

    def wait(self, timeout: float = SESSION_TIMEOUT) -> int:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.nodes()  # remember every PID it started, to stop them if need be
            code = self.process.poll()
            if code is not None:
                return code
            time.sleep(0.1)
        raise AssertionError(f"the session did not end within {timeout:.0f} s: {self.output()}")

    def output(self) -> str:
        self._err.flush()
        return self.log.read_text(errors="replace")[-4000:]

    def close(self) -> None:
        self.nodes()
        if self.process.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait(timeout=10)
        for pid in self.known:  # the nodes lead their own process groups
            with contextlib.suppress(ProcessLookupError, PermissionError):
                if cmdline(pid):
                    os.kill(pid, signal.SIGKILL)
        self._err.close()


# --- the configuration -----------------------------------------------------------------------


def test_default_config_is_loopback_only_without_multicast():
    c = BusConfig()
    assert c.mode == "peer" and c.listen == (LOOPBACK_ANY_PORT,) and c.connect == ()
    assert c.multicast_scouting is False
    z = c.to_zenoh()
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    listen = json.loads(z.get_json("listen/endpoints"))
    assert listen == ["tcp/127.0.0.1:0"]
    assert json.loads(z.get_json("connect/endpoints")) == []
    assert json.loads(z.get_json("mode")) == "peer"


def test_config_round_trips_through_child_flags():
    import argparse

    from app.live.bus import add_bus_options, bus_config_from_args

    c = BusConfig(listen=("tcp/127.0.0.1:7001",), connect=("tcp/127.0.0.1:7002",))
    p = argparse.ArgumentParser()
    add_bus_options(p)
    assert bus_config_from_args(p.parse_args(c.to_args())) == c
    assert bus_config_from_args(p.parse_args([])) == BusConfig()
    for bad in ({"mode": "broker"}, {"listen": ("7447",)}, {"connect": ("",)}):
        with pytest.raises(ValueError):
            BusConfig(**bad)


# --- two sessions on loopback ----------------------------------------------------------------


def test_two_sessions_on_loopback_exchange_messages_and_queries():
    port = free_port()
    keys = Keys(session_id("pair"))
    got: list[bytes] = []
    arrived = threading.Event()

    def on_sample(sample):
        got.append(bytes(sample.payload.to_bytes()))
        if len(got) == 3:
            arrived.set()

    a = open_session(BusConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    b = None
    try:
        sub = a.declare_subscriber(keys.event, on_sample)
        queryable = a.declare_queryable(
            keys.clock, lambda q: q.reply(keys.clock, b'{"v":1,"kind":"clock","game_t":1.5}')
        )
        b = open_session(BusConfig(connect=(f"tcp/127.0.0.1:{port}",)))
        pubs = Publishers(b)
        deadline = time.monotonic() + 20
        reply = None
        while reply is None and time.monotonic() < deadline:  # until the two have met
            for r in b.get(keys.clock, timeout=1.0):
                if r.ok is not None:
                    reply = bytes(r.ok.payload.to_bytes())
            time.sleep(0.05)
        assert reply == b'{"v":1,"kind":"clock","game_t":1.5}'
        pubs.publisher(keys.event)  # declared, then wait until it has a match
        while not pubs.publisher(keys.event).matching_status.matching:
            assert time.monotonic() < deadline, "the subscriber never matched"
            time.sleep(0.05)
        for i in range(3):
            pubs.put(keys.event, f"m{i}".encode())
        assert arrived.wait(20), got
        assert got == [b"m0", b"m1", b"m2"]
        pubs.close()
        sub.undeclare()
        queryable.undeclare()
    finally:
        if b is not None:
            b.close()
        a.close()


def test_an_open_session_listens_on_loopback_only():
    before = set(inet_sockets())
    s = open_session(BusConfig())
    try:
        time.sleep(0.3)  # let zenoh open whatever it opens
        opened = [x for x in inet_sockets() if x not in before]
        assert any(p.startswith("tcp") and st == "0A" for p, _, st in opened), opened
        assert not [x for x in opened if not is_loopback(x[1])], opened
        assert not [x for x in opened if x[0].startswith("udp")], "no UDP (multicast) socket"
    finally:
        s.close()


# --- a running session ------------------------------------------------------------------------

ONLINE = ["--headless", "--steps", "40", "--time-scale", "20"]


def test_a_session_with_port_listens_there_on_loopback_only(tmp_path):
    # --port opens the hub to a program of one's own: one listener, 127.0.0.1:PORT, the
    # hub's; the nodes stay clients on the unix socket and open no listener at all.
    # (Without --port no TCP/UDP socket is opened: tests/test_privacy.py.)
    port = free_port()
    run = Online(
        [*ONLINE, "--session", session_id("sockets"), "--port", str(port)], tmp_path / "run"
    )
    try:
        seen: dict[int, list] = {}
        deadline = time.monotonic() + SESSION_TIMEOUT
        while run.process.poll() is None and time.monotonic() < deadline:
            for pid in [run.process.pid, *run.nodes()]:
                socks = inet_sockets(pid)
                if socks:
                    seen.setdefault(pid, [])
                    seen[pid] += [s for s in socks if s not in seen[pid]]
            time.sleep(0.1)
        assert run.wait() == 0, run.output()
        listening = {p: [s[1] for s in socks if s[2] == "0A"] for p, socks in seen.items()}
        listening = {p: a for p, a in listening.items() if a}
        assert listening == {run.process.pid: [f"127.0.0.1:{port}"]}, listening
        bad = {p: [s for s in socks if not is_loopback(s[1])] for p, socks in seen.items()}
        assert not any(bad.values()), f"bound beyond 127.0.0.1: {bad}"
        udp = {p: [s for s in socks if s[0].startswith("udp")] for p, socks in seen.items()}
        assert not any(udp.values()), f"UDP sockets (multicast scouting?): {udp}"
    finally:
        run.close()


# --- garbage on every topic ------------------------------------------------------------------


def garbage_payloads() -> list[bytes]:
    rng = np.random.default_rng(8)
    return [
        rng.bytes(64),
        b"",
        b"\xff\xfe\xfd",
        b"[" * 5000,
        b'{"v":2,"kind":"step","step":1}',
        b'{"v":1,"kind":"nonsense"}',
        b'{"v":1,"kind":"end","steps":NaN,"game_t":1.0,"reason":"done"}',
        b'{"v":1,"kind":"event","step":1,"t":Infinity,"end":2,"object":"passenger","reward":6}',
        b'{"v":1,"kind":"action","step":1,"action":7,"ranking":0,"decided_wall":0}',
        b'{"v":1,"kind":"offset","offset":"x","rtt":0,"camera_t":0}',
        b'{"v":1,"kind":"belief"}',
        b"EMPF\x01\x00\x05\x00" + b"\x00" * 30,  # frames whose count does not match
        b"EMPX\x01\x00\x01\x00" + b"\x00" * 180,  # wrong magic
        b"EMPF\x01\x00\x01\x00" + b"\x00" * 8 + np.float32(2.0).tobytes() + b"\x00" * 168,
    ]


def test_garbage_on_every_topic_is_dropped_and_counted(tmp_path):
    port = free_port()
    sid = session_id("garbage")
    keys = Keys(sid)
    topics = [
        keys.step, keys.event, keys.end, keys.clock, keys.action, keys.prediction,
        keys.belief, keys.frames, keys.offset,
    ]  # fmt: skip
    run = None
    flood = None
    stop = threading.Event()
    sent = [0]
    errors: list[BaseException] = []

    def flooder() -> None:
        nonlocal flood
        try:
            # we join the session's hub (its --port) as any node does, while it starts
            flood = open_session(BusConfig(connect=(f"tcp/127.0.0.1:{port}",)))
            pubs = Publishers(flood)
            payloads = garbage_payloads()
            while not stop.is_set():
                for key in topics:
                    for p in payloads:
                        pubs.put(key, p)
                        sent[0] += 1
                with contextlib.suppress(Exception):  # a garbage query, answered or not
                    flood.get(keys.clock, payload=b"\xff" * 10, timeout=0.2)
                time.sleep(0.05)
            pubs.close()
        except BaseException as e:  # reported by the test
            errors.append(e)

    thread = threading.Thread(target=flooder, daemon=True)
    try:
        out = tmp_path / "run"
        args = [*ONLINE, "--session", sid, "--port", str(port)]
        run = Online(args, out)
        thread.start()
        code = run.wait()
        stop.set()
        thread.join(10)
        assert not errors, errors
        assert code == 0, run.output()
        assert sent[0] > 1000
        log = (out / "events.log").read_text(errors="replace")
        assert "Traceback" not in log and "Traceback" not in run.output()
        exits = re.findall(r"exited (\w+) pid=\d+ code=(-?\d+)", log)
        assert exits and all(c == "0" for _, c in exits), exits
        # Every node said how many payloads it dropped, and dropped some.
        for node in ("game", "agent", "reaction"):
            lines = [ln for ln in log.splitlines() if f"[{node}]" in ln and "dropped" in ln]
            assert max(map(drop_count, lines), default=0) > 0, f"{node}: no drops in {lines}"
        steps = _session_steps(out)
        assert steps >= 40, f"the session played {steps} steps"
    finally:
        stop.set()
        thread.join(10)
        if run is not None:
            run.close()
        if flood is not None:
            flood.close()


def drop_count(line: str) -> int:
    """The drops a node's summary line reports: ``N dropped payloads``, ``dropped N`` or
    ``dropped payloads {reason: N, ...}``."""
    pairs = re.findall(r"(\d+) dropped payloads|dropped (\d+)", line)
    found = [int(a or b) for a, b in pairs]
    for counts in re.findall(r"dropped payloads (\{.*?\})", line):
        found.append(sum(int(n) for n in re.findall(r": (\d+)", counts)))
    return max(found, default=0)


def _session_steps(out: Path) -> int:
    """The last step in the session's per-step log (steps.csv)."""
    with open(out / "steps.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return max((int(r["step"]) for r in rows), default=0)
