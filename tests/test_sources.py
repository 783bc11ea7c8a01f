"""Frame sources: the --source option, the live simulated participant against ``watch``, the
uninformative control, replaying an OpenFace CSV, OpenFace itself (a fake binary), and the
face pipeline on a video file (camera:VIDEO)."""

from __future__ import annotations

import dataclasses
import math
import os
import re
import stat
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.errors import is_known_error
from reaction.openface import OpenFaceError, write_openface
from reaction.schema import AU_R_COLUMNS, FrameStream
from reaction.simulator import ReactionModel, SimulatedParticipant
from reaction.sources import (
    CameraSource,
    OpenFaceSource,
    ReplaySource,
    SimSource,
    SourceError,
    SourceSpec,
    Stimulus,
    open_source,
    parse_source,
)
from reaction.timeline import REWARD_CLASSES, NearMiss, Step, Timeline

R = {name: i for i, name in enumerate(AU_R_COLUMNS)}


# --- the --source option -------------------------------------------------------------------


@pytest.fixture
def files(tmp_path):
    csv = tmp_path / "rec.csv"
    csv.write_text("x\n")
    exe = tmp_path / "FeatureExtraction"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    plain = tmp_path / "not-executable"
    plain.write_text("#!/bin/sh\n")
    plain.chmod(0o644)
    return tmp_path, csv, exe, plain


def test_parse_source_accepts_every_kind(files):
    _, csv, exe, _ = files
    assert parse_source("sim") == SourceSpec("sim")
    assert parse_source("") == SourceSpec("sim")  # the default
    assert parse_source(" FLAT ") == SourceSpec("flat")
    assert parse_source(f"replay:{csv}") == SourceSpec("replay", csv)
    assert parse_source(f"openface:{exe}") == SourceSpec("openface", exe)
    ext = parse_source("external")
    assert ext == SourceSpec("external") and not ext.runs_node
    assert parse_source("sim").runs_node and parse_source("sim").simulated
    assert str(parse_source(f"replay:{csv}")) == f"replay:{csv}"


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("webcam", "unknown source 'webcam'"),
        ("sim:3", "sim takes no argument"),
        ("external:x", "external takes no argument"),
        ("replay", "write --source replay:FILE.csv"),
        ("replay:", "write --source replay:FILE.csv"),
        ("openface:", "write --source openface:PATH/TO/FeatureExtraction"),
        ("replay:{root}/missing.csv", "{root}/missing.csv: no such file"),
        ("replay:{root}", "{root}: not a regular file"),
        ("openface:{root}/missing", "{root}/missing: no such file"),
        ("openface:{plain}", "{plain}: not an executable file"),
        ("openface:{root}", "{root}: not an executable file"),
        # no webcam on the test machines: camera 9 is absent everywhere
        ("camera:9", "--source camera:9: camera 9: no camera"),
        ("camera:{root}/missing.mp4", "{root}/missing.mp4: no such file"),
        ("camera:{root}", "{root}: not a regular file"),
        ("camera:{plain}", "{plain}: not a video"),
        ("camera:", "write --source camera:N"),
    ],
)
def test_parse_source_refuses_bad_specs_with_a_clear_message(files, spec, message):
    root, _, _, plain = files
    spec, message = (s.format(root=root, plain=plain) for s in (spec, message))
    with pytest.raises(SourceError) as err:
        parse_source(spec)
    text = str(err.value)
    assert message in text
    # the error contract: a ValueError subclass of ours, the message starting with the option
    # or the file it is about
    assert is_known_error(err.value)
    assert text.startswith("--source") or text.startswith(str(root))


def test_external_and_openface_at_another_time_scale_are_refused(files):
    _, _, exe, _ = files
    with pytest.raises(SourceError, match="no frame source runs here"):
        open_source(parse_source("external"))
    with pytest.raises(SourceError, match="real time; use --time-scale 1"):
        open_source(parse_source(f"openface:{exe}"), time_scale=20)


# --- the live simulated participant is watch ------------------------------------------------


def _timeline(seed: int, steps: int = 160, period: float = 0.75) -> Timeline:
    rng = np.random.default_rng([seed, 77])
    out = []
    for k in range(1, steps + 1):
        reward = float(rng.choice(REWARD_CLASSES)) if rng.random() < 0.3 else 0.0
        out.append(Step(period * k, reward, None if reward == 0 else "passenger"))
    misses = [NearMiss(period * k, "parked_car") for k in range(3, steps, 11)]
    return Timeline(out, clock_offset=1.0, near_misses=misses)


def _live_frames(
    person: SimulatedParticipant,
    tl: Timeline,
    seed: int,
    *,
    chunk: float,
    lag: float,
    informative: bool = True,
    rng: np.random.Generator | None = None,
):
    """Drive the live form as the node does: each event announced once the camera clock has
    passed it (a near miss one step later: only then is it known the taxi did not take the
    object), frames rendered up to ``lag`` behind the clock in chunks of ``chunk`` seconds
    (random sizes up to it with ``rng``)."""
    live = person.live(seed=seed, start=0.0, informative=informative)
    shift = tl.clock_offset
    stimuli = sorted(
        [(e.t + shift, 0, (e.t + shift, e.reward, e.step + 1)) for e in tl.events()]
        + [(m.t + shift + 0.75, 1, (m.t + shift, step, j)) for step, j, m in _keys(tl)]
    )
    end = tl.end + shift + 4.0
    parts, i, t = [], 0, 0.0
    while live.horizon <= end:
        t += chunk if rng is None else float(rng.uniform(0.001, chunk))
        while i < len(stimuli) and stimuli[i][0] <= t:
            _, kind, args = stimuli[i]
            (live.event if kind == 0 else live.near_miss)(*args)
            i += 1
        part = live.frames_until(min(t - lag, end))
        if part is not None:
            parts.append(part)
        if t - lag > end:
            break
    return FrameStream.concatenate(parts), live


def _keys(tl: Timeline):
    from reaction.simulator import _near_miss_keys

    return _near_miss_keys(tl)


def _same(a: FrameStream, b: FrameStream) -> bool:
    return len(a) == len(b) and all(
        np.array_equal(getattr(a, n), getattr(b, n), equal_nan=True)
        for n in ("timestamp", "success", "pose", "au_r", "au_c", "frame", "confidence")
    )


@pytest.mark.parametrize("seed", range(6))
def test_live_sim_renders_exactly_what_watch_renders(seed):
    """Stimuli told as they happen, frames asked for in random chunks 2.8 s (the lead) behind
    the newest: the frames are watch's to the last bit, so the live participant is the one a
    stage-1 dataset was simulated with."""
    tl = _timeline(seed)
    model = ReactionModel(lost_frame_garbage=seed % 2 == 1)
    person = SimulatedParticipant(model, seed=seed)
    watched = person.watch(tl, seed=3)
    rng = np.random.default_rng(seed)
    live, participant = _live_frames(person, tl, 3, chunk=1.5, lag=person.lead, rng=rng)
    n = len(watched.frames)
    assert participant.clipped == 0 and len(live) in (n, n + 1)
    assert _same(live.slice(0, n), watched.frames)
    if not person.params.barely_reacts:
        assert {"event", "near_miss"} <= {r.cause for r in participant.reactions}


def test_with_too_short_a_lag_reactions_before_their_event_are_cut():
    tl = _timeline(2)
    person = SimulatedParticipant(ReactionModel(anticipation_prob=0.5), seed=2)
    watched = person.watch(tl, seed=0).frames
    live, participant = _live_frames(person, tl, 0, chunk=0.1, lag=0.3)
    starts = [e.t + tl.clock_offset for e in tl.events()]
    early = [r for r in participant.reactions if r.cause == "event"
             and r.onset < starts[r.event] - 0.4]  # fmt: skip
    assert len(early) > 5 and participant.clipped >= len(early)  # counted and reported
    differ = ~np.isclose(live.slice(0, len(watched)).au_r, watched.au_r, equal_nan=True).all(1)
    assert 0 < differ.mean() < 0.5


def test_reactions_are_keyed_by_their_step_not_by_what_came_before():
    """Leaving an event out changes no other reaction: each is drawn from its own stream."""
    tl = _timeline(2)
    person = SimulatedParticipant(seed=2)
    a = person.live(seed=0)
    b = person.live(seed=0)
    events = tl.events()
    ra = [a.event(e.t, e.reward, e.step + 1) for e in events]
    rb = [b.event(e.t, e.reward, e.step + 1) for e in events[1:]]
    strip = [dataclasses.replace(r, event=None) if r else None for r in ra[1:]]
    assert strip == [dataclasses.replace(r, event=None) if r else None for r in rb]


def test_live_frames_are_a_continuous_30_fps_openface_stream():
    person = SimulatedParticipant(seed=3)
    live = person.live(seed=1, start=123.4567)
    parts = [live.frames_until(t) for t in np.arange(123.5, 140.0, 0.1)]
    assert live.frames_until(139.0) is None  # nothing new before the horizon
    f = FrameStream.concatenate([p for p in parts if p is not None])
    assert f.timestamp[0] == pytest.approx(math.ceil(123.4567 * 30) / 30)
    assert np.allclose(np.diff(f.timestamp), 1 / 30, atol=1e-6)
    assert list(f.frame) == list(range(1, len(f) + 1))
    ok = f.success
    assert np.isnan(f.au_r[~ok]).all() and (f.au_r[ok] >= 0).all() and (f.au_r[ok] <= 5).all()
    assert set(np.unique(f.au_c[ok])) <= {0.0, 1.0}


def test_a_reaction_shows_after_its_event():
    model = ReactionModel(
        react_prob=(1.0, 1.0, 1.0), anticipation_prob=0.0, latency_log_sd=0.0,
        barely_reacting_share=0.0, expressiveness_beta=(50.0, 1.0), idle_smile_per_min=0.0,
        idle_brow_per_min=0.0,
    )  # fmt: skip
    person = SimulatedParticipant(model, seed=1)
    live = person.live(seed=0, start=0.0)
    frames, announced = [], False
    for t in np.arange(0.1, 12.0, 0.1):  # 0.1 s ticks, frames the lead behind
        if not announced and t >= 5.0:
            r = live.event(5.0, -5.0, step=7)
            announced = True
        part = live.frames_until(t - person.lead)
        if part is not None:
            frames.append(part)
    f = FrameStream.concatenate(frames)
    assert r is not None and r.onset == pytest.approx(5.0 + person.params.latency_median)
    ts, au4 = f.timestamp, f.au_r[:, R["AU04_r"]]
    during = (ts >= r.onset + 0.3) & (ts < r.onset + r.duration - 0.5) & f.success
    before = (ts < 4.5) & f.success
    if "eyebrow_frown" in r.gestures:
        assert np.nanmean(au4[during]) > np.nanmean(au4[before]) + 1.0
    assert ts[0] == 0.0 and np.allclose(np.diff(ts), 1 / 30, atol=1e-6)


def _per_event(frames: FrameStream, tl: Timeline, window=(0.0, 2.5)):
    """Per class: (mean AU12, mean AU04, head-pitch motion energy) of each event's window."""
    out = {c: [] for c in range(3)}
    ts = frames.timestamp
    for e in tl.events():
        t = e.t + tl.clock_offset
        sel = (ts >= t + window[0]) & (ts < t + window[1]) & frames.success
        if sel.sum() < 10:
            continue
        pitch = frames.pose[sel, 3]
        out[e.label].append((
            frames.au_r[sel, R["AU12_r"]].mean(),
            frames.au_r[sel, R["AU04_r"]].mean(),
            float(np.mean(np.diff(pitch) ** 2)) * 1e4,
        ))  # fmt: skip
    return {c: np.array(v) for c, v in out.items()}


def _within(a: np.ndarray, b: np.ndarray, k: float = 4.0) -> tuple[bool, float]:
    """Means of two samples equal within ``k`` standard errors of their difference."""
    se = math.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
    z = abs(a.mean() - b.mean()) / se
    return z < k, z


def _rates(reactions, tl: Timeline) -> np.ndarray:
    """Share of events that got a reaction, per class."""
    labels = [e.label for e in tl.events()]
    reacted = {r.event for r in reactions if r.cause == "event"}
    return np.array([
        [sum(1 for i, c in enumerate(labels) if c == k and i in reacted),
         sum(1 for c in labels if c == k)]
        for k in range(3)
    ])  # fmt: skip


def test_flat_reactions_carry_no_information_about_the_reward():
    flat, sim = {c: [] for c in range(3)}, {c: [] for c in range(3)}
    rates = np.zeros((3, 2))
    for seed in range(60):
        tl = _timeline(1000 + seed)
        person = SimulatedParticipant(seed=1000 + seed)
        for stats, informative in ((flat, False), (sim, True)):
            frames, live = _live_frames(
                person, tl, seed, chunk=1.0, lag=person.lead, informative=informative
            )
            for c, v in _per_event(frames, tl).items():
                if len(v):
                    stats[c].append(v)
            if not informative:
                rates += _rates(live.reactions, tl)
    flat = {c: np.concatenate(v) for c, v in flat.items()}
    sim = {c: np.concatenate(v) for c, v in sim.items()}
    for j, name in enumerate(("AU12", "AU04", "pitch energy")):
        ok, z = _within(flat[0][:, j], flat[2][:, j])
        assert ok, f"flat: {name} after -5 and +6 differ ({z:.1f} SE)"
    _, z = _within(sim[0][:, 1], sim[2][:, 1])
    assert z > 8  # while sim's frowns tell -5 from +6 plainly
    share = rates[:, 0] / rates[:, 1]
    assert share.max() - share.min() < 0.08  # the same rate of reactions for every class
    assert share.min() > 0.3  # and they do react


# --- replay --------------------------------------------------------------------------------


def _recording(n_seconds: float = 4.0, start: float = 12.5) -> FrameStream:
    tl = Timeline([Step(0.75 * k) for k in range(1, int(n_seconds / 0.75))], clock_offset=0.0)
    f = SimulatedParticipant(seed=2).watch(tl, tail=0.5).frames
    return FrameStream(
        np.round(f.timestamp + start, 6), f.success, f.pose, f.au_r, f.au_c, f.frame,
        f.confidence, "rec",
    )  # fmt: skip


def test_replay_plays_the_file_at_its_own_pace_with_its_timestamps(tmp_path):
    rec = _recording()
    path = tmp_path / "rec.csv"
    write_openface(rec, path)
    src = open_source(parse_source(f"replay:{path}"), time_scale=10.0)
    try:
        assert isinstance(src, ReplaySource) and src.first == rec.timestamp[0]
        # the camera clock starts at the first timestamp and runs at 10x real time
        t0, m0 = src.now(), time.monotonic()
        assert rec.timestamp[0] <= t0 < rec.timestamp[0] + 1.0
        time.sleep(0.1)
        rate = (src.now() - t0) / (time.monotonic() - m0)
        assert rate == pytest.approx(10.0, rel=0.05)
        # frames come out once the clock reaches them, in order, exactly as in the file
        first = src.frames_until(rec.timestamp[0] + 1.0)
        assert [f.timestamp for f in first] == list(
            rec.timestamp[rec.timestamp <= first[-1].timestamp]
        )
        assert first[-1].timestamp <= rec.timestamp[0] + 1.0 < first[-1].timestamp + 1 / 29
        assert src._f is not None and src._f.tell() < path.stat().st_size  # streamed, not slurped
        assert src.frames_until(rec.timestamp[0] + 1.0) == []
        rest = src.frames_until(math.inf)
        got = FrameStream.from_frames(first + rest)
        assert np.array_equal(got.timestamp, rec.timestamp)
        assert np.array_equal(got.au_r, rec.au_r, equal_nan=True)
        assert np.array_equal(got.success, rec.success)
        assert src.finished and src.frames_until(math.inf) == []
        assert "replay" in src.describe()
    finally:
        src.close()
    src.close()  # twice is fine


def test_replay_refuses_a_file_that_is_not_an_openface_csv_before_it_starts(tmp_path):
    empty = tmp_path / "empty.csv"
    empty.write_bytes(b"")
    with pytest.raises(SourceError, match=re.escape("empty.csv: empty file")):
        open_source(parse_source(f"replay:{empty}"))
    other = tmp_path / "other.csv"
    other.write_text("a,b,c\n1,2,3\n")
    with pytest.raises(OpenFaceError, match=re.escape("other.csv, line 1: missing columns")):
        open_source(parse_source(f"replay:{other}"))
    rec = tmp_path / "rec.csv"
    write_openface(_recording(), rec)
    header_only = tmp_path / "header.csv"
    header_only.write_text(rec.read_text().split("\n")[0] + "\n")
    with pytest.raises(SourceError, match=re.escape("header.csv: no frames")):
        open_source(parse_source(f"replay:{header_only}"))


def test_replay_names_the_line_of_a_malformed_row_when_it_reaches_it(tmp_path):
    path = tmp_path / "rec.csv"
    write_openface(_recording(), path)
    lines = path.read_text().split("\n")
    lines[40] = lines[40].rsplit(",", 1)[0]  # a row cut short
    path.write_text("\n".join(lines))
    src = ReplaySource(path)
    try:
        with pytest.raises(OpenFaceError, match=re.escape("rec.csv, line 41")):
            src.frames_until(math.inf)
    finally:
        src.close()


# --- OpenFace (a fake FeatureExtraction) ---------------------------------------------------

FAKE_OPENFACE = """\
#!{python}
# Stands in for OpenFace's FeatureExtraction on a webcam: checks its arguments, then writes
# the rows of a prepared CSV into <out_dir>/<of>.csv one by one, in real time, as OpenFace does.
import os, sys, time
args = sys.argv[1:]
def opt(name):
    return args[args.index(name) + 1]
assert opt("-device") == "0", args
assert "-pose" in args and "-aus" in args, args
lines = open({rows!r}).read().split("\\n")
with open(os.path.join(opt("-out_dir"), opt("-of") + ".csv"), "w") as f:
    f.write(lines[0] + "\\n")
    f.flush()
    for line in lines[1:]:
        if not line:
            continue
        f.write(line[: len(line) // 2])  # rows arrive in pieces too
        f.flush()
        time.sleep(0.005)
        f.write(line[len(line) // 2 :] + "\\n")
        f.flush()
        time.sleep(1 / 30)
if {exit_code} is None:
    time.sleep(3600)  # a webcam never ends
sys.exit({exit_code})
"""


def _fake_openface(tmp_path: Path, rec: FrameStream, exit_code: int | None = None) -> Path:
    rows = tmp_path / "rows.csv"
    write_openface(rec, rows)
    exe = tmp_path / "bin" / "FeatureExtraction"
    exe.parent.mkdir()
    exe.write_text(FAKE_OPENFACE.format(python=sys.executable, rows=str(rows), exit_code=exit_code))
    exe.chmod(0o755)
    return exe


def _pid_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # a zombie still answers: look at its state
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True


def _webcam_recording() -> FrameStream:
    rec = _recording(n_seconds=2.0, start=0.0)
    return rec.slice(0, 40)


def test_openface_runs_the_binary_on_the_webcam_and_tails_its_csv(tmp_path):
    rec = _webcam_recording()
    exe = _fake_openface(tmp_path, rec)
    src = open_source(parse_source(f"openface:{exe}"), out_dir=tmp_path / "out")
    try:
        assert isinstance(src, OpenFaceSource)
        c = src.command
        assert c[0] == str(exe) and c[c.index("-device") + 1] == "0"
        assert Path(c[c.index("-out_dir") + 1]).parent == tmp_path / "out"
        got = []
        give_up = time.monotonic() + 30
        while len(got) < len(rec) and time.monotonic() < give_up:
            now = src.now()
            got += src.frames_until(math.inf if now is None else now)
            time.sleep(0.02)
        assert len(got) == len(rec)
        stream = FrameStream.from_frames(got)
        assert np.array_equal(stream.timestamp, rec.timestamp)
        assert np.array_equal(stream.pose, rec.pose, equal_nan=True)
        # the camera clock follows OpenFace's timestamps as its frames arrive
        assert src.now() >= rec.timestamp[-1]
        assert src.now() < rec.timestamp[-1] + 30
        assert src.csv.exists() and "openface" in src.describe()
        pid = src.proc.pid
    finally:
        src.close()
    assert src.proc.poll() is not None and _pid_gone(pid)
    src.close()


def test_openface_exiting_is_an_error_naming_the_binary(tmp_path):
    rec = _webcam_recording().slice(0, 5)
    exe = _fake_openface(tmp_path, rec, exit_code=3)
    src = OpenFaceSource(exe, out_dir=tmp_path / "out")
    try:
        got = []
        give_up = time.monotonic() + 30
        with pytest.raises(SourceError, match=r"FeatureExtraction: OpenFace exited with code 3"):
            while time.monotonic() < give_up:
                got += src.frames_until(math.inf)
                time.sleep(0.02)
        assert len(got) == 5  # every row it wrote came out first
    finally:
        src.close()


def test_a_binary_that_cannot_start_is_a_source_error(tmp_path):
    exe = tmp_path / "FeatureExtraction"
    exe.write_bytes(b"\x00\x01not a program")
    exe.chmod(0o755)
    with pytest.raises(SourceError, match="cannot be started"):
        OpenFaceSource(exe, out_dir=tmp_path)


# --- sim source ----------------------------------------------------------------------------


def test_sim_source_films_from_0_and_reacts_to_stimuli():
    a, b = SimSource(seed=1, participant_seed=4), SimSource(seed=2, participant_seed=4)
    assert a.clock.origin == 0.0 and a.lead == 2.8 and a.now() < 5.0
    # in a lockstep session its camera starts 0.5-3 s before the game, drawn from the seed
    assert a.lockstep_offset != b.lockstep_offset and 0.5 <= a.lockstep_offset <= 3.0
    assert SimSource(seed=1, offset=7.25).lockstep_offset == 7.25
    t = a.now()
    a.on_stimulus(Stimulus(camera_t=t, game_t=3.0, reward=6.0, object="passenger", step=4))
    a.on_stimulus(Stimulus(t, 3.0, 0.0, "road_block", step=4, kind="near_miss"))
    with pytest.raises(ValueError, match="not one of the reward classes"):
        a.on_stimulus(Stimulus(camera_t=t, game_t=3.0, reward=2.5, step=5))
    frames = a.frames_until(t + 5)
    assert frames and frames[-1].timestamp <= t + 5 and a.frames_until(t + 5) == []
    assert "sim" in a.describe() and "flat" in SimSource(informative=False).describe()
    with pytest.raises(SourceError, match="--fps 0"):
        SimSource(fps=0)
    with pytest.raises(SourceError, match="--camera-offset"):
        open_source(SourceSpec("camera", device=0), camera_offset=1.0)


# --- the face pipeline on a video file (camera:VIDEO) and a missing webcam -----------------


@pytest.fixture(scope="module")
def face_video(tmp_path_factory):
    pytest.importorskip("skimage", reason="the test video needs scikit-image (the test extra)")
    pytest.importorskip("dlib", reason="the face pipeline's default backend is dlib (dlib-bin)")
    from reaction.face.synthetic import SyntheticConfig, make_test_video

    path = tmp_path_factory.mktemp("camera") / "face.mp4"
    # 1 s of a still face, then 0.5 s of background
    make_test_video(path, config=SyntheticConfig(script=(("neutral", 1.0), ("cut", 0.5))))
    return path


def test_camera_source_plays_a_video_through_the_face_pipeline(face_video):
    from reaction.schema import Frame

    spec = parse_source(f"camera:{face_video}")
    assert spec == SourceSpec("camera", face_video) and str(spec) == f"camera:{face_video}"
    source = open_source(spec, time_scale=10.0)
    try:
        assert "face.mp4" in source.describe() and "dlib" in source.describe()
        frames, deadline = [], time.monotonic() + 60.0
        while not source.finished and time.monotonic() < deadline:
            t = source.now()
            got = source.frames_until(t)
            # released by the clock: never a frame later than asked for
            assert all(f.timestamp <= t for f in got)
            frames += got
            time.sleep(0.02)
    finally:
        source.close()
    source.close()  # twice is fine
    assert source.finished
    # only features leave the source, never the images
    assert all(type(f) is Frame and f.pose.shape == (6,) for f in frames)
    stream = FrameStream.from_frames(frames)
    assert len(stream) == 45
    np.testing.assert_allclose(stream.timestamp, np.arange(45) / 30.0)  # the file's own times
    assert stream.success[3:30].all() and not stream.success[33:].any()
    assert np.isnan(stream.pose[~stream.success]).all()


def test_a_missing_webcam_is_a_source_error_naming_it():
    with pytest.raises(SourceError, match="camera 9: no camera") as err:
        CameraSource(9)
    assert is_known_error(err.value)
