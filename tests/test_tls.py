"""Mutual TLS and the hub's access control, on a real zenoh router on 127.0.0.1.

The router is the hub: it listens on ``tls/127.0.0.1:PORT`` with its certificate and the
access control of ``app.live.security``; every other session is a client with a certificate
from ``empathic keys``. What is checked: a certified role's own topics arrive; an uncertified
client (no certificate, or one from another CA) delivers nothing; a certified node publishing
another role's topics delivers nothing; the agent cannot receive what only the participant
sees (``screen/*``).
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from support import wait_until

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("cryptography")

SESSION = "tls1"
PREFIX = f"empathic/{SESSION}/"
ROLES = ("game", "reaction", "agent", "recorder", "hub")
SETTLE = 0.4  # real seconds for declarations to reach the router and the other clients


def _keys(folder: Path) -> Path:
    from app.live import security

    security.init_keys(folder)
    for role in ROLES:
        security.issue_keys(folder, role)
    return folder


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> Path:
    return _keys(tmp_path_factory.mktemp("tls") / "keys")


@pytest.fixture(scope="module")
def other_ca(tmp_path_factory) -> Path:
    return _keys(tmp_path_factory.mktemp("tls") / "other")


def _config(mode: str, endpoints: list[str], *, listen: bool) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(endpoints))
    else:
        c.insert_json5("connect/endpoints", json.dumps(endpoints))
    return c


@pytest.fixture(scope="module")
def hub(keys):
    from app.live import security
    from app.live.bus import free_loopback_port

    port = free_loopback_port()
    c = _config("router", [f"tls/127.0.0.1:{port}"], listen=True)
    security.apply_tls(c, keys, "hub")
    security.apply_access_control(c, SESSION)
    router = zenoh.open(c)
    yield f"tls/127.0.0.1:{port}"
    router.close()


def _client(hub: str, keys: Path | None, role: str | None):
    from app.live import security

    c = _config("client", [hub], listen=False)
    if keys is not None and role is not None:
        security.apply_tls(c, keys, role)
    elif keys is not None:  # trusts the hub, has no certificate of its own
        c.insert_json5(
            "transport/link/tls", json.dumps({"root_ca_certificate": str(keys / "ca.pem")})
        )
    return zenoh.open(c)


class _Inbox:
    def __init__(self) -> None:
        self.keys: list[str] = []
        self.lock = threading.Lock()

    def __call__(self, sample) -> None:
        with self.lock:
            self.keys.append(f"{str(sample.key_expr)[len(PREFIX) :]}={bytes(sample.payload)!r}")

    def seen(self) -> list[str]:
        with self.lock:
            return sorted(self.keys)


@pytest.fixture
def nodes(hub, keys):
    """Certified game, agent, reaction and recorder clients, each subscribed as its node is:
    the game to agent/action, the agent and the reaction node to game/** (and the reaction node
    to screen/**), the recorder to everything."""
    sessions = {r: _client(hub, keys, r) for r in ("game", "agent", "reaction", "recorder")}
    inbox = {r: _Inbox() for r in sessions}
    handles = [
        sessions["game"].declare_subscriber(PREFIX + "agent/action", inbox["game"]),
        sessions["agent"].declare_subscriber(PREFIX + "game/**", inbox["agent"]),
        sessions["agent"].declare_subscriber(PREFIX + "camera/**", inbox["agent"]),
        sessions["reaction"].declare_subscriber(PREFIX + "game/**", inbox["reaction"]),
        sessions["reaction"].declare_subscriber(PREFIX + "screen/**", inbox["reaction"]),
        sessions["recorder"].declare_subscriber(PREFIX + "**", inbox["recorder"]),
    ]
    time.sleep(SETTLE)
    yield sessions, inbox
    for h in handles:
        h.undeclare()
    for s in sessions.values():
        s.close()


def test_a_certified_role_delivers_its_own_topics(nodes):
    sessions, inbox = nodes
    sessions["agent"].put(PREFIX + "agent/action", b"a1")
    sessions["game"].put(PREFIX + "game/step", b"s1")
    sessions["reaction"].put(PREFIX + "camera/frames", b"f1")
    time.sleep(SETTLE)
    assert inbox["game"].seen() == ["agent/action=b'a1'"]
    assert inbox["agent"].seen() == ["camera/frames=b'f1'", "game/step=b's1'"]
    assert inbox["reaction"].seen() == ["game/step=b's1'"]
    assert inbox["recorder"].seen() == [
        "agent/action=b'a1'",
        "camera/frames=b'f1'",
        "game/step=b's1'",
    ]


def test_a_certified_node_cannot_publish_another_roles_topics(nodes, hub, keys):
    sessions, inbox = nodes
    # rogues of their own (a session delivers its own puts to its own subscribers locally)
    rogues = {r: _client(hub, keys, r) for r in ("reaction", "agent", "recorder")}
    try:
        for key in ("agent/action", "agent/belief", "game/step", "screen/step"):
            rogues["reaction"].put(PREFIX + key, b"forged")
        rogues["agent"].put(PREFIX + "game/end", b"forged")  # the agent is no game either
        rogues["agent"].put(PREFIX + "camera/frames", b"forged")
        rogues["recorder"].put(PREFIX + "agent/action", b"forged")  # the recorder only listens
        time.sleep(SETTLE)
    finally:
        for r in rogues.values():
            r.close()
    assert all(s.seen() == [] for s in inbox.values()), {r: s.seen() for r, s in inbox.items()}
    # and the honest traffic still flows
    sessions["agent"].put(PREFIX + "agent/action", b"ok")
    time.sleep(SETTLE)
    assert inbox["game"].seen() == ["agent/action=b'ok'"]


def test_the_agent_cannot_receive_what_only_the_participant_sees(nodes, hub, keys):
    sessions, inbox = nodes
    agent = sessions["agent"]
    own = _Inbox()
    handles = [
        agent.declare_subscriber(PREFIX + "screen/step", own),
        agent.declare_subscriber(PREFIX + "screen/**", own),
        agent.declare_subscriber(PREFIX + "**", own),  # a wide subscription is refused whole
    ]
    time.sleep(SETTLE)
    sessions["game"].put(PREFIX + "screen/step", b"reward")
    time.sleep(SETTLE)
    assert own.seen() == []
    assert "screen/step=b'reward'" not in inbox["agent"].seen()
    assert inbox["reaction"].seen() == ["screen/step=b'reward'"]  # the participant's side does
    assert inbox["recorder"].seen() == ["screen/step=b'reward'"]
    for h in handles:
        h.undeclare()


def test_the_clock_query_and_the_liveliness_tokens_pass(nodes):
    sessions, _ = nodes
    game = sessions["game"]
    qable = game.declare_queryable(
        PREFIX + "game/clock", lambda q: q.reply(PREFIX + "game/clock", b"t=1")
    )
    token = game.liveliness().declare_token(PREFIX + "alive/game")
    rogue_token = sessions["reaction"].liveliness().declare_token(PREFIX + "alive/agent")
    time.sleep(SETTLE)
    replies = list(sessions["reaction"].get(PREFIX + "game/clock", timeout=2.0))
    assert [bytes(r.ok.payload) for r in replies if r.ok is not None] == [b"t=1"]
    alive = sessions["agent"].liveliness().get(PREFIX + "alive/*", timeout=2.0)
    # the reaction node may not claim to be the agent
    assert sorted(str(r.ok.key_expr) for r in alive if r.ok is not None) == [PREFIX + "alive/game"]
    for h in (rogue_token, token, qable):
        h.undeclare()


def test_a_forged_clock_is_not_answered_by_another_role(nodes):
    sessions, _ = nodes
    fake = sessions["agent"].declare_queryable(
        PREFIX + "game/clock", lambda q: q.reply(PREFIX + "game/clock", b"t=forged")
    )
    time.sleep(SETTLE)
    replies = list(sessions["reaction"].get(PREFIX + "game/clock", timeout=1.0))
    assert [r.ok for r in replies if r.ok is not None] == []
    fake.undeclare()


def _delivers(hub: str, keys: Path, session) -> list[str]:
    """What a certified game receives on agent/action when ``session`` puts there."""
    game = _client(hub, keys, "game")
    inbox = _Inbox()
    sub = game.declare_subscriber(PREFIX + "agent/action", inbox)
    time.sleep(SETTLE)
    try:
        session.put(PREFIX + "agent/action", b"intruder")
        time.sleep(SETTLE)
        return inbox.seen()
    finally:
        sub.undeclare()
        game.close()


@pytest.mark.parametrize("kind", ["no certificate", "another CA's agent", "plain tcp"])
def test_an_uncertified_client_delivers_nothing(kind, hub, keys, other_ca):
    if kind == "no certificate":
        open_ = lambda: _client(hub, keys, None)  # noqa: E731
    elif kind == "another CA's agent":
        open_ = lambda: _client(hub, other_ca, "agent")  # noqa: E731
    else:
        open_ = lambda: zenoh.open(_config("client", [hub.replace("tls/", "tcp/")], listen=False))  # noqa: E731
    try:
        intruder = open_()
    except zenoh.ZError:
        return  # refused at the handshake: nothing can be delivered
    try:
        assert _delivers(hub, keys, intruder) == []
    finally:
        intruder.close()


def test_an_uncertified_peer_delivers_nothing(hub, keys, other_ca):
    # a peer (not a client) opens its session even when no link comes up
    from app.live import security

    c = _config("peer", [hub], listen=False)
    c.insert_json5("listen/endpoints", "[]")
    security.apply_tls(c, other_ca, "agent")
    intruder = zenoh.open(c)
    try:
        assert _delivers(hub, keys, intruder) == []
    finally:
        intruder.close()


def test_the_hub_config_parses_for_any_session_id():
    from app.live import security

    for session in ("a", "lab-1.run_2", "x" * 64):
        c = zenoh.Config()
        security.apply_access_control(c, session)
        acl = json.loads(c.get_json("access_control"))
        assert acl["default_permission"] == "deny"
        assert all(
            k.startswith(f"empathic/{session}/") for r in acl["rules"] for k in r["key_exprs"]
        )


# --- a whole session over mutual TLS, with intruders -----------------------------------------

ROOT = Path(__file__).resolve().parents[1]
STEPS = 12
PREFIX_RUN = "empathic/mtls/"


def _start(args: list[str], log: Path):
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "SDL_VIDEODRIVER": "dummy"}
    cmd = [sys.executable, "-m", "app.cli", "node", *map(str, args)]
    with open(log, "w") as f:
        return subprocess.Popen(
            cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True
        )


def _forge(captured: dict[str, list[bytes]]) -> list[tuple[str, bytes]]:
    """Well-formed messages that would change the session if delivered: the clean run's
    actions with another action, its last beliefs early, its steps again (out of order)."""
    out = []
    for payload in captured.get("agent/action", []):
        d = json.loads(payload)
        d["action"] = (d["action"] + 1) % 3
        out.append(("agent/action", json.dumps(d).encode()))
    out += [("agent/belief", p) for p in reversed(captured.get("agent/belief", []))]
    out += [("game/step", p) for p in reversed(captured.get("game/step", []))]
    return out


class _Rogue(threading.Thread):
    """Publishes ``forgeries`` over and over from ``sessions`` until stopped."""

    def __init__(self, sessions, forgeries) -> None:
        super().__init__(daemon=True)
        self.sessions, self.forgeries = sessions, forgeries
        self.stop, self.sent = threading.Event(), 0

    def run(self) -> None:
        while not self.stop.is_set():
            for key, payload in self.forgeries:
                for s in self.sessions:
                    s.put(PREFIX_RUN + key, payload)
                    self.sent += 1
            self.stop.wait(0.02)


def _session(
    tmp: Path, keys: Path, hub: str, name: str, rogue_sessions=(), forgeries=(), captured=None
):
    """One lockstep session of the real nodes, every one a client of ``hub`` with --tls."""
    from app.live.recorder import reproducible_record

    common = ["--session", "mtls", "--time-scale", "20", "--seed", "3"]
    bus = ["--mode", "client", "--connect", hub, "--tls", keys]
    out = tmp / name
    cmds = {
        "recorder": ["recorder", *common, *bus, "--out", out],
        "agent": ["agent", *common, *bus],
        "reaction": ["reaction", *common, *bus],
        "game": ["game", *common, *bus, "--headless", "--lockstep", "--steps", STEPS,
                 "--wait-for", "agent,reaction"],
    }  # fmt: skip
    capture, inbox = None, {}
    if captured is not None:  # a certified recorder of our own keeps the clean run's messages
        capture = _client(hub, keys, "recorder")

        def keep(sample):
            key = str(sample.key_expr)[len(PREFIX_RUN) :]
            inbox.setdefault(key, []).append(bytes(sample.payload))

        capture_sub = capture.declare_subscriber(PREFIX_RUN + "**", keep)
    rogue = _Rogue(rogue_sessions, list(forgeries))
    procs = {}
    try:
        for node, args in cmds.items():
            if node == "agent":
                wait_until(lambda: "up" in _text(out / "events.log"), 60, "the recorder")
            procs[node] = _start(args, tmp / f"{name}-{node}.log")
            if node == "agent" and rogue_sessions:
                rogue.start()
        for node in ("game", "recorder", "agent", "reaction"):
            assert procs[node].wait(timeout=90) == 0, _text(tmp / f"{name}-{node}.log")
    finally:
        rogue.stop.set()
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
        if capture is not None:
            capture_sub.undeclare()
            capture.close()
    if captured is not None:
        captured.update(inbox)
    return reproducible_record(out), _text(out / "events.log"), rogue.sent


def _text(path: Path) -> str:
    return path.read_text() if path.exists() else ""


@contextlib.contextmanager
def _hub(tmp: Path, keys: Path, session: str):
    """The session's hub on a free tls/127.0.0.1 port: ``empathic node hub`` (or, where it is
    not installed, a router in this process with the same TLS and access control)."""
    from app.live import security
    from app.live.bus import free_loopback_port

    endpoint = f"tls/127.0.0.1:{free_loopback_port()}"
    if importlib.util.find_spec("app.live.hub_node") is None:
        c = _config("router", [endpoint], listen=True)
        security.apply_tls(c, keys, "hub")
        security.apply_access_control(c, session)
        router = zenoh.open(c)
        try:
            yield endpoint
        finally:
            router.close()
        return
    log = tmp / "hub.log"
    proc = _start(["hub", "--session", session, "--listen", endpoint, "--tls", keys], log)
    try:
        wait_until(lambda: "hub: session" in _text(log) or proc.poll() is not None, 60, "the hub")
        assert proc.poll() is None, _text(log)
        yield endpoint
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


@pytest.mark.timeout(300)
def test_intruders_change_nothing_in_a_session_over_mutual_tls(tmp_path, keys, other_ca):
    """A lockstep session of the real nodes through the hub with mutual TLS and access control,
    once clean and once with an uncertified peer and a certified reaction-node rogue sending
    forged actions, beliefs and steps: the recorded sessions are identical."""
    from app.live import security

    rogues = []
    with _hub(tmp_path, keys, "mtls") as hub_endpoint:
        try:
            captured: dict[str, list[bytes]] = {}
            clean, _, _ = _session(tmp_path, keys, hub_endpoint, "clean", captured=captured)
            header, *rows = clean["steps.csv"]
            assert len(rows) == STEPS + 1, rows  # steps 0..N
            # nothing of the agent's was lost on the way through the hub (a rule too narrow
            # for the recorder's empathic/<session>/** subscription once cost most beliefs)
            entropy = header.index("entropy")
            assert all(r[entropy] != "" for r in rows), rows
            assert len(clean["belief.csv"]) > STEPS and clean["predictions"]
            assert {"agent/action", "agent/belief", "game/step"} <= set(captured)
            peer = _config("peer", [hub_endpoint], listen=False)
            peer.insert_json5("listen/endpoints", "[]")
            security.apply_tls(peer, other_ca, "agent")  # a valid-looking agent of another CA
            rogues = [zenoh.open(peer), _client(hub_endpoint, keys, "reaction")]
            attacked, attacked_log, sent = _session(
                tmp_path, keys, hub_endpoint, "attacked", rogues, _forge(captured)
            )
        finally:
            for r in rogues:
                r.close()
    assert sent > 100, "the rogues sent too little to test anything"
    for what in clean:
        assert attacked[what] == clean[what], f"{what} differs with intruders"
    # nothing forged reached the recorder, not even as a payload it dropped
    assert "session drops by topic and reason: none" in attacked_log, attacked_log


# --- the nodes' --tls and --zenoh-config ------------------------------------------------------


def _bus(*argv: str, node: str = "agent"):
    from app.live.bus import bus_config_from_args
    from app.live.nodes import node_parser

    return bus_config_from_args(node_parser(node).parse_args(["--session", "s1", *argv]))


def test_tls_makes_every_endpoint_tls_and_refuses_tcp(keys):
    from app.errors import CommandError

    bus = _bus("--tls", str(keys), "--connect", "tls/127.0.0.1:7447")
    assert bus.mode == "client" and bus.role == "agent"
    tls = json.loads(bus.to_zenoh().get_json("transport/link/tls"))
    assert tls["connect_certificate"].endswith("agent.pem") and tls["enable_mtls"] is True
    assert "--tls" in bus.to_args()
    for argv in (
        ["--connect", "tcp/127.0.0.1:7447"],
        ["--listen", "tcp/127.0.0.1:0", "--mode", "peer"],
    ):
        with pytest.raises(CommandError, match="with --tls every endpoint is tls/HOST:PORT"):
            _bus("--tls", str(keys), *argv)
    with pytest.raises(CommandError, match="nowhere: no such keys folder"):
        _bus("--tls", str(keys / "nowhere"), node="game")


def test_the_recorder_takes_its_own_certificate_and_only_the_hub_adds_access_control(keys):
    bus = _bus("--tls", str(keys), "--out", "x", "--connect", "tls/127.0.0.1:7447", node="recorder")
    assert json.loads(bus.to_zenoh().get_json("transport/link/tls"))["listen_certificate"].endswith(
        "recorder.pem"
    )
    assert json.loads(bus.to_zenoh().get_json("access_control"))["enabled"] is False


def test_a_zenoh_config_file_is_the_base_of_the_nodes_config(tmp_path):
    from app.errors import CommandError

    good = tmp_path / "z.json5"
    good.write_text("{ scouting: { multicast: { enabled: true } }, queries_default_timeout: 1234 }")
    config = _bus("--zenoh-config", str(good)).to_zenoh()
    assert config.get_json("queries_default_timeout") == "1234"
    assert config.get_json("scouting/multicast/enabled") == "false"  # our options win
    bad = tmp_path / "bad.json5"
    bad.write_text("{ no_such_entry: 1 }")
    for path in (bad, tmp_path / "none.json5", tmp_path):
        with pytest.raises(CommandError, match="zenoh config"):
            _bus("--zenoh-config", str(path))
