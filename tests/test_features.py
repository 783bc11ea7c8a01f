"""The EMPATHIC features: real OpenFace files, streaming = batch, pooling, lost faces, windows."""

from __future__ import annotations

import json

import numpy as np
import pytest

from reaction.align import event_windows
from reaction.features import (
    FAU_NAMES,
    FeatureConfig,
    StreamingExtractor,
    extract,
    head_feature_names,
)
from reaction.openface import read_openface
from reaction.schema import FrameStream
from reaction.timeline import Step, Timeline

FAU = {name: i for i, name in enumerate(FAU_NAMES)}


def synthetic(n=600, lost=(), seed=0):
    rng = np.random.default_rng(seed)
    success = np.ones(n, dtype=bool)
    for a, b in lost:
        success[a:b] = False
    pose = np.column_stack([rng.normal(0, 5, (n, 3)), rng.normal(0, 0.05, (n, 3))])
    au_r = np.clip(rng.normal(0.8, 0.8, (n, 17)), 0, 5)
    au_c = (rng.random((n, 18)) < 0.3).astype(float)
    pose[~success] = au_r[~success] = au_c[~success] = np.nan
    return FrameStream(np.arange(n) / 30.0, success, pose, au_r, au_c)


def stream_features(stream, config):
    ex = StreamingExtractor(config, keep_frames=len(stream) + 10)
    rows = [ex.push(f) for f in stream.frames()]
    return ex, [np.array([r[i] for r in rows]) for i in range(3)]


def test_nod_file_shows_nod_energy_well_above_shake_energy(shared):
    stream = read_openface(shared("openface", "nod.csv"))
    f = extract(stream)
    valid = stream.valid
    nod, shake = f.head[valid, 0].mean(), f.head[valid, 1].mean()
    assert nod > 4 * shake
    assert f.head.shape == (25, 54)


def test_laugh_file_shows_cheek_raiser_and_lip_corner_puller(shared):
    f = extract(read_openface(shared("openface", "laugh.csv")))
    for au in ("AU06", "AU12"):
        assert f.fau[:, FAU[f"{au}_r"]].mean() > 0.9  # binarised intensity >= 1 nearly always
        assert f.fau[:, FAU[f"{au}_c"]].mean() > 0.9
    assert f.fau[:, FAU["AU04_r"]].mean() < 0.5  # no frown while laughing


@pytest.mark.parametrize(
    "config",
    [
        FeatureConfig(),
        FeatureConfig(pool_size=3, pool_stride=2, binarize_threshold=None, history=32, k=2, l=6),
    ],
)
def test_streaming_and_batch_give_identical_features(config):
    stream = synthetic(900, lost=[(0, 3), (100, 140), (400, 401), (700, 760)])
    batch = extract(stream, config)
    ex, (fau, head, face) = stream_features(stream, config)
    assert np.array_equal(fau, batch.fau)
    assert np.array_equal(head, batch.head)
    assert np.array_equal(face, batch.face)
    # live alignment: an event's camera time -> the anchor frame, as in batch
    assert ex.frame_index_at(stream.timestamp[500] - 1e-9) == 500
    assert ex.frame_index_at(stream.timestamp[-1] + 1.0) is None
    for anchor in (10, 200, 500, 850):
        a, b = batch.window(anchor), ex.window(anchor)
        assert (a is None) == (b is None)
        if a is not None:
            assert np.array_equal(a.fau, b.fau) and np.array_equal(a.head, b.head)
            assert a.face_ratio == b.face_ratio


def test_streaming_equals_batch_on_a_real_file(shared):
    stream = read_openface(shared("openface", "nod.csv"))
    _, (fau, head, face) = stream_features(stream, FeatureConfig())
    batch = extract(stream)
    assert np.array_equal(fau, batch.fau) and np.array_equal(head, batch.head)
    assert np.array_equal(face, batch.face)


def test_head_motion_features_follow_the_definition():
    n = 120
    t = np.arange(n) / 30.0
    pose = np.zeros((n, 6))
    pose[:, 3] = 0.1 * np.sin(2 * np.pi * 2.0 * t)  # a 2 Hz nod, no shake
    stream = FrameStream(t, np.ones(n, bool), pose, np.zeros((n, 17)), np.zeros((n, 18)))
    config = FeatureConfig(pool_size=1, pool_stride=1)
    f = extract(stream, config)
    # by hand: the baseline is the mean of the pitches so far, frozen after 25; the rings hold
    # the last 50 values (zeros before the stream starts)
    base = np.array([pose[: min(i + 1, 25), 3].mean() for i in range(n)])
    p = pose[:, 3] - base
    nod = np.array([p[i] - p[max(0, i - 49) : i + 1].sum() / 50 for i in range(n)])
    assert f.head[99, 0] == pytest.approx(10 * nod[99] ** 2, rel=1e-9)
    np.testing.assert_allclose(f.head[99, 2:28], np.fft.rfft(nod[50:100]).real, atol=1e-9)
    assert np.all(f.head[:, 1] == 0) and np.all(f.head[:, 28:] == 0)  # no yaw: no shake
    # the spectrum peaks at 2 Hz: bin 2 * 50 / 30 ~ 3
    assert np.argmax(np.abs(f.head[99, 2:28])) in (3, 4)
    assert len(head_feature_names(config)) == 54


def test_pooling_takes_the_max_and_binarises_intensities():
    n = 20
    au_r = np.zeros((n, 17))
    au_r[7, FAU["AU12_r"] - 18] = 2.5  # one strong frame
    au_r[12, FAU["AU04_r"] - 18] = 0.7  # one weak frame
    stream = FrameStream(
        np.arange(n) / 30, np.ones(n, bool), np.zeros((n, 6)), au_r, np.zeros((n, 18))
    )
    f = extract(stream, FeatureConfig())
    col = f.fau[:, FAU["AU12_r"]]
    assert list(np.nonzero(col)[0]) == [7, 8, 9, 10, 11]  # the pool ending at frames 7..11
    assert set(col) == {0.0, 1.0}
    assert f.fau[:, FAU["AU04_r"]].max() == 0.0  # 0.7 < threshold 1.0
    raw = extract(stream, FeatureConfig(binarize_threshold=None))
    assert raw.fau[9, FAU["AU12_r"]] == 2.5 and raw.fau[13, FAU["AU04_r"]] == 0.7


def test_lost_faces_are_flagged_not_read_as_a_neutral_face():
    n = 200
    au_r = np.zeros((n, 17))
    au_r[:, FAU["AU12_r"] - 18] = 3.0  # smiling throughout
    success = np.ones(n, bool)
    success[80:140] = False
    au_r[~success] = np.nan
    stream = FrameStream(np.arange(n) / 30, success, np.zeros((n, 6)), au_r, np.zeros((n, 18)))
    f = extract(stream)
    # the lost stretch holds the last smile instead of dropping to a "neutral" 0 ...
    assert (f.fau[80:140, FAU["AU12_r"]] == 1).all()
    # ... and says that it was lost
    assert f.face[90:140].max() == 0.0 and f.face[:80].min() == 1.0 and f.face[144:].min() == 1.0
    assert f.window(80).face_ratio < 0.2


def test_windows_are_k_before_and_l_after_the_event_frame():
    stream = synthetic(400)
    config = FeatureConfig(k=2, l=4)
    f = extract(stream, config)
    w = f.window(100)
    assert w.fau.shape == (7, 35) and w.head.shape == (7, 54)
    # frame j of the window pools raw frames [100 + 5j, 100 + 5j + 5)
    np.testing.assert_array_equal(w.fau[2], f.fau[104])
    np.testing.assert_array_equal(w.fau[0], f.fau[94])
    np.testing.assert_array_equal(w.fau[6], f.fau[124])
    assert f.window(5) is None  # needs frames before the stream starts
    assert f.window(380) is None  # needs frames after it ends


def test_config_round_trip_and_refusals(tmp_path):
    config = FeatureConfig(k=4, l=18, binarize_threshold=None)
    config.save(tmp_path / "c.json")
    assert FeatureConfig.load(tmp_path / "c.json") == config
    assert config.window == 23
    with pytest.raises(ValueError, match="pool_size must be >= 1"):
        FeatureConfig(pool_size=0)
    with pytest.raises(ValueError, match="unknown feature config key"):
        FeatureConfig.from_dict({"k": 1, "speed": 2})


# --- alignment ---------------------------------------------------------------------------------


def hand_timeline(clock_offset):
    # outcomes at 1 s, 2 s (+6, a passenger), 3 s, 4 s (-5, a parked car), 5 s (-1)
    steps = [
        Step(1.0),
        Step(2.0, 6.0, "passenger"),
        Step(3.0),
        Step(4.0, -5.0, "parked_car"),
        Step(5.0, -1.0, "road_block"),
        Step(6.0),
    ]
    return Timeline(steps, start=0.0, clock_offset=clock_offset)


def test_event_windows_on_a_hand_built_timeline():
    stream = synthetic(30 * 12)
    f = extract(stream, FeatureConfig(k=0, l=2))
    tl = hand_timeline(clock_offset=0.5)
    w = event_windows(f, tl, clock_offset=tl.clock_offset)
    # the +6 step shows from game 2.0 to 3.0 s = camera 2.5 to 3.5 s = frames 75..104,
    # anchors every 5 frames; likewise -5 at frames 135..164 and -1 at 165..194
    assert list(w.label) == [2] * 6 + [0] * 6 + [1] * 6
    assert list(w.event) == [0] * 6 + [1] * 6 + [2] * 6
    np.testing.assert_allclose(w.time[:6], np.arange(75, 105, 5) / 30)
    np.testing.assert_allclose(w.time[6], 135 / 30)
    assert w.fau.shape == (18, 3, 35) and w.head.shape == (18, 3, 54)
    np.testing.assert_array_equal(w.fau[0, 1], f.fau[75 + 5 + 4])
    onset = event_windows(f, tl, clock_offset=tl.clock_offset, anchors="onset")
    assert list(onset.label) == [2, 0, 1]
    np.testing.assert_allclose(onset.time, [75 / 30, 135 / 30, 165 / 30])


def test_the_clock_offset_moves_every_window():
    f = extract(synthetic(30 * 12), FeatureConfig(k=0, l=2))
    tl = hand_timeline(clock_offset=0.5)
    a = event_windows(f, tl, clock_offset=0.5, anchors="onset")
    b = event_windows(f, tl, clock_offset=1.5, anchors="onset")
    np.testing.assert_allclose(b.time - a.time, 1.0)


def test_windows_outside_the_stream_or_without_a_face_are_dropped_and_counted():
    stream = synthetic(30 * 5, lost=[(60, 110)])
    f = extract(stream, FeatureConfig(k=0, l=2))
    tl = hand_timeline(clock_offset=0.0)
    w = event_windows(f, tl, clock_offset=0.0)
    # +6 at frames 60..89 (face lost), -5 at 120..149 (partly past the end), -1 not covered
    assert 0 not in set(w.event)
    assert w.dropped["face_lost"] >= 5 and w.dropped["not_covered"] >= 1
    kept = event_windows(f, tl, clock_offset=0.0, keep_face_lost=True)
    assert 0 in set(kept.event) and kept.face_ratio.min() < 0.5


def test_annotations_are_pooled_and_aligned_like_the_features():
    n = 30 * 8
    stream = synthetic(n)
    ann = np.zeros((n, 10))
    ann[80, 3] = 1.0
    f = extract(stream, FeatureConfig(k=0, l=2))
    w = event_windows(f, hand_timeline(0.5), clock_offset=0.5, annotations=ann)
    assert w.aux.shape == (len(w), 3, 10)
    # the first +6 window (anchor 75) pools frames 75..79, 80..84, 85..89: frame 80 is in pool 1
    assert w.aux[0, :, 3].tolist() == [0.0, 1.0, 0.0]
    with pytest.raises(ValueError, match="annotations have"):
        event_windows(f, hand_timeline(0.5), clock_offset=0.5, annotations=ann[:10])


# --- eviction (live buffers) -------------------------------------------------------------------


@pytest.mark.parametrize("config", [FeatureConfig(), FeatureConfig(k=3, l=4)])
def test_windows_after_eviction_match_batch_with_the_anchor_timestamp(config):
    stream = synthetic(1500, lost=[(300, 320)])
    batch = extract(stream, config)
    ex = StreamingExtractor(config, keep_frames=100)
    checked = 0
    for i, frame in enumerate(stream.frames()):
        ex.push(frame)
        if i % 97 or i < 200:
            continue
        first = ex.frames_seen - 100  # the oldest frame still kept
        for anchor in range(first - 10, ex.frames_seen):
            live = ex.window(anchor)
            ends = anchor + config.window_ends
            if min(anchor, ends[0]) < first or ends[-1] >= ex.frames_seen:
                assert live is None  # evicted, or not arrived yet
                continue
            want = batch.window(anchor)
            assert live.timestamp == want.timestamp == stream.timestamp[anchor]
            assert np.array_equal(live.fau, want.fau) and np.array_equal(live.head, want.head)
            assert live.face_ratio == want.face_ratio
            checked += 1
    assert checked > 200


def test_frame_index_at_refuses_times_whose_frames_were_evicted():
    from reaction.features import FramesEvictedError

    stream = synthetic(600)
    ex = StreamingExtractor(FeatureConfig(), keep_frames=100)
    for frame in stream.frames():
        ex.push(frame)
    assert ex.first_kept == 500
    assert ex.frame_index_at(stream.timestamp[550]) == 550
    assert ex.frame_index_at(stream.timestamp[499] + 1e-9) == 500  # exact: 499 was before it
    assert ex.frame_index_at(stream.timestamp[-1] + 1.0) is None  # not arrived yet
    with pytest.raises(FramesEvictedError, match="no longer buffered"):
        ex.frame_index_at(stream.timestamp[499])
    ex.close()
    with pytest.raises(RuntimeError, match="after close"):
        ex.push(next(stream.frames()))


# --- configs from files ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "match", "error"),
    [
        ('{"k": "3"}', "must be an integer", "FeatureConfigError"),
        ('{"pool_size": true}', "must be an integer", "FeatureConfigError"),
        ('{"head_scale": null}', "finite number", "FeatureConfigError"),
        ('{"history": 100000000}', "more than 1000 frames", "FeatureConfigError"),
        ('{"min_face_ratio": 2}', r"\[0, 1\]", "FeatureConfigError"),
        ('{"speed": 1}', "unknown feature config key", "FeatureConfigError"),
        ("[1, 2]", "JSON object", "FeatureConfigError"),
        ("{", "not valid JSON", "JSONFileError"),
        ("[" * 100000, "nested too deeply", "JSONFileError"),
    ],
)
def test_bad_feature_config_files_are_refused_naming_the_file(tmp_path, text, match, error):
    path = tmp_path / "config.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        FeatureConfig.load(path)
    assert str(info.value).startswith(str(path))
    assert type(info.value).__name__ == error  # a project error, never a bare ValueError


# --- the features command ----------------------------------------------------------------------


@pytest.fixture
def openface_csv(tmp_path):
    from reaction.openface import write_openface

    stream = synthetic(900, lost=[(100, 140)])
    path = tmp_path / "in.csv"
    write_openface(stream, path)
    return path


def read_features_csv(path):
    header = path.read_text().split("\n", 1)[0].split(", ")
    return header, np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def test_features_command_streams_the_batch_numbers_to_a_csv(cli, tmp_path, openface_csv):
    out = tmp_path / "feats.csv"
    code, stdout, _ = cli("features", openface_csv, "--out", out)
    assert code == 0 and "900 frames" in stdout and "face lost: 40 frames" in stdout
    header, table = read_features_csv(out)
    batch = extract(read_openface(openface_csv))
    assert header[:2] == ["timestamp", "face"] and len(header) == 2 + 35 + 54
    want = np.column_stack([batch.timestamp, batch.face, batch.fau, batch.head])
    np.testing.assert_allclose(table, want, rtol=1e-5, atol=1e-6)  # written with 6 digits
    saved = FeatureConfig.load(tmp_path / "feats.csv.config.json")
    assert saved == FeatureConfig()


def test_features_command_memory_does_not_grow_with_the_file(cli, tmp_path):
    import tracemalloc

    from reaction.openface import write_openface

    path = tmp_path / "long.csv"
    write_openface(synthetic(6000), path)
    size = path.stat().st_size
    cli("features", path)  # imports done, caches warm
    tracemalloc.start()
    try:
        code, _, _ = cli("features", path, "--out", tmp_path / "o.csv")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert code == 0
    # reading the whole file took ~13x its size; streaming holds a few windows of frames
    assert peak < size / 2, f"peak {peak:,} bytes for a {size:,}-byte file"


def test_features_config_accepts_models_their_summaries_and_configs(cli, tmp_path, openface_csv):
    from reaction.mapping import default_model_path, load_model

    model_features = load_model().features
    summary = tmp_path / "model.pt.summary.json"
    summary.write_text(json.dumps({"feature_config": FeatureConfig(k=2, l=5).to_dict()}))
    plain = tmp_path / "plain.json"
    FeatureConfig(pool_size=3).save(plain)
    cases = {
        "default": model_features,
        str(default_model_path()): model_features,
        str(summary): FeatureConfig(k=2, l=5),
        str(plain): FeatureConfig(pool_size=3),
    }
    for i, (config, want) in enumerate(cases.items()):
        out = tmp_path / f"f{i}.csv"
        code, _, err = cli("features", openface_csv, "--config", config, "--out", out)
        assert code == 0, err
        assert FeatureConfig.load(tmp_path / f"f{i}.csv.config.json") == want


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"", "empty file"),
        (b"\n\n  \n", "empty file"),
        (b"frame, timestamp\n1, 0.0\n", "missing columns"),
        (b"\xff\xfe garbage\n", "not UTF-8"),
    ],
)
def test_features_command_refuses_bad_csvs_and_writes_nothing(cli, tmp_path, content, match):
    path = tmp_path / "bad.csv"
    path.write_bytes(content)
    out = tmp_path / "out.csv"
    code, _, err = cli("features", path, "--out", out)
    assert code == 2 and match in err and err.startswith(f"empathic: error: {path}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]  # no output, no .tmp


def test_features_command_refuses_a_ragged_row_midway_and_keeps_the_old_output(
    cli, tmp_path, openface_csv
):
    lines = openface_csv.read_text().split("\n")
    lines[500] = lines[500].rsplit(",", 3)[0]  # a truncated row
    bad = tmp_path / "ragged.csv"
    bad.write_text("\n".join(lines))
    out = tmp_path / "out.csv"
    out.write_text("precious")
    code, _, err = cli("features", bad, "--out", out, "--force")
    assert code == 2 and "line 501" in err
    assert out.read_text() == "precious"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_features_command_output_contract(cli, tmp_path, openface_csv):
    out = tmp_path / "out.csv"
    out.write_text("old")
    code, _, err = cli("features", openface_csv, "--out", out)
    assert code == 2 and "use --force" in err and out.read_text() == "old"
    code, _, err = cli("features", openface_csv, "--out", openface_csv, "--force")
    assert code == 2 and "also an input" in err
    config = tmp_path / "f.csv.config.json"  # the sidecar of f.csv: it would overwrite it
    FeatureConfig(k=3).save(config)
    code, _, err = cli("features", openface_csv, "--config", config, "--out", tmp_path / "f.csv")
    assert code == 2 and "also an input" in err and FeatureConfig.load(config).k == 3
    assert not (tmp_path / "f.csv").exists()
    link = tmp_path / "link.csv"
    link.symlink_to(tmp_path / "elsewhere.csv")
    code, _, err = cli("features", openface_csv, "--out", link, "--force")
    assert code == 2 and "symbolic link" in err and not (tmp_path / "elsewhere.csv").exists()
    code, _, _ = cli("features", openface_csv, "--out", out, "--force")
    assert code == 0 and out.read_text().startswith("timestamp, face")


@pytest.mark.parametrize(
    ("text", "match"),
    [('{"k": -1}', "window sizes"), ("{nope", "not valid JSON"), ('{"k": "x"}', "integer")],
)
def test_features_command_refuses_bad_configs(cli, tmp_path, openface_csv, text, match):
    config = tmp_path / "config.json"
    config.write_text(text)
    code, _, err = cli("features", openface_csv, "--config", config)
    assert code == 2 and match in err and f"{config}:" in err
