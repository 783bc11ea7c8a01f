"""`empathic replay` and `empathic online --store`: a stored live session is reproduced exactly,
a recorded episode gets the evaluation's numbers, bad inputs are refused."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.live.input_log import INPUTS_FILE, InputLog
from app.study.replay import (
    ReplayError,
    dataset_recordings,
    read_input_log,
    replay_recording,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def model():
    from reaction.mapping import load_model

    return load_model(None)


@pytest.fixture(scope="module")
def online_session(tmp_path_factory):
    """A stored 60-step live session at --time-scale 20 (its folder, its store)."""
    root = tmp_path_factory.mktemp("online")
    out, db = root / "session", root / "study.db"
    cmd = [sys.executable, "-m", "app.cli", "online", "--headless", "--time-scale", "20"]
    cmd += ["--steps", "60", "--out", str(out), "--store", str(db), "--seed", "5"]
    log = root / "online.log"
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)  # fmt: skip
    try:
        code = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    assert code == 0, log.read_text()
    return out, db


def _belief_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_a_stored_live_session_replays_to_exactly_its_beliefs(cli, online_session, tmp_path):
    out, db = online_session
    assert (out / INPUTS_FILE).is_file()
    code, stdout, err = cli("replay", f"{db}#1", "--out", tmp_path / "r")
    assert code == 0, err
    report = json.loads((tmp_path / "r" / "replay.json").read_text())
    (ep,) = report["episodes"]
    assert ep["mode"] == "agent" and ep["steps"] == 60
    recorded = _belief_rows(out / "belief.csv")
    probs = [[float(r[f"p{i}"]) for i in range(6)] for r in recorded]
    # every belief the agent published, in order, equal to the bit (repr round-trips)
    assert [p["probs"] for p in ep["trajectory"]] == probs
    assert ep["final_probs"] == probs[-1]
    assert [p["map"] for p in ep["trajectory"]] == [int(r["map"]) for r in recorded]
    steps = _belief_rows(out / "steps.csv")
    assert ep["return"] == float(steps[-1]["earnings"])
    assert (tmp_path / "r" / "session1-episode0.rrd").stat().st_size > 0
    assert "session1-episode0: 60 steps" in stdout


def test_a_what_if_prior_changes_the_replayed_belief(cli, online_session, tmp_path):
    out, db = online_session
    prior = tmp_path / "prior.json"
    prior.write_text(json.dumps({"kind": "worst", "p": 0.9}))
    code, _, err = cli("replay", db, "--session", "1", "--prior", prior, "--out", tmp_path / "r")
    assert code == 0, err
    ep = json.loads((tmp_path / "r" / "replay.json").read_text())["episodes"][0]
    recorded = _belief_rows(out / "belief.csv")[-1]
    assert ep["final_probs"] != [float(recorded[f"p{i}"]) for i in range(6)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from app.bridges.stage1 import SimulationConfig, simulate_dataset

    root = tmp_path_factory.mktemp("replay") / "data"
    simulate_dataset(root, SimulationConfig(participants=2, episodes=2, pool=2, seed=11))
    return root


@pytest.mark.parametrize("engine", ["batch", "stream"])
def test_a_dataset_episode_gets_the_per_event_probabilities_of_evaluate(model, dataset, engine):
    from app.bridges.evaluation import event_predictions
    from reaction.dataset import Dataset
    from reaction.training import load_episodes

    data = load_episodes(Dataset.open(dataset), model.features)
    (rec,) = dataset_recordings(dataset, "P02", "episode_1")
    r = replay_recording(rec, model, engine=engine)
    expected = event_predictions(model, data[("P02", "episode_1")])
    got = sorted((e for e in r.events if e.probs is not None), key=lambda e: e.step)
    assert len(got) == len(expected.objects) > 10
    assert np.array_equal(np.array([e.probs for e in got]), expected.probs)
    assert r.final.events == len(got) and r.steps == len(rec.timeline.steps)


def test_replay_of_a_dataset_is_deterministic_and_writes_its_report(cli, dataset, tmp_path):
    code, _, err = cli("replay", dataset, "--participant", "P01", "--out", tmp_path / "a")
    assert code == 0, err
    code, _, err = cli("replay", dataset, "--participant", "P01", "--out", tmp_path / "b",
                       "--no-rrd")  # fmt: skip
    assert code == 0, err
    for name in ("beliefs.csv", "events.csv"):
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()
    a = json.loads((tmp_path / "a" / "replay.json").read_text())
    assert [e["label"] for e in a["episodes"]] == ["P01/episode_1", "P01/episode_2"]
    assert sorted(p.name for p in (tmp_path / "a").glob("*.rrd")) == [
        "P01-episode_1.rrd", "P01-episode_2.rrd",
    ]  # fmt: skip
    assert not list((tmp_path / "b").glob("*.rrd"))


def test_an_openface_csv_with_its_timeline_replays_like_its_dataset_episode(cli, dataset, tmp_path):
    ep = dataset / "P01" / "episode_2"
    code, out1, err = cli("replay", ep / "frames.csv", "--timeline", ep / "timeline.json")
    assert code == 0, err
    code, out2, err = cli("replay", dataset, "--participant", "P01", "--episode", "episode_2")
    assert code == 0, err
    tail = lambda s: s.split(": ", 1)[1].split(" [")[0]  # noqa: E731 - without label and speed
    assert tail(out1) == tail(out2)


def test_the_input_log_keeps_what_was_written_and_drops_a_cut_record(tmp_path):
    path = tmp_path / "in.bin"
    log = InputLog(path)
    log("step", b'{"v": 1}', wall=1.5)
    log("frames", b"EMPF" + bytes(10), wall=2.0)
    log.close()
    assert read_input_log(path) == [
        ("step", b'{"v": 1}', 1.5),
        ("frames", b"EMPF" + bytes(10), 2.0),
    ]
    path.write_bytes(path.read_bytes()[:-3])  # killed in the middle of the last write
    assert [t for t, _, _ in read_input_log(path)] == ["step"]
    path.write_bytes(b"EMPI\x02\x00" + b"\xff" * 20)
    with pytest.raises(ReplayError, match="corrupt"):
        read_input_log(path)
    path.write_bytes(b"EMPI\x01\x00")  # recorded before protocol version 2
    with pytest.raises(ReplayError, match=r"version 1 \(recorded before the live protocol's"):
        read_input_log(path)


def test_realtime_republishes_the_frames_and_offset_over_zenoh(dataset):
    from app.live.bus import BusConfig, free_loopback_port, open_session
    from app.live.protocol import Decoder, Keys
    from app.study.replay import publish_realtime

    (rec,) = dataset_recordings(dataset, "P01", "episode_1")
    frames = rec.frames.slice(0, 90)  # 3 s of camera time
    port = free_loopback_port()
    sub_session = open_session(BusConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    got, offsets, decoder = [], [], Decoder()
    keys = Keys("rt")
    subs = [
        sub_session.declare_subscriber(keys.frames, lambda s: got.extend(
            decoder.decode("frames", s.payload.to_bytes()) or [])),
        sub_session.declare_subscriber(keys.offset, lambda s: offsets.append(
            decoder.decode("offset", s.payload.to_bytes()))),
    ]  # fmt: skip
    try:
        time.sleep(0.3)
        bus = BusConfig(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/127.0.0.1:{port}",))
        t0 = time.monotonic()
        sent = publish_realtime(frames, rec.timeline.clock_offset, "rt", bus, time_scale=10.0)
        took = time.monotonic() - t0
        deadline = time.monotonic() + 5
        while len(got) < sent and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        for s in subs:
            s.undeclare()
        sub_session.close()
    assert sent == 90 and len(got) == 90
    assert took >= frames.duration / 10.0  # at the recorded pace (scaled), not at once
    np.testing.assert_allclose([f.timestamp for f in got], frames.timestamp)
    assert offsets and offsets[0].offset == rec.timeline.clock_offset


# --- bad inputs ------------------------------------------------------------------------------


def _store(tmp: Path) -> Path:
    from app.study.store import Store

    db = tmp / "empty.db"
    with Store.open(db) as s:
        s.add_participant("P1", consent_data=True, consent_video=False)
    return db


BAD = [
    ("missing", lambda t, d: [t / "nope.csv"], "does not exist"),
    ("folder not a dataset", lambda t, d: [t], "not a dataset"),
    ("csv without timeline", lambda t, d: [d / "P01" / "episode_1" / "frames.csv"], "--timeline"),
    (
        "garbage csv",
        lambda t, d: [_garbage(t), "--timeline", d / "P01/episode_1/timeline.json"],
        "",
    ),
    (
        "garbage timeline",
        lambda t, d: [d / "P01/episode_1/frames.csv", "--timeline", _garbage(t)],
        "",
    ),
    ("unknown participant", lambda t, d: [d, "--participant", "P99"], "P99"),
    ("unknown episode", lambda t, d: [d, "--episode", "episode_9"], "episode_9"),
    ("store without session", lambda t, d: [_store(t)], "name one"),
    ("store, no such session", lambda t, d: [f"{_store(t)}#7"], "no session 7"),
    ("store, bad session", lambda t, d: [f"{_store(t)}#x"], "session number"),
    ("store missing", lambda t, d: [f"{t / 'none.db'}#1"], "does not exist"),
    ("garbage prior", lambda t, d: [d, "--prior", _garbage(t)], ""),
    ("out inside the dataset", lambda t, d: [d, "--out", d / "report"], "input"),
    ("realtime of many", lambda t, d: [d, "--realtime"], "one episode"),
]


def _garbage(tmp: Path) -> Path:
    p = tmp / "garbage.txt"
    p.write_bytes(b"\x00\x01 not what it should be\n1,2,3\n")
    return p


@pytest.mark.parametrize("name,args,message", BAD, ids=[b[0] for b in BAD])
def test_bad_inputs_are_refused_with_exit_2(cli, dataset, tmp_path, name, args, message):
    before = sorted(p.name for p in dataset.rglob("*"))
    argv = args(tmp_path, dataset)
    if "--out" not in argv and "--realtime" not in argv:
        argv += ["--out", tmp_path / "out"]
    code, _, err = cli("replay", *argv)
    assert code == 2, err
    assert err.startswith("empathic: error: ") and message in err
    assert not (tmp_path / "out").exists()
    assert sorted(p.name for p in dataset.rglob("*")) == before


def test_an_existing_report_is_kept_without_force(cli, dataset, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "replay.json").write_text("mine")
    code, _, err = cli("replay", dataset, "--episode", "episode_1", "--out", out)
    assert code == 2 and "--force" in err
    assert (out / "replay.json").read_text() == "mine"
    code, _, err = cli("replay", dataset, "--episode", "episode_1", "--out", out, "--force")
    assert code == 0, err
    assert json.loads((out / "replay.json").read_text())["format"] == "empathic-replay/1"


def test_online_store_refuses_a_bad_participant_id_before_starting(cli, tmp_path):
    store = tmp_path / "x.db"
    code, _, err = cli("online", "--headless", "--out", tmp_path / "s", "--store", store,
                       "--participant", "bad id!")  # fmt: skip
    assert code == 2 and "--participant" in err
    assert not (tmp_path / "s").exists()


def test_a_tied_map_is_reported_by_a_fair_seeded_pick_not_the_lowest_index(model, dataset):
    # Before any event the uniform prior ties all six: the lowest index would be the truth.
    (rec,) = dataset_recordings(dataset, "P01", "episode_1")
    runs = [replay_recording(rec, model, seed=s) for s in range(8)]
    picks = [r.trajectory[0].map for r in runs]
    assert all(r.trajectory[0].tied == tuple(range(6)) for r in runs)
    assert len(set(picks)) >= 3, picks  # the lowest-index rule gives [0] * 8
    assert replay_recording(rec, model, seed=3).trajectory[0].map == picks[3]  # seeded


def test_episodes_the_mapping_trained_on_are_left_out_unless_asked(cli, tiny_dataset, tmp_path):
    model = tmp_path / "m.pt"
    code, _, err = cli("train", tiny_dataset, "--out", model, "--max-epochs", "1")
    assert code == 0, err
    code, out, err = cli("replay", tiny_dataset, "--model", model, "--out", tmp_path / "a")
    assert code == 0, err
    assert "left out 8 episode(s) the mapping trained or early-stopped on" in err
    report = json.loads((tmp_path / "a" / "replay.json").read_text())
    holdout = json.loads(model.with_name("m.pt.split.json").read_text())["holdout"]
    assert sorted(e["label"] for e in report["episodes"]) == sorted(
        f"{p}/{e}" for p, e in holdout.items()
    )
    code, out, err = cli("replay", tiny_dataset, "--model", model, "--include-trained")
    assert code == 0, err
    assert out.count("the mapping trained on this episode") == 8 and len(out.splitlines()) == 12
