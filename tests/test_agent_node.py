"""The agent node on a real zenoh loopback session, with a fake game and a fake frame source
in the test: it answers every Step, publishes predictions and beliefs, counts garbage on every
topic without crashing, logs the reaction node's gaps, and exits on End or SIGTERM."""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from app.errors import CommandError
from app.live import agent_node
from app.live.bus import BusConfig, Publishers, add_bus_options, free_loopback_port, open_session
from app.live.game_loop import GameLoop
from app.live.learner import OnlineLearner
from app.live.prior import read_prior
from app.live.protocol import (
    Action,
    BeliefState,
    Decoder,
    Keys,
    Offset,
    Prediction,
    Sync,
    encode,
    encode_frames,
)
from belief import HYPOTHESES, SECOND_BEST, prior_probs
from reaction.jsonfile import JSONFileError
from reaction.schema import Frame
from robotaxi.level import load_level

LEVEL = "8x8-blank"
PERIOD = 0.75
OFFSET = 1.5  # camera clock - game clock
FPS = 30.0
TIMEOUT = 30.0  # generous: a loaded 2-core machine


def parse(session: str, port: int, *extra: str) -> argparse.Namespace:
    """The agent's options as the CLI gives them (common options + the node's own)."""
    p = argparse.ArgumentParser()
    p.add_argument("--session", required=True)
    add_bus_options(p)
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    agent_node.add_arguments(p)
    return p.parse_args(
        ["--session", session, "--connect", f"tcp/127.0.0.1:{port}", "--time-scale", "20", *extra]
    )


def face_frames(t0: float, t1: float, rng: np.random.Generator) -> list[Frame]:
    """Tracked frames at 30 fps for camera times [t0, t1): small random head motion and AUs."""
    start = int(np.ceil(round(t0 * FPS, 6)))
    out = []
    for i in range(start, int(np.ceil(round(t1 * FPS, 6)))):
        pose = np.r_[0.0, 0.0, 500.0, rng.normal(0, 0.02, 3)]
        out.append(Frame(i / FPS, True, pose, rng.uniform(0, 2, 17), rng.integers(0, 2, 18) * 1.0,
                         confidence=0.95))  # fmt: skip
    return out


SOURCE = 0  # the fake frame source's run id (the default of the Sync and Offset built here)


class World:
    """The fake game and frame source: one zenoh session the agent connects to."""

    def __init__(self, session: str) -> None:
        self.keys = Keys(session)
        self.port = free_loopback_port()
        self.session = open_session(BusConfig(listen=(f"tcp/127.0.0.1:{self.port}",)))
        self.pubs = Publishers(self.session)
        self.decoder = Decoder(session)
        self.actions: dict[int, Action] = {}
        self.predictions: list[Prediction] = []
        self.beliefs: list[BeliefState] = []
        self.errors: list[BaseException] = []
        self.cond = threading.Condition()
        self.subs = [
            self.session.declare_subscriber(getattr(self.keys, kind), self._collect(kind))
            for kind in ("action", "prediction", "belief")
        ]
        self.reaction_token = None

    def _collect(self, kind: str):
        def callback(sample) -> None:
            try:  # zenoh swallows callback exceptions: keep them for the test
                msg = self.decoder.decode(kind, sample.payload.to_bytes())
                with self.cond:
                    if kind == "action":
                        self.actions[msg.step] = msg
                    elif kind == "prediction":
                        self.predictions.append(msg)
                    else:
                        self.beliefs.append(msg)
                    self.cond.notify_all()
            except BaseException as e:
                self.errors.append(e)

        return callback

    def wait_agent(self) -> None:
        """Until the agent's token is up (its subscriptions are declared before it) and our
        publishers reach it."""
        deadline = time.monotonic() + TIMEOUT
        while time.monotonic() < deadline:
            if list(self.session.liveliness().get(self.keys.alive("agent"), timeout=1.0)):
                break
            time.sleep(0.05)
        else:
            raise AssertionError("the agent never came up")
        for kind in agent_node.SUBSCRIBED:
            pub = self.pubs.publisher(getattr(self.keys, kind), express=kind == "step")
            while not pub.matching_status.matching:
                assert time.monotonic() < deadline, f"nobody subscribes to {kind}"
                time.sleep(0.02)

    def put(self, kind: str, payload: bytes) -> None:
        self.pubs.put(getattr(self.keys, kind), payload, express=kind == "step")

    def send(self, kind: str, msg) -> None:
        self.put(kind, encode(msg, self.keys.session))

    def send_frames(self, frames, source: int = SOURCE) -> None:
        self.put("frames", encode_frames(frames, self.keys.session, source))

    def wait_action(self, step: int) -> Action:
        with self.cond:
            assert self.cond.wait_for(lambda: step in self.actions, TIMEOUT), f"no action {step}"
            return self.actions[step]

    def wait_for(self, what, timeout: float = TIMEOUT) -> bool:
        """Wait until ``what()`` holds for what was received (delivery runs behind)."""
        with self.cond:
            return self.cond.wait_for(what, timeout)

    def reaction_up(self) -> None:
        self.reaction_token = self.session.liveliness().declare_token(self.keys.alive("reaction"))

    def reaction_down(self) -> None:
        self.reaction_token.undeclare()
        self.reaction_token = None

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.pubs.close()
        self.session.close()


GARBAGE: dict[str, list[bytes]] = {
    kind: [
        b"",
        b"\xff\xfe\x00 not json",
        b"[1, 2, 3]",
        json.dumps({"v": 1, "kind": kind}).encode(),  # another version
        b'{"v": 2, "kind": "%s", "t": NaN}' % kind.encode(),
        json.dumps({"v": 2, "kind": "clock", "game_t": 1.0}).encode(),  # the wrong kind
    ]
    for kind in ("step", "offset", "sync", "end")
}
GARBAGE["frames"] = [b"", b"EMPF\x02\x00\x05\x00short", b"XXXX" + bytes(200), b"\x00" * 7]


def play(world: World, steps: int, seed: int = 2, garbage_every: int = 0, gap=(), lockstep=False):
    """An episode played turn by turn: publish Step(k-1), wait for Action(k), then the frames
    of step k's interval and step k. Frames are not sent during ``gap`` (steps), when the
    reaction node's token is also gone. ``lockstep``: the steps say so, and each is answered
    by a Sync after its frames. Returns (the events, as the game has them; garbage sent)."""
    level = load_level(LEVEL)
    loop = GameLoop(level, steps=steps, period=PERIOD, seed=seed, lockstep=lockstep)
    sent_frames = 0
    rng = np.random.default_rng(seed)
    sent_garbage = {k: 0 for k in GARBAGE}
    events = []
    world.send("offset", Offset(OFFSET, 0.001, 0.0))
    world.send("step", loop.start())
    if lockstep:
        world.send("sync", Sync(0, OFFSET, 0))
    for k in range(1, steps + 1):
        action = world.wait_action(k)
        assert loop.offer(action, arrived=loop.deadline(k)) == "accepted"
        if garbage_every and k % garbage_every == 0:
            for kind, payloads in GARBAGE.items():
                for g in payloads:
                    world.put(kind, g)
                    sent_garbage[kind] += 1
        if gap and k == gap[0]:
            world.reaction_down()
        if gap and k == gap[1]:
            world.reaction_up()
        if not (gap and gap[0] <= k < gap[1]):
            frames = face_frames(loop.due(k - 1) + OFFSET, loop.due(k) + OFFSET, rng)
            for i in range(0, len(frames), 7):  # a few frames a message
                world.send_frames(frames[i : i + 7])
            sent_frames += len(frames)
        out = loop.advance(loop.due(k))
        if out.event is not None:
            events.append(out.event)  # not sent: the agent reads its events off the steps
        world.send("step", out.step)
        if lockstep:
            world.send("sync", Sync(k, loop.due(k) + OFFSET, sent_frames))
    world.wait_action(steps + 1)  # the last step is answered too
    event, end = loop.finish(loop.due(steps) + PERIOD)
    if event is not None:
        events.append(event)
    tail = face_frames(loop.due(steps) + OFFSET, loop.due(steps) + OFFSET + 3.0, rng)
    for i in range(0, len(tail), 7):
        world.send_frames(tail[i : i + 7])
    world.send("end", end)
    if lockstep:
        world.send("sync", Sync(steps, loop.due(steps) + 3.0, sent_frames + len(tail), True))
    return events, sent_garbage


@pytest.fixture(scope="module")
def model():
    from reaction.mapping import load_model

    return load_model()


def start(target) -> tuple[threading.Thread, list]:
    result: list = []

    def body() -> None:
        try:
            result.append(target())
        except BaseException as e:
            result.append(e)

    thread = threading.Thread(target=body, daemon=True)
    thread.start()
    return thread, result


def test_run_answers_every_step_and_exits_on_end(capsys):
    session = f"agent-run-{os.getpid()}"
    world = World(session)
    thread = None
    try:
        args = parse(session, world.port, "--seed", "4")
        thread, result = start(lambda: agent_node.run(args))
        world.wait_agent()
        events, _ = play(world, steps=40)
        thread.join(TIMEOUT)
        assert not thread.is_alive() and result == [0], result
        assert sorted(world.actions) == list(range(1, 42))  # Step(k) -> Action(k + 1)
        assert all(a.action in (0, 1, 2) and 0 <= a.ranking < 6 for a in world.actions.values())
        assert world.wait_for(lambda: len(world.predictions) == len(events))
        assert world.wait_for(lambda: world.beliefs and world.beliefs[-1].step == 40)
        with world.cond:
            preds = list(world.predictions)
            beliefs = list(world.beliefs)
        assert sorted(p.step for p in preds) == sorted(e.step for e in events)
        usable = [p for p in preds if p.probs is not None]
        assert len(usable) >= len(events) - 1  # the last may lack frames after its step
        assert len(beliefs) >= 41 + 1  # one per step, more after updates, one final
        assert beliefs[-1].events == len(usable) and beliefs[-1].step == 40
        assert not world.errors and world.decoder.total_dropped() == 0
        err = capsys.readouterr().err
        assert "agent: 41 steps" in err and "dropped 0" in err and "p99" in err
    finally:
        world.close()
        if thread is not None:
            thread.join(5)


def test_garbage_on_every_topic_is_counted_and_a_reaction_gap_is_logged(model):
    session = f"agent-garbage-{os.getpid()}"
    world = World(session)
    log = io.StringIO()
    learner = OnlineLearner(model, LEVEL, None, seed=1)
    keys = Keys(session)
    bus = BusConfig(connect=(f"tcp/127.0.0.1:{world.port}",))
    node = agent_node.AgentNode(learner, keys, bus, time_scale=20, log=log)
    thread = None
    try:
        world.reaction_up()  # before the agent: it sees it through the history
        thread, result = start(node.run)
        world.wait_agent()
        sent = {k: 0 for k in GARBAGE}
        for kind, payloads in GARBAGE.items():
            for g in payloads:
                world.put(kind, g)
                sent[kind] += 1
        # a well-formed step that is not a state of the level: counted, not answered
        bad = GameLoop(load_level(LEVEL), steps=5, seed=0).start()
        bad = dataclasses.replace(bad, car=(0, 0))  # a wall
        world.send("step", bad)
        events, more = play(world, steps=30, garbage_every=5, gap=(10, 16))
        thread.join(TIMEOUT)
        assert not thread.is_alive() and result == [0], result
        assert sorted(world.actions) == list(range(1, 32))  # garbage, an End among them: no harm
        dropped = {kind: 0 for kind in GARBAGE}
        for (kind, _), n in node.decoder.dropped.items():
            dropped[kind] += n
        assert dropped == {k: sent[k] + more[k] + (k == "step") for k in GARBAGE}
        # the gap: logged when it starts and ends, the agent acted through it
        text = log.getvalue()
        assert "reaction node is gone at step" in text and "is back at step" in text
        assert len(node.gaps) == 1 and node.gaps[0][1] >= 3  # 6 steps, give or take delivery
        assert "does not fit" in text and "dropped" in text.splitlines()[-1]
        assert world.wait_for(lambda: len(world.predictions) == len(events))
        preds = {p.step: p for p in world.predictions}
        assert set(preds) == {e.step for e in events}
        for e in events:  # the gap's events had no frames: unusable, later ones scored
            if e.t > 10 * PERIOD + 0.1 and e.end < 15 * PERIOD - 0.1:
                assert preds[e.step].probs is None
        assert any(p.probs is not None for s, p in preds.items() if s > 18)
        assert not world.errors
    finally:
        node.stop()
        if thread is not None:
            thread.join(5)
        world.close()


def test_sigterm_ends_the_node_cleanly(tmp_path):
    """A real process: SIGTERM -> exit 0 with its summary line, within a few seconds."""
    session = f"agent-term-{os.getpid()}"
    world = World(session)
    root = Path(__file__).resolve().parents[1]
    code = (
        "import sys, argparse\n"
        "from app.live import agent_node\n"
        "from app.live.bus import add_bus_options\n"
        "p = argparse.ArgumentParser(); p.add_argument('--session'); add_bus_options(p)\n"
        "p.add_argument('--time-scale', type=float, default=1.0)\n"
        "p.add_argument('--seed', type=int, default=0); agent_node.add_arguments(p)\n"
        "sys.exit(agent_node.run(p.parse_args(sys.argv[1:])))\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, "--session", session,
         "--connect", f"tcp/127.0.0.1:{world.port}"],
        cwd=root, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        world.wait_agent()
        loop = GameLoop(load_level(LEVEL), steps=5, seed=0)
        world.send("step", loop.start())
        world.wait_action(1)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        assert "agent: 1 steps, 1 actions" in err
        with world.cond:  # one after Step(0), the final one on the way out
            assert world.cond.wait_for(lambda: len(world.beliefs) >= 2, TIMEOUT)
            assert world.beliefs[-1].step == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        world.close()


# --- options -------------------------------------------------------------------------------


def test_prior_option(tmp_path):
    np.testing.assert_allclose(read_prior("uniform"), np.full(6, 1 / 6))
    f = tmp_path / "prior.json"
    f.write_text(json.dumps({"kind": "second_best", "p": 0.9}))
    probs = read_prior(str(f))
    assert probs[HYPOTHESES.index(SECOND_BEST)] == pytest.approx(0.9)
    f.write_text(json.dumps([0.5, 0.1, 0.1, 0.1, 0.1, 0.1]))
    np.testing.assert_allclose(read_prior(str(f)), [0.5, 0.1, 0.1, 0.1, 0.1, 0.1])
    np.testing.assert_allclose(prior_probs("uniform"), read_prior("uniform"))
    bad = {
        "[0.5, 0.5]": "6 numbers",
        "[0.5, 0.1, 0.1, 0.1, 0.1, 0.2]": "sum to 1",
        "[1, 0, 0, 0, 0, true]": "6 numbers",
        '{"kind": "best"}': "needs a mass",
        '{"kind": "median", "p": 0.5}': "prior kind",
        '{"kind": "worst", "p": 1.5}': "[0, 1]",
        '{"kind": "worst", "p": 0.5, "q": 1}': "keys",
        '"uniform"': "expected a list",
    }
    for text, what in bad.items():
        f.write_text(text)
        with pytest.raises(CommandError, match=what) as e:
            read_prior(str(f))
        assert str(e.value).startswith(str(f))
    f.write_text("{not json")
    with pytest.raises(JSONFileError, match=str(f)):
        read_prior(str(f))
    with pytest.raises(JSONFileError, match="no such prior file"):
        read_prior(str(tmp_path / "missing.json"))


def test_errors_come_before_the_session_opens(tmp_path, monkeypatch):
    opened = []
    monkeypatch.setattr(agent_node, "open_session", lambda *a: opened.append(a))
    args = parse("agent-err", 1, "--prior", str(tmp_path / "missing.json"))
    with pytest.raises(JSONFileError):
        agent_node.run(args)
    args = parse("agent-err", 1, "--model", str(tmp_path / "missing.pt"))
    with pytest.raises(ValueError, match=r"missing\.pt"):
        agent_node.run(args)
    args = parse("agent-err", 1, "--level", "no-such-level")
    with pytest.raises(ValueError, match="no-such-level"):
        agent_node.run(args)
    assert opened == []
    p = argparse.ArgumentParser()
    agent_node.add_arguments(p)
    for bad in (["--policy", "greedy"], ["--anchors", "peak"], ["--end-grace", "-1"]):
        with pytest.raises(SystemExit):
            p.parse_args(bad)


# --- lockstep and what the agent may read --------------------------------------------------


@pytest.fixture
def lockstep_node(model):
    """An agent node in a thread on a fake World, the frame source's token up."""
    session = f"agent-lock-{os.getpid()}-{time.monotonic_ns()}"
    world = World(session)
    log = io.StringIO()
    learner = OnlineLearner(model, LEVEL, None, seed=1)
    bus = BusConfig(connect=(f"tcp/127.0.0.1:{world.port}",))
    node = agent_node.AgentNode(learner, Keys(session), bus, time_scale=20, log=log,
                                sync_timeout=2.0)  # fmt: skip
    world.reaction_up()
    thread, result = start(node.run)
    try:
        world.wait_agent()
        yield world, node, log, thread, result
    finally:
        node.stop()
        thread.join(5)
        world.close()


def test_a_lockstep_answer_waits_for_the_sync_and_its_frames(lockstep_node):
    world, node, _, _, _ = lockstep_node
    loop = GameLoop(load_level(LEVEL), steps=5, seed=0, lockstep=True)
    world.send("offset", Offset(OFFSET, 0.0, 0.0))
    world.send("step", loop.start())
    frames = face_frames(OFFSET - 1.0, OFFSET, np.random.default_rng(0))
    world.send_frames(frames[:10])
    world.send("sync", Sync(0, OFFSET, len(frames)))  # counts frames still to come
    assert not world.wait_for(lambda: 1 in world.actions, timeout=0.5)
    world.send_frames(frames[10:])
    assert world.wait_action(1).step == 1  # now every frame the sync counts is in
    assert node.unsynced == 0


def test_a_lockstep_episode_gets_one_belief_per_decision(lockstep_node):
    world, node, log, thread, result = lockstep_node
    events, _ = play(world, steps=25, lockstep=True)
    thread.join(TIMEOUT)
    assert not thread.is_alive() and result == [0], result
    assert sorted(world.actions) == list(range(1, 27)) and node.unsynced == 0
    assert world.wait_for(lambda: world.beliefs and world.beliefs[-1].step == 25)
    with world.cond:
        beliefs, preds = list(world.beliefs), list(world.predictions)
    # one per step answered and the final one: what each holds cannot depend on arrival times
    assert [b.step for b in beliefs] == [*range(26), 25]
    assert sorted(p.step for p in preds) == [e.step for e in events]
    assert all(p.late_steps == 0 for p in preds)
    assert "lockstep, 0 decisions without their sync" in log.getvalue()


def test_a_frame_source_that_sends_no_sync_is_waited_for_once(lockstep_node):
    world, node, log, _, _ = lockstep_node
    loop = GameLoop(load_level(LEVEL), steps=5, seed=0, lockstep=True)
    world.send("step", loop.start())
    began = time.monotonic()
    world.wait_action(1)
    assert time.monotonic() - began >= 2.0  # the timeout
    assert node.unsynced == 1 and "no frame source sent a sync" in log.getvalue()
    loop.offer(world.actions[1], 0.0)
    world.send("step", loop.advance(0.75).step)
    began = time.monotonic()
    world.wait_action(2)  # not waited for again
    assert time.monotonic() - began < 1.5


def test_the_agent_subscribes_to_nothing_of_the_participants_side(lockstep_node):
    world, *_ = lockstep_node
    assert "screen" not in agent_node.SUBSCRIBED and "event" not in agent_node.SUBSCRIBED
    # with the agent up and subscribed to its topics, nothing matches the screen's key
    pub = world.pubs.publisher(world.keys.screen)
    step = world.pubs.publisher(world.keys.step)
    deadline = time.monotonic() + 5.0
    while not step.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.02)
    assert step.matching_status.matching and not pub.matching_status.matching


def test_an_end_that_overtakes_the_last_step_waits_for_it(lockstep_node):
    """Two keys, either order: the end published after the last step may arrive first. The
    agent still answers that step, and the step's event ends at the end, not at the step
    before (which would change its windows)."""
    world, node, log, thread, result = lockstep_node
    loop = GameLoop(load_level(LEVEL), steps=3, seed=0, lockstep=True)
    world.send("offset", Offset(OFFSET, 0.0, 0.0))
    world.send("step", loop.start())
    world.send("sync", Sync(0, OFFSET, 0))
    for k in (1, 2):
        loop.offer(world.wait_action(k), 0.0)
        out = loop.advance(loop.due(k))
        world.send("step", dataclasses.replace(out.step, object="passenger"))
        world.send("sync", Sync(k, loop.due(k) + OFFSET, 0))
    loop.offer(world.wait_action(3), 0.0)
    last = dataclasses.replace(loop.advance(loop.due(3)).step, object="parked_car")
    _, end = loop.finish(loop.due(3) + PERIOD)
    world.send("end", end)  # first
    time.sleep(0.3)
    assert node.learner.counts["events"] == 1  # step 1's; the end is held, not taken
    world.send("step", last)
    world.send("sync", Sync(3, loop.due(3) + OFFSET, 0))
    world.send("sync", Sync(3, loop.due(3) + OFFSET + 3.0, 0, final=True))
    thread.join(TIMEOUT)
    # no frame was sent: the session ran to its end and taught nothing, which the node says
    assert result == [1] and "taught nothing: no frame arrived" in log.getvalue()
    assert world.wait_action(4).step == 4
    assert node.learner.counts["events"] == 3 and node.unsynced == 0
    with world.cond:
        preds = {p.step: p for p in world.predictions}
    assert sorted(preds) == [1, 2, 3] and preds[3].object == "parked_car"
