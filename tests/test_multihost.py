"""The study rig across machines, on machines the test makes: Linux network namespaces, one
per host, each joined to the hub's host by its own veth pair (loopback would hide the bug:
there every address is reachable from every process).

host A (the hub's): ``empathic node hub``, the game and the recorder; host B: the reaction
node (the webcam machine); host C: the agent. The documented recipe must give the session a
single machine gives with the same seed (lockstep sessions are exact), and the recipe that
used to learn nothing in silence (peers connecting to a peer) must now end with exit 1 and say
why. Every process started is killed by its process group and every namespace deleted, on
every exit path.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from support import wait_until

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
PORT = 7447


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=20)


class Hosts:
    """Three namespaces A, B, C; B and C each joined to A by a veth pair (10.x.1.0/24 and
    10.x.2.0/24). ``lan(host)`` is the address of A that ``host`` reaches."""

    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:6]
        self.ns = {h: f"em{tag}{h}" for h in "ABC"}
        self.net = 100 + int(tag[:2], 16) % 100  # 10.<net>.* : unlikely to clash with the host's
        self.made: list[str] = []
        try:
            for h in "ABC":
                _ip("netns", "add", self.ns[h])
                self.made.append(self.ns[h])
                _ip("-n", self.ns[h], "link", "set", "lo", "up")
            for i, h in ((1, "B"), (2, "C")):
                a_end, h_end = f"v{tag}a{i}", f"v{tag}{h}"
                _ip("link", "add", a_end, "type", "veth", "peer", "name", h_end)
                _ip("link", "set", a_end, "netns", self.ns["A"])
                _ip("link", "set", h_end, "netns", self.ns[h])
                _ip("-n", self.ns["A"], "addr", "add", f"10.{self.net}.{i}.1/24", "dev", a_end)
                _ip("-n", self.ns[h], "addr", "add", f"10.{self.net}.{i}.2/24", "dev", h_end)
                _ip("-n", self.ns["A"], "link", "set", a_end, "up")
                _ip("-n", self.ns[h], "link", "set", h_end, "up")
        except BaseException:
            self.close()
            raise

    def lan(self, host: str, proto: str = "tcp") -> str:
        """The hub's endpoint as seen from ``host`` (A reaches it on B's link)."""
        return f"{proto}/{self.hub_hosts()[host == 'C']}:{PORT}"

    def hub_hosts(self) -> list[str]:
        return [f"10.{self.net}.1.1", f"10.{self.net}.2.1"]

    def hub_listen(self, proto: str = "tcp") -> list[str]:
        return [f"{proto}/{h}:{PORT}" for h in self.hub_hosts()]

    def start(self, host: str, node_args: list[str], log: Path) -> subprocess.Popen:
        cmd = ["ip", "netns", "exec", self.ns[host], PY, "-m", "app.cli", "node", *node_args]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        return subprocess.Popen(
            cmd, cwd=ROOT, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip

    def close(self) -> None:
        for ns in reversed(self.made):  # the veth pairs go with their namespaces
            with contextlib.suppress(subprocess.SubprocessError):
                _ip("netns", "del", ns)
        self.made.clear()


@pytest.fixture
def hosts():
    if sys.platform != "linux" or shutil.which("ip") is None:
        pytest.skip("network namespaces need Linux and iproute2's ip")
    if os.geteuid() != 0:
        pytest.skip("making network namespaces needs root")
    try:
        h = Hosts()
    except subprocess.CalledProcessError as e:
        pytest.skip(f"this machine forbids network namespaces: {e.stderr.decode().strip()}")
    try:
        yield h
    finally:
        h.close()


def _kill(procs: dict[str, subprocess.Popen]) -> None:
    for p in procs.values():
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    for p in procs.values():
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(timeout=10)


def _read(path: Path) -> str:
    return path.read_text() if path.exists() else ""


def _strip_bus(args: list[str]) -> list[str]:
    """A node's options from an online session's config.json, less its bus options."""
    out, skip = [], False
    for a in args:
        if skip:
            skip = False
        elif a in ("--mode", "--connect", "--listen"):
            skip = True
        else:
            out.append(a)
    return out


def _one_machine(tmp_path: Path, seed: str) -> tuple[Path, dict[str, list[str]]]:
    out = tmp_path / "one"
    cmd = [PY, "-m", "app.cli", "online", "--headless", "--steps", "40", "--seed", seed,
           "--time-scale", "50", "--out", str(out), "--session", "lab1"]  # fmt: skip
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    nodes = json.loads((out / "config.json").read_text())["nodes"]
    return out, {n: _strip_bus(a[3:]) for n, a in nodes.items()}


def _keys(folder: Path, hub_hosts: list[str]) -> None:
    """The README's recipe: a CA, a certificate per role, the hub's naming its addresses."""
    from app.cli import main

    assert main(["keys", "init", str(folder)]) == 0
    for role in ("game", "reaction", "agent", "recorder"):
        assert main(["keys", "issue", str(folder), role]) == 0
    assert main(["keys", "issue", str(folder), "hub", *[f"--host={h}" for h in hub_hosts]]) == 0


@pytest.mark.parametrize("tls", [False, True], ids=["tcp", "mtls"])
def test_the_recipe_across_three_hosts_gives_the_one_machine_session(hosts, tmp_path, tls):
    from app.live.recorder import reproducible_record

    one, node_args = _one_machine(tmp_path, "5")
    rec = tmp_path / "rec"
    logs = {n: tmp_path / f"{n}.log" for n in ("hub", "recorder", "reaction", "agent", "game")}
    proto, sec = "tcp", []
    if tls:
        _keys(tmp_path / "keys", hosts.hub_hosts())
        proto, sec = "tls", ["--tls", str(tmp_path / "keys")]
    listen = [x for e in hosts.hub_listen(proto) for x in ("--listen", e)]
    procs: dict[str, subprocess.Popen] = {}
    try:
        procs["hub"] = hosts.start("A", ["hub", "--session", "lab1", *sec, *listen], logs["hub"])
        wait_until(lambda: "hub: session lab1 on" in _read(logs["hub"]), 60, "the hub")
        procs["recorder"] = hosts.start(
            "A",
            ["recorder", "--session", "lab1", "--time-scale", "50", *sec,
             "--connect", hosts.lan("A", proto), "--out", str(rec)],
            logs["recorder"],
        )  # fmt: skip
        wait_until(lambda: "up" in _read(rec / "events.log"), 60, "the recorder")
        for name, host in (("reaction", "B"), ("agent", "C"), ("game", "A")):
            procs[name] = hosts.start(
                host,
                [name, *node_args[name], *sec, "--connect", hosts.lan(host, proto)],
                logs[name],
            )
        for name in ("game", "agent", "reaction", "recorder"):
            assert procs[name].wait(timeout=120) == 0, f"{name}: {_read(logs[name])}"
        assert "agent joined" in _read(logs["hub"]) and "reaction joined" in _read(logs["hub"])
        agent = _read(logs["agent"])
        assert " 0 scored" not in agent, agent
        # the whole session, as one machine records it with the same seed and options
        assert reproducible_record(rec) == reproducible_record(one)
        preds = [json.loads(x) for x in (rec / "predictions.jsonl").read_text().splitlines()]
        assert preds and all(p["probs"] is not None for p in preds), preds[:3]
    finally:
        _kill(procs)


def test_peers_that_cannot_meet_end_with_exit_1_and_say_why(hosts, tmp_path):
    # The recipe that used to learn nothing in silence: every node a *peer* connecting to the
    # game's, which does not route between peers on other hosts - the frames never reach the
    # agent. The session still runs to its end; now the agent says so and exits 1.
    game_ep = hosts.hub_listen()
    common = ["--session", "lab2", "--time-scale", "50", "--mode", "peer"]
    logs = {n: tmp_path / f"{n}.log" for n in ("reaction", "agent", "game")}
    procs: dict[str, subprocess.Popen] = {}
    try:
        procs["game"] = hosts.start(
            "A",
            ["game", *common, *[x for e in game_ep for x in ("--listen", e)], "--headless",
             "--steps", "30", "--wait-for", "agent,reaction"],
            logs["game"],
        )  # fmt: skip
        for name, host in (("reaction", "B"), ("agent", "C")):
            procs[name] = hosts.start(
                host, [name, *common, "--connect", hosts.lan(host)], logs[name]
            )
        assert procs["game"].wait(timeout=120) == 0, _read(logs["game"])
        assert procs["agent"].wait(timeout=60) == 1, _read(logs["agent"])
        assert "the session taught nothing: no frame arrived" in _read(logs["agent"])
    finally:
        _kill(procs)


def test_a_node_that_cannot_reach_its_hub_exits_2_naming_the_endpoint(hosts, tmp_path):
    log = tmp_path / "agent.log"
    nowhere = f"tcp/10.{hosts.net}.2.1:{PORT}"  # host A's address, where no hub listens
    started = time.monotonic()
    proc = hosts.start(
        "C", ["agent", "--session", "lab3", "--connect", nowhere, "--connect-timeout", "1"], log
    )
    try:
        assert proc.wait(timeout=60) == 2, _read(log)
    finally:
        _kill({"agent": proc})
    assert time.monotonic() - started < 50
    text = _read(log)
    assert f"empathic: error: zenoh ({nowhere}):" in text and "within 1 s" in text, text
