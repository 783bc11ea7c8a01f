"""The reaction node on a real zenoh loopback session, against a tiny fake game written here:
it serves the game clock (with a known offset to the node's camera clock) and publishes steps;
the node must measure the offset, react to the rewards it is shown and never crash on
garbage."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from app.argtypes import Parser
from app.cli import main as cli_main
from app.live import reaction_node
from app.live.bus import BusConfig, free_loopback_port, open_session
from app.live.nodes import node_parser
from app.live.protocol import Clock, Decoder, End, Keys, Screen, Step, Sync, encode
from reaction.schema import AU_R_COLUMNS
from reaction.simulator import ReactionModel, draw_participant

ROOT = Path(__file__).resolve().parents[1]
AU04 = AU_R_COLUMNS.index("AU04_r")
SCALE = 20.0
PERIOD = 0.75  # game seconds per step
GAME_ORIGIN = 1000.0  # the fake game's clock reads this at its start: the offset is not ~0


class FakeGame:
    """Serves ``game/clock`` and publishes steps; collects what the node publishes."""

    def __init__(self, session_id: str, time_scale: float = SCALE, lockstep: bool = False) -> None:
        self.keys = Keys(session_id)
        self.lockstep = lockstep
        self.port = free_loopback_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.scale = time_scale
        self.session = open_session(BusConfig(listen=(self.endpoint,)))
        self.start = time.monotonic()
        self.decoder = Decoder(session_id)
        self.lock = threading.Lock()
        self.offsets: list[Any] = []
        self.frames: list[Any] = []
        self.syncs: list[Sync] = []
        self.steps: list[Step] = []
        self.rewards: dict[int, float] = {}  # what each step paid (the participant's side)
        self.earnings = 0.0
        self.synced = threading.Condition(self.lock)
        self.declared = [
            self.session.declare_queryable(self.keys.clock, self._on_query),
            self.session.declare_subscriber(self.keys.offset, self._collect("offset")),
            self.session.declare_subscriber(self.keys.frames, self._collect("frames")),
            self.session.declare_subscriber(self.keys.sync, self._collect("sync")),
        ]
        # BLOCK, as the game's own publishers: zenoh's default (DROP) loses messages under a
        # flood, and the garbage test floods
        block = zenoh.CongestionControl.BLOCK
        self.step_pub = self.session.declare_publisher(self.keys.step, congestion_control=block)
        self.screen_pub = self.session.declare_publisher(self.keys.screen, congestion_control=block)
        self.end_pub = self.session.declare_publisher(self.keys.end, congestion_control=block)

    def now(self) -> float:
        return GAME_ORIGIN + (time.monotonic() - self.start) * self.scale

    def _on_query(self, query: Any) -> None:
        query.reply(self.keys.clock, encode(Clock(game_t=self.now()), self.keys.session))

    def _collect(self, kind: str):
        def on(sample: Any) -> None:
            msg = self.decoder.decode(kind, sample.payload.to_bytes())
            with self.lock:
                if kind == "offset" and msg is not None:
                    self.offsets.append(msg)
                elif kind == "frames" and msg is not None:
                    self.frames.extend(msg)
                elif kind == "sync" and msg is not None:
                    self.syncs.append(msg)
                    self.synced.notify_all()

        return on

    def wait_for_node(self, timeout: float = 30.0) -> None:
        give_up = time.monotonic() + timeout
        while time.monotonic() < give_up:
            alive = [
                r for r in self.session.liveliness().get(self.keys.alive("reaction"), timeout=1)
                if r.ok is not None
            ]  # fmt: skip
            if alive and self.step_pub.matching_status.matching:
                return
            time.sleep(0.05)
        raise AssertionError("the reaction node did not come up")

    def sleep_until(self, game_t: float) -> None:
        while (left := (game_t - self.now()) / self.scale) > 0:
            time.sleep(min(left, 0.01))

    def step(
        self,
        k: int,
        reward: float,
        *,
        game_t: float | None = None,
        obj: str | None = None,
        car=(3, 3),
        heading: int = 0,
        objects=((1, 1, "passenger"),),
    ) -> Step:
        """Step ``k``: what the participant sees of it (its reward), then the step itself."""
        if obj is None:
            obj = {6.0: "passenger", -1.0: "road_block", -5.0: "parked_car"}.get(reward)
        game_t = self.now() if game_t is None else game_t
        self.earnings += reward
        self.rewards[k] = reward
        self.screen_pub.put(encode(Screen(k, game_t, reward, self.earnings), self.keys.session))
        s = Step(
            step=k, game_t=game_t, wall=time.time(), action=0, object=obj, fallback=False,
            car=car, heading=heading, objects=objects, last=False, lockstep=self.lockstep,
        )  # fmt: skip
        self.step_pub.put(encode(s, self.keys.session))
        self.steps.append(s)
        return s

    def wait_sync(self, k: int, timeout: float = 30.0) -> Sync:
        with self.synced:
            assert self.synced.wait_for(lambda: any(x.step >= k for x in self.syncs), timeout)
            return self.syncs[-1]

    def end(self, steps: int, game_t: float | None = None) -> None:
        game_t = self.now() if game_t is None else game_t
        end = End(steps=steps, game_t=game_t, reason="done")
        self.end_pub.put(encode(end, self.keys.session))

    def close(self) -> None:
        for d in (*self.declared, self.step_pub, self.screen_pub, self.end_pub):
            with contextlib.suppress(Exception):
                d.undeclare()
        self.session.close()


@pytest.fixture
def game():
    g = FakeGame(f"test-{uuid.uuid4().hex[:8]}")
    try:
        yield g
    finally:
        g.close()


def _expressive_participant() -> int:
    """A participant seed who reacts to nearly everything (a strong signal, few events)."""
    model = ReactionModel()
    return next(
        s for s in range(1000)
        if (p := draw_participant(model, s)).expressiveness > 0.9 and not p.barely_reacts
        and p.gestures_negative["eyebrow_frown"] > 0.8
        and p.gestures_positive["eyebrow_frown"] < 0.05
    )  # fmt: skip


class NodeThread:
    """``reaction_node.run`` in a thread, with the source it opened captured."""

    def __init__(self, argv: list[str], monkeypatch) -> None:
        self.args = node_parser("reaction", Parser).parse_args(argv)
        self.stop = threading.Event()
        self.sources: list[Any] = []
        self.stimuli: list[Any] = []
        self.result: dict[str, Any] = {}
        real_open = reaction_node.open_source

        def capture(*a, **kw):
            src = real_open(*a, **kw)
            on_stimulus = src.on_stimulus

            def record(stimulus):
                self.stimuli.append(stimulus)
                on_stimulus(stimulus)

            src.on_stimulus = record
            self.sources.append(src)
            return src

        monkeypatch.setattr(reaction_node, "open_source", capture)
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            self.result["rc"] = reaction_node.run(self.args, stop=self.stop)
        except BaseException as e:
            self.result["error"] = e

    def __enter__(self) -> NodeThread:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(timeout=30)
        assert not self.thread.is_alive(), "the node did not stop"

    def true_offset(self, game: FakeGame) -> float:
        clock = self.sources[0].clock  # camera: origin + (m - start) * scale
        return clock.origin - GAME_ORIGIN + (game.start - clock.start) * game.scale


def _run_session(game: FakeGame, steps: int, reward_of) -> None:
    for k in range(1, steps + 1):
        game.sleep_until(GAME_ORIGIN + k * PERIOD)
        game.step(k, reward_of(k))
    game.sleep_until(GAME_ORIGIN + (steps + 4) * PERIOD)  # the last reactions' frames
    game.end(steps)


def test_node_measures_the_offset_and_its_frames_react_to_the_rewards(game, monkeypatch, capfd):
    seed = _expressive_participant()
    argv = [
        "--session", game.keys.session, "--connect", game.endpoint, "--time-scale", str(SCALE),
        "--seed", "5", "--participant-seed", str(seed), "--remeasure", "0.3",
    ]  # fmt: skip
    rewards = {0: 6.0, 4: -5.0}  # every fourth step a reward, alternating +6 / -5
    with NodeThread(argv, monkeypatch) as node:
        game.wait_for_node()
        _run_session(game, 160, lambda k: rewards.get(k % 8, 0.0))
        node.thread.join(timeout=30)
        assert node.result == {"rc": 0}, node.result  # End: exit 0
    truth = node.true_offset(game)
    err = capfd.readouterr().err
    assert "reaction: " in err and "dropped payloads none" in err

    # the offset: measured (it is far from 0), repeated, within a few ms of real time
    assert abs(truth) > 5
    assert len(game.offsets) >= 3
    errors = np.array([abs(o.offset - truth) for o in game.offsets]) / SCALE  # real seconds
    assert np.median(errors) < 0.005, errors
    assert all(e <= o.rtt / SCALE / 2 + 0.002 for e, o in zip(errors, game.offsets, strict=True))

    # every reward step reached the source on the camera clock, with the reward its screen
    # showed (the steps themselves carry none); there is no near miss on this map
    reward_steps = [s for s in game.steps if game.rewards[s.step] != 0]
    assert [s.game_t for s in node.stimuli] == [s.game_t for s in reward_steps]
    assert [s.reward for s in node.stimuli] == [game.rewards[s.step] for s in reward_steps]
    assert all(s.kind == "event" for s in node.stimuli)
    for stim in node.stimuli:
        assert abs(stim.camera_t - (stim.game_t + truth)) / SCALE < 0.01

    # frames: one continuous 30 fps stream on the camera clock, up to the end
    with game.lock:
        frames = list(game.frames)
    ts = np.array([f.timestamp for f in frames])
    assert np.allclose(np.diff(ts), 1 / 30, atol=1e-5)
    assert ts[-1] >= reward_steps[-1].game_t + truth + 2.5

    # ... whose reactions follow the stimuli: frowns after -5, not after +6
    au4 = np.array([f.au_r[AU04] for f in frames])
    ok = np.array([f.success for f in frames])

    def after(reward: float) -> np.ndarray:  # mean AU04 in the 2.5 s after each event
        vals = []
        for s in reward_steps:
            if game.rewards[s.step] == reward:
                t = s.game_t + truth
                sel = (ts >= t) & (ts < t + 2.5) & ok
                vals.append(au4[sel].mean())
        return np.array(vals)

    neg, pos = after(-5.0), after(6.0)
    assert len(neg) == len(pos) == 20 and neg.mean() > pos.mean() + 0.2, (neg, pos)
    # and frame by frame: each frown the participant drew shows in the published frames
    person = node.sources[0].person.params
    checked = 0
    for r in node.sources[0].live.reactions:
        if r.cause != "event":
            continue
        stim = node.stimuli[r.event]
        assert -2.8 - 1e-9 <= r.onset - stim.camera_t <= 3.6 + 1e-9
        if "eyebrow_frown" not in r.gestures:
            continue
        hold_end = r.onset + r.duration - max(0.3, 0.4 * r.duration)
        sel = (ts >= r.onset + 0.3) & (ts < hold_end) & ok
        if sel.sum() >= 3:
            assert au4[sel].mean() > person.au_rest[AU04] + 1.0, r
            checked += 1
    assert checked >= 5


GARBAGE = [
    b"",
    b"\xff\xfe\x00garbage",
    b"[1, 2, 3]",
    b'{"v": 1, "kind": "step"}',
    b'{"v": 2, "kind": "end"}',
    b'{"v": 2, "kind": "step", "step": 3, "game_t": NaN}',
    json.dumps({"v": 2, "kind": "step", "step": "x"}).encode(),
    b"{" * 5000,
    b"x" * 200_000,
    b"EMPF\x01\x00\x01\x00",
]


def test_garbage_on_the_step_and_end_keys_never_crashes_the_node(game, monkeypatch, capfd):
    argv = ["--session", game.keys.session, "--connect", game.endpoint, "--time-scale",
            str(SCALE)]  # fmt: skip
    with NodeThread(argv, monkeypatch) as node:
        game.wait_for_node()
        for k in range(1, 21):
            game.sleep_until(GAME_ORIGIN + k * PERIOD)
            for junk in GARBAGE:
                game.step_pub.put(junk)
                game.screen_pub.put(junk)
                game.end_pub.put(junk)
            if k == 10:  # well-formed, but not a reward the participant knows
                game.step(10, 2.5, obj="passenger", car=(0, 0), objects=())
            else:
                game.step(k, 6.0 if k % 4 == 0 else 0.0)
        with game.lock:
            during = len(game.frames)
        assert node.thread.is_alive() and during > 0  # still there, still publishing
        game.sleep_until(GAME_ORIGIN + 22 * PERIOD)
        game.end(20)
        node.thread.join(timeout=30)
        assert node.result == {"rc": 0}, node.result
    assert len(node.stimuli) == 1 + 5  # the five +6 taken, and the 2.5 one offered, refused
    assert len(game.frames) > during
    summary = [line for line in capfd.readouterr().err.splitlines() if "frames in" in line]
    assert len(summary) == 1
    assert "step: " in summary[0] and "end: " in summary[0] and "screen: " in summary[0]
    assert "stimulus refused" in summary[0]


def test_sigterm_stops_the_node_process_cleanly(game, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [
        sys.executable, "-m", "app.cli", "node", "reaction", "--session", game.keys.session,
        "--connect", game.endpoint, "--time-scale", str(SCALE), "--remeasure", "0.3",
    ]  # fmt: skip
    err_path = tmp_path / "stderr.txt"
    with open(err_path, "wb") as err:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=err, start_new_session=True)
    try:
        game.wait_for_node()
        give_up, k = time.monotonic() + 30, 0
        while time.monotonic() < give_up and not (game.offsets and game.frames):
            game.step(k, 0.0)  # a real-time game: the first step starts the node's work
            k += 1
            time.sleep(0.05)
        assert game.offsets and game.frames
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    text = err_path.read_text()
    assert "frames in" in text and "Traceback" not in text


@pytest.mark.parametrize(
    ("source", "message"),
    [
        ("external", "--source external: frames come from another program"),
        ("replay:{tmp}/missing.csv", "{tmp}/missing.csv: no such file"),
        ("camera:0", "camera 0: no camera"),
        ("openface:{tmp}", "not an executable file"),
    ],
)
def test_a_source_that_cannot_run_is_an_error_before_the_session(tmp_path, capsys, source, message):
    argv = ["--session", "s1", "--source", source.format(tmp=tmp_path),
            "--connect", f"tcp/127.0.0.1:{free_loopback_port()}"]  # fmt: skip
    t0 = time.monotonic()
    assert cli_main(["node", "reaction", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("empathic: error: ") and message.format(tmp=tmp_path) in err
    assert time.monotonic() - t0 < 5 and "frames in" not in err  # no bus, no session


def test_bad_options_are_usage_errors(capsys):
    for bad in (["--lag", "-1"], ["--fps", "0"], ["--batch", "0"], ["--session", "a/b"]):
        argv = ["--session", "s1", *bad]
        try:
            code = cli_main(["node", "reaction", *argv])
        except SystemExit as e:
            code = e.code
        assert code == 2, bad
    assert "Traceback" not in capsys.readouterr().err


def test_node_with_openface_publishes_its_frames_and_stops_it(tmp_path, monkeypatch):
    from test_sources import _fake_openface, _pid_gone, _webcam_recording

    rec = _webcam_recording()
    exe = _fake_openface(tmp_path, rec)
    g = FakeGame(f"test-{uuid.uuid4().hex[:8]}", time_scale=1.0)  # a webcam: real time
    try:
        argv = [
            "--session", g.keys.session, "--connect", g.endpoint, "--source", f"openface:{exe}",
            "--openface-out", str(tmp_path / "out"), "--lag", "0", "--remeasure", "0.3",
        ]  # fmt: skip
        with NodeThread(argv, monkeypatch) as node:
            g.wait_for_node()
            give_up = time.monotonic() + 30
            while time.monotonic() < give_up:
                with g.lock:
                    if len(g.frames) == len(rec) and g.offsets:
                        break
                time.sleep(0.05)
            with g.lock:
                frames, offsets = list(g.frames), list(g.offsets)
            assert [f.timestamp for f in frames] == list(rec.timestamp)
            assert offsets  # measured on OpenFace's clock, read from its frames
            # OpenFace's clock starts at 0 when it starts, after the game's (at GAME_ORIGIN)
            assert -GAME_ORIGIN - 30 < offsets[-1].offset < -GAME_ORIGIN
            pid = node.sources[0].proc.pid
        assert node.result == {"rc": 0}, node.result  # stopped as by SIGTERM
        assert _pid_gone(pid)  # and OpenFace with it
    finally:
        g.close()


# --- lockstep: the live participant is the offline one -------------------------------------


def _dataset_episode(root: Path, pid: str, name: str):
    """A simulated dataset episode: its participant's seed, its index among theirs (the seed
    ``watch`` was given), its timeline and frames, and the behaviour episode it shows
    (re-rolled from the pool seed its timeline records), with the states the game had."""
    from reaction.dataset import Dataset
    from robotaxi.agents import MixedAgent
    from robotaxi.env import RobotaxiEnv
    from robotaxi.episode import rollout
    from robotaxi.level import load_level

    ds = Dataset.open(root)
    ref = next(e for e in ds.episodes() if e.participant == pid and e.name == name)
    person = json.loads((root / pid / "participant.json").read_text())
    timeline = ref.timeline()
    level = load_level(timeline.info["level"])
    episode = rollout(RobotaxiEnv(level), MixedAgent(level), seed=timeline.info["pool_seed"])
    assert [r.reward for r in episode.steps] == [s.reward for s in timeline.steps]
    index = person["episodes"].index(name)
    return person["reaction_params"]["seed"], index, timeline, ref.frames(), episode


def _wire_step(state) -> dict:
    """What a game's Step message says of a robotaxi state (as app.live.game_loop does)."""
    from app.live.game_loop import HEADING_CODES, OBJECT_CODES

    x, y = state.head
    objects = tuple(sorted((cy, cx, OBJECT_CODES[t]) for (cx, cy), t in state.objects.items()))
    return {"car": (y, x), "heading": HEADING_CODES[state.heading], "objects": objects}


def test_in_lockstep_the_node_films_the_datasets_episode_frame_for_frame(tiny_dataset, monkeypatch):
    """The reaction node, shown a stage-1 dataset episode step by step (its timing: 0.79 s,
    1.17 s after a pickup, jittered; its near misses seen in the states), gives exactly the
    frames the offline simulator wrote for that participant, episode and seed: the reactions
    to events and near misses, those that start before their event, the idle expressions
    and the noise - whatever the speed, since each step is answered before the next."""
    pseed, index, timeline, recorded, episode = _dataset_episode(tiny_dataset, "P02", "episode_2")
    game = FakeGame(f"test-{uuid.uuid4().hex[:8]}", time_scale=1000.0, lockstep=True)
    try:
        argv = [
            "--session", game.keys.session, "--connect", game.endpoint, "--time-scale", "1000",
            "--seed", str(index), "--participant-seed", str(pseed),
            "--camera-offset", repr(timeline.clock_offset), "--end-tail", "4",
        ]  # fmt: skip
        with NodeThread(argv, monkeypatch) as node:
            game.wait_for_node()
            for k, state in enumerate(episode.states):
                t = timeline.start if k == 0 else timeline.steps[k - 1].t
                reward = 0.0 if k == 0 else timeline.steps[k - 1].reward
                obj = None if k == 0 else timeline.steps[k - 1].object
                game.step(k, reward, game_t=t, obj=obj, **_wire_step(state))
                sync = game.wait_sync(k)  # the game waits for its answer: lockstep
                assert sync.step == k
            game.end(len(timeline.steps), game_t=timeline.end)
            node.thread.join(timeout=60)
            assert node.result == {"rc": 0}, node.result
        source = node.sources[0]
    finally:
        game.close()
    assert source.clipped == 0  # no reaction began before the frames already sent
    kinds = [s.kind for s in node.stimuli]
    assert kinds.count("event") == len(timeline.events()) and "near_miss" in kinds
    assert kinds.count("near_miss") == len(timeline.near_misses)
    with game.lock:
        frames, syncs, offsets = list(game.frames), list(game.syncs), list(game.offsets)
    assert syncs[-1].final and syncs[-1].frames == len(frames)
    assert offsets[0].offset == timeline.clock_offset and offsets[0].rtt == 0.0
    assert offsets[0].lag == 2.8  # a reaction may start this long before its event
    # the same frames as the dataset's (as its CSV holds them: float32 on the wire)
    n = len(recorded)
    assert abs(len(frames) - n) <= 1
    live = FrameStreamOf(frames[: min(n, len(frames))])
    rec = recorded.slice(0, len(live.timestamp))
    np.testing.assert_allclose(live.timestamp, rec.timestamp, rtol=0, atol=5e-7)
    np.testing.assert_array_equal(live.success, rec.success)
    ok = rec.success
    for name in ("pose", "au_r", "au_c"):
        got, want = getattr(live, name)[ok], getattr(rec, name)[ok]
        np.testing.assert_allclose(got, want, rtol=2e-7, atol=1e-7, err_msg=name)
    assert ok.mean() > 0.8 and (~ok).any()


class FrameStreamOf:
    """Arrays of decoded frames, as the dataset's FrameStream holds them."""

    def __init__(self, frames: list) -> None:
        self.timestamp = np.array([f.timestamp for f in frames])
        self.success = np.array([f.success for f in frames])
        for name in ("pose", "au_r", "au_c"):
            setattr(self, name, np.array([getattr(f, name) for f in frames]))
