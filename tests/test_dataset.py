"""The stage-1 dataset format: simulate-dataset, dataset check, the features command."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from app.cli import main
from reaction.dataset import Dataset, DatasetWriter, check_dataset
from reaction.schema import FrameStream
from reaction.timeline import Step, Timeline

SMALL = [
    "simulate-dataset",
    "--participants",
    "3",
    "--episodes",
    "2",
    "--pool",
    "3",
    "--seed",
    "11",
]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "small"
    assert main([*SMALL, str(root)]) == 0
    return root


def test_simulated_dataset_has_the_documented_layout(small):
    info = json.loads((small / "dataset.json").read_text())
    assert info["format"] == "empathic-dataset/1" and info["complete"] and info["simulated"]
    assert info["participants"] == ["P01", "P02", "P03"]
    assert info["generator"]["config"]["seed"] == 11
    assert "react_prob" in info["generator"]["reaction_model"]
    for pid in info["participants"]:
        meta = json.loads((small / pid / "participant.json").read_text())
        assert meta["episodes"] == ["episode_1", "episode_2"]
        assert len(set(meta["watched_pool"])) == 2
        for e in meta["episodes"]:
            for name in ("frames.csv", "timeline.json", "annotations.csv"):
                assert (small / pid / e / name).is_file()
    ds = Dataset.open(small)
    ref = ds.episodes("P02")[0]
    frames, timeline = ref.frames(), ref.timeline()
    assert len(timeline.steps) == 200 and timeline.clock_offset > 0
    assert frames.timestamp[-1] > timeline.end + timeline.clock_offset
    names, values = ref.annotations()
    assert len(names) == 10 and len(values) == len(frames)


def test_same_seed_same_dataset(small, tmp_path):
    again = tmp_path / "again"
    assert main([*SMALL, str(again)]) == 0
    for rel in ("P03/episode_2/frames.csv", "P01/episode_1/timeline.json"):
        assert (small / rel).read_bytes() == (again / rel).read_bytes()


def test_dataset_check_prints_the_summary(small, cli):
    code, out, _ = cli("dataset", "check", small)
    assert code == 0 and out.rstrip().endswith("ok")
    assert "3 participants, 6 episodes" in out
    assert "reward events:" in out and "face lost in" in out
    report = check_dataset(small)
    totals = report.totals()
    assert totals["frames"] == sum(e.frames for e in report.episodes)
    assert sum(totals["events"].values()) > 200
    code, out, _ = cli("dataset", "check", small, "--json")
    assert json.loads(out)["ok"] is True


def test_dataset_check_reports_broken_files(small, tmp_path, cli):
    broken = tmp_path / "broken"
    shutil.copytree(small, broken)
    csv = broken / "P01" / "episode_2" / "frames.csv"
    lines = csv.read_text().splitlines()
    lines[40] = lines[40].replace("0.", "x.", 1)
    csv.write_text("\n".join(lines) + "\n")
    (broken / "P02" / "episode_1" / "timeline.json").write_text("{not json")
    code, out, _ = cli("dataset", "check", broken)
    assert code == 1
    assert "2 problem(s)" in out
    assert "P01/episode_2/frames.csv, line 41" in out
    assert "timeline.json: not valid JSON" in out


def test_dataset_check_on_something_else(tmp_path, cli):
    code, out, _ = cli("dataset", "check", tmp_path)
    assert code == 1 and "dataset.json: missing" in out
    (tmp_path / "dataset.json").write_text(json.dumps({"format": "other/9"}))
    code, out, _ = cli("dataset", "check", tmp_path)
    assert code == 1 and "expected 'empathic-dataset/1'" in out


def test_an_interrupted_writer_leaves_a_readable_dataset_marked_incomplete(tmp_path):
    writer = DatasetWriter(tmp_path / "d", {"name": "x"})
    writer.add_participant("P01")
    n = 300
    frames = FrameStream(
        np.arange(n) / 30, np.ones(n, bool), np.zeros((n, 6)), np.zeros((n, 17)), np.zeros((n, 18))
    )
    tl = Timeline([Step(1.0), Step(2.0, 6.0, "passenger"), Step(3.0)], clock_offset=0.5)
    writer.add_episode("P01", "episode_1", frames, tl)
    # no close(): as if the process died here
    report = check_dataset(tmp_path / "d")
    assert len(report.episodes) == 1 and report.episodes[0].events == (0, 0, 1)
    assert not report.ok and "marked incomplete" in report.problems[0]
    with pytest.raises(ValueError, match="exists and is not empty"):
        DatasetWriter(tmp_path / "d", {})


def test_simulate_dataset_refuses_a_non_empty_folder(tmp_path, cli):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "keep.txt").write_text("mine")
    code, _, err = cli("simulate-dataset", "--participants", "1", tmp_path / "x")
    assert code == 2 and "not empty" in err
    code, _, err = cli("simulate-dataset", "--episodes", "9", tmp_path / "y")
    assert code == 2 and "pool of 6" in err


def test_features_command_summarises_a_real_recording(shared, tmp_path, cli):
    nod = shared("openface", "nod.csv")
    out_csv = tmp_path / "nod_features.csv"
    code, out, _ = cli("features", nod, "--out", out_csv)
    assert code == 0
    assert "25 frames" in out and "face lost: 5 frames" in out
    assert "nod/shake" in out and "most active action units" in out
    table = np.loadtxt(out_csv, delimiter=",", skiprows=1)
    assert table.shape == (25, 2 + 35 + 54)
    header = out_csv.read_text().splitlines()[0].split(", ")
    assert header[:3] == ["timestamp", "face", "AU01_c"] and header[-1] == "shake_fft_25"
    assert (tmp_path / "nod_features.config.json").is_file()


def test_features_command_on_a_bad_file(tmp_path, cli):
    bad = tmp_path / "bad.csv"
    bad.write_text("frame, timestamp, success\n1, 0.0, 1\n")
    code, _, err = cli("features", bad)
    assert code == 2 and "bad.csv, line 1: missing columns" in err
