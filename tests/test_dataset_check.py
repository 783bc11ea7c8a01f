"""Hostile stage-1 datasets: ``dataset check`` names every problem in one run and never
crashes, and loading a dataset for ``train`` refuses what would train a broken model.

Each row of the tables corrupts, in one way, a fresh copy of a valid dataset made like the
session's ``tiny_dataset`` (4 simulated participants x 3 episodes of the behaviour agent) but
with episodes cut to their first steps and a 10 fps camera, so that 60 rows read in seconds.
Expectations: ``dataset check`` exits 1 (2 when the folder cannot be read as a dataset at
all) and prints the problem; where loading is what should refuse,
``app.offline.training.load_dataset`` raises a known error (the CLI prints it as one line, exit 2)
instead of handing garbage to training.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from app.bridges.timelines import episode_timeline
from app.errors import is_known_error
from app.offline.training import load_dataset
from reaction.dataset import Dataset, DatasetWriter, check_dataset
from reaction.features import FeatureConfig
from reaction.simulator import ANNOTATIONS, ReactionModel, SimulatedParticipant
from reaction.timeline import Timeline
from robotaxi.agents import MixedAgent
from robotaxi.env import RobotaxiEnv
from robotaxi.episode import rollout
from robotaxi.level import load_level

# --- corrupting a copy ---------------------------------------------------------------------------


def ep(root: Path, pid: str = "P01", name: str = "episode_1") -> Path:
    return root / pid / name


def edit_json(path: Path, change: Callable[[dict], object]) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def edit_csv(path: Path, change: Callable[[list[str], list[list[str]]], None]) -> None:
    """Change the fields of a CSV (header names, rows of stripped fields) and write it back."""
    lines = path.read_text().splitlines()
    header = [h.strip() for h in lines[0].split(",")]
    rows = [[f.strip() for f in line.split(",")] for line in lines[1:] if line.strip()]
    change(header, rows)
    path.write_text("\n".join(", ".join(r) for r in [header, *rows]) + "\n")


def set_frame_value(column: str, value: str, tracked_row: int = 40):
    """Set ``column`` in the ``tracked_row``-th tracked frame of P02/episode_1/frames.csv."""

    def corrupt(root: Path) -> None:
        def change(header, rows):
            tracked = [r for r in rows if r[header.index("success")] == "1"]
            tracked[tracked_row][header.index(column)] = value

        edit_csv(ep(root, "P02") / "frames.csv", change)

    return corrupt


def set_step(key: str, value, step: int = 5, where: tuple[str, str] = ("P03", "episode_2")):
    def corrupt(root: Path) -> None:
        edit_json(
            ep(root, *where) / "timeline.json", lambda d: d["steps"][step].update({key: value})
        )

    return corrupt


def set_timeline(change: Callable[[dict], object], where=("P03", "episode_2")):
    return lambda root: edit_json(ep(root, *where) / "timeline.json", change)


def set_index(change: Callable[[dict], object]):
    return lambda root: edit_json(root / "dataset.json", change)


def set_participant(change: Callable[[dict], object], pid: str = "P04"):
    return lambda root: edit_json(root / pid / "participant.json", change)


def set_annotation(value: str):
    def corrupt(root: Path) -> None:
        def change(header, rows):
            rows[100][header.index("smile")] = value

        edit_csv(ep(root, "P01", "episode_3") / "annotations.csv", change)

    return corrupt


def write_bytes(rel: str, data: bytes):
    return lambda root: (root / rel).write_bytes(data)


def remove(rel: str):
    return lambda root: (root / rel).unlink()


def replace_by_folder(rel: str):
    def corrupt(root: Path) -> None:
        (root / rel).unlink()
        (root / rel).mkdir()

    return corrupt


def never_tracked(root: Path) -> None:
    def change(header, rows):
        for r in rows:
            r[header.index("success")] = "0"

    edit_csv(ep(root, "P02", "episode_3") / "frames.csv", change)


def timestamps_go_back(root: Path) -> None:
    def change(header, rows):
        i = header.index("timestamp")
        rows[60][i] = rows[58][i]

    edit_csv(ep(root, "P02") / "frames.csv", change)


def one_episode(root: Path) -> None:
    edit_json(root / "P04" / "participant.json", lambda d: d.update(episodes=["episode_1"]))


def an_id_outside(pid: str):
    """List a participant whose id points outside the dataset, and put a valid-looking
    participant there (a copy of P01): it must never be read."""

    def corrupt(root: Path) -> None:
        target = (root / pid).resolve() if not Path(pid).is_absolute() else Path(pid)
        if not Path(pid).is_absolute():
            shutil.copytree(root / "P01", target)
        edit_json(root / "dataset.json", lambda d: d["participants"].append(pid))

    return corrupt


def drop_annotation_rows(root: Path) -> None:
    def change(header, rows):
        del rows[-10:]

    edit_csv(ep(root, "P01", "episode_2") / "annotations.csv", change)


def shift_clock(root: Path) -> None:
    # camera time = game time + offset: with this offset every event lies after the last frame
    edit_json(
        ep(root, "P01", "episode_1") / "timeline.json", lambda d: d.update(clock_offset=900.0)
    )


DEEP = b"[" * 100_000 + b"]" * 100_000
INFINITE_OFFSET = b'{"format": "empathic-timeline/1", "clock_offset": 1e999, "steps": []}'
NOT_UTF8 = b'{"format": "\xff\xfe"}'

# (id, corruption, text the problem must contain, loading for train must refuse it)
PROBLEMS: list[tuple[str, Callable[[Path], None], str, bool]] = [
    # frames.csv
    ("frames-missing", remove("P01/episode_2/frames.csv"), "episode_2/frames.csv: missing", True),
    ("frames-folder", replace_by_folder("P01/episode_2/frames.csv"), "not a regular file", True),
    ("frames-empty", write_bytes("P02/episode_1/frames.csv", b""), "empty file", True),
    (
        "frames-not-utf8",
        write_bytes("P02/episode_1/frames.csv", b"frame,\xff\n"),
        "not UTF-8",
        True,
    ),
    ("frames-not-a-number", set_frame_value("AU04_r", "x.5"), "'x.5' is not a number", True),
    ("au-intensity-99", set_frame_value("AU12_r", "99"), "99 is outside 0-5", True),
    ("au-presence-0.5", set_frame_value("AU12_c", "0.5"), "0.5 is not 0 or 1", True),
    ("confidence-7", set_frame_value("confidence", "7"), "'7' is outside 0-1", True),
    ("pose-1e308", set_frame_value("pose_Tx", "1e308"), "not a plausible head pose", True),
    ("timestamp-1e308", set_frame_value("timestamp", "1e308"), "not a plausible time", True),
    ("timestamp-inf", set_frame_value("timestamp", "inf"), "not a finite time", True),
    ("timestamps-go-back", timestamps_go_back, "timestamps must increase", True),
    ("face-never-tracked", never_tracked, "the face was never tracked", False),
    # timeline.json
    ("timeline-not-utf8", write_bytes("P03/episode_2/timeline.json", NOT_UTF8), "not UTF-8", True),
    ("timeline-deep", write_bytes("P03/episode_2/timeline.json", DEEP), "nested too deeply", True),
    (
        "timeline-not-json",
        write_bytes("P03/episode_2/timeline.json", b"{x"),
        "not valid JSON",
        True,
    ),
    ("timeline-a-list", write_bytes("P03/episode_2/timeline.json", b"[]"), "expected a JSON", True),
    (
        "no-clock-offset",
        set_timeline(lambda d: d.pop("clock_offset")),
        "'clock_offset' is missing",
        True,
    ),
    (
        "offset-a-string",
        set_timeline(lambda d: d.update(clock_offset="1.2")),
        "clock_offset must be a number, got a string",
        True,
    ),
    (
        "offset-infinite",
        write_bytes("P03/episode_2/timeline.json", INFINITE_OFFSET),
        "clock_offset must be a finite number",
        True,
    ),
    (
        "offset-absurd",
        set_timeline(lambda d: d.update(clock_offset=1e300)),
        "clock_offset 1e+300 is too large",
        True,
    ),
    ("steps-an-object", set_timeline(lambda d: d.update(steps={})), "steps must be a list", True),
    (
        "step-a-number",
        set_timeline(lambda d: d["steps"].__setitem__(3, 7)),
        "step 4 must be an object",
        True,
    ),
    ("t-a-string", set_step("t", "4.5"), "step 6: t must be a number, got a string", True),
    ("t-a-list", set_step("t", [4.5]), "step 6: t must be a number, got a list", True),
    ("t-missing", set_timeline(lambda d: d["steps"][5].pop("t")), "step 6: 't' is missing", True),
    (
        "reward-a-bool",
        set_step("reward", True),
        "step 6: reward must be a number, got true/false",
        True,
    ),
    (
        "reward-not-a-class",
        set_step("reward", 3),
        "reward 3 is not 0 or one of the reward classes",
        True,
    ),
    ("object-unknown", set_step("object", "dragon"), "unknown object 'dragon'", True),
    ("object-a-number", set_step("object", 5), "object must be a name or null", True),
    ("bounced-a-string", set_step("bounced", "no"), "bounced must be true or false", True),
    ("unknown-key", set_step("rewrad", 6), "unknown key(s) 'rewrad'", True),
    ("times-not-increasing", set_step("t", 0.1), "is not after the previous one", True),
    ("every-event-uncovered", shift_clock, "none of its", False),
    # annotations.csv
    ("annotation-nan", set_annotation("nan"), "column smile: 'nan' is not 0 or 1", True),
    ("annotation-2", set_annotation("2"), "column smile: '2' is not 0 or 1", True),
    (
        "annotation-columns",
        lambda r: edit_csv(
            ep(r, "P01", "episode_3") / "annotations.csv", lambda h, rows: h.__setitem__(1, "grin")
        ),
        "annotation columns are",
        True,
    ),
    ("annotation-rows", drop_annotation_rows, "rows for", False),
    (
        "annotation-not-utf8",
        write_bytes("P01/episode_3/annotations.csv", b"timestamp,\xff\n"),
        "not UTF-8",
        True,
    ),
    # participant.json
    ("participant-missing", remove("P04/participant.json"), "no such participant file", True),
    ("participant-not-utf8", write_bytes("P04/participant.json", NOT_UTF8), "not UTF-8", True),
    ("participant-deep", write_bytes("P04/participant.json", DEEP), "nested too deeply", True),
    (
        "episodes-a-string",
        set_participant(lambda d: d.update(episodes="episode_1")),
        "'episodes' must be a list",
        True,
    ),
    (
        "episode-a-number",
        set_participant(lambda d: d["episodes"].append(3)),
        "episode name 3 is not a string",
        True,
    ),
    (
        "episode-listed-twice",
        set_participant(lambda d: d["episodes"].append("episode_1")),
        "episode 'episode_1' is listed twice",
        True,
    ),
    (
        "episode-outside",
        set_participant(lambda d: d["episodes"].append("../../P01/episode_1")),
        "names a folder inside the dataset",
        True,
    ),
    ("one-episode", one_episode, "train needs at least 2 per participant", False),
    # dataset.json
    (
        "id-listed-twice",
        set_index(lambda d: d["participants"].append("P02")),
        "participant 'P02' is listed twice",
        True,
    ),
    ("id-dot-dot", an_id_outside("../outside"), "names a folder inside the dataset", True),
    ("id-absolute", an_id_outside("/etc"), "names a folder inside the dataset", True),
    (
        "id-a-number",
        set_index(lambda d: d["participants"].append(17)),
        "participant id 17 is not a string",
        True,
    ),
    (
        "participants-not-a-list",
        set_index(lambda d: d.update(participants="P01")),
        "'participants' must be a list",
        True,
    ),
    (
        "empty-dataset",
        set_index(lambda d: d.update(participants=[])),
        "no participants (an empty dataset)",
        False,
    ),
    ("incomplete", set_index(lambda d: d.update(complete=False)), "marked incomplete", False),
    (
        "complete-a-string",
        set_index(lambda d: d.update(complete="yes")),
        "'complete' must be true or false",
        False,
    ),
]

UNREADABLE: list[tuple[str, Callable[[Path], None], str]] = [
    ("index-missing", remove("dataset.json"), "no such dataset index"),
    ("index-not-utf8", write_bytes("dataset.json", NOT_UTF8), "not UTF-8"),
    ("index-deep", write_bytes("dataset.json", DEEP), "nested too deeply"),
    ("index-not-json", write_bytes("dataset.json", b"\x00\x01"), "not valid JSON"),
    ("index-a-list", write_bytes("dataset.json", b"[1, 2]"), "expected 'empathic-dataset/1'"),
    ("index-other-format", set_index(lambda d: d.update(format="other/2")), "format is 'other/2'"),
]


STEPS = 12  # per episode: a few reward events
FPS = 10.0  # a slow camera: a third of the frames to read per row, same checks


@pytest.fixture(scope="module")
def valid(tmp_path_factory) -> Path:
    """4 simulated participants x 3 short episodes, written by the dataset writer."""
    root = tmp_path_factory.mktemp("hostile") / "valid"
    level = load_level("8x8-blank")
    env, agent = RobotaxiEnv(level), MixedAgent(level)
    writer = DatasetWriter(root, {"name": "hostile-input base", "simulated": True})
    for k in range(4):
        pid = f"P{k + 1:02d}"
        person = SimulatedParticipant(ReactionModel(fps=FPS), seed=k, participant_id=pid)
        writer.add_participant(pid, {"simulated": True})
        for j in range(3):
            full = episode_timeline(rollout(env, agent, seed=10 * k + j), clock_offset=1.0 + j / 4)
            cut = full.steps[STEPS - 1].t
            tl = Timeline(
                full.steps[:STEPS],
                clock_offset=full.clock_offset,
                near_misses=[m for m in full.near_misses if m.t <= cut],
                info=full.info,
            )
            session = person.watch(tl, seed=j)
            frames, ann = session.frames, (ANNOTATIONS, session.annotations)
            writer.add_episode(pid, f"episode_{j + 1}", frames, tl, ann)
    writer.close()
    return root


@pytest.fixture
def copy(valid, tmp_path) -> Path:
    root = tmp_path / "dataset"
    shutil.copytree(valid, root)
    return root


def test_the_uncorrupted_copy_is_clean(copy, cli):
    code, out, _ = cli("dataset", "check", copy)
    assert code == 0 and out.rstrip().endswith("ok") and "warning" not in out
    report = check_dataset(copy)
    assert report.participants == 4 and all(sum(e.events) > 0 for e in report.episodes)


@pytest.mark.parametrize(
    ("corrupt", "problem", "load_refuses"),
    [row[1:] for row in PROBLEMS],
    ids=[row[0] for row in PROBLEMS],
)
def test_a_problem_is_named_and_train_gets_no_garbage(copy, cli, corrupt, problem, load_refuses):
    corrupt(copy)
    code, out, err = cli("dataset", "check", copy)
    assert code == 1, out + err
    assert problem in out
    listed = out.split("problem(s):")[1]
    assert problem in listed and "internal error" not in err
    # the other participants are still read and summarised
    if "participants" not in problem:
        assert "0 participants" not in out
    if load_refuses:
        with pytest.raises(Exception) as caught:
            load_dataset(copy, FeatureConfig())
        assert is_known_error(caught.value) and problem.split(":")[0] in str(caught.value)


@pytest.mark.parametrize(("corrupt", "problem"), [row[1:] for row in UNREADABLE],
                         ids=[row[0] for row in UNREADABLE])  # fmt: skip
def test_a_folder_that_is_not_a_dataset_exits_2(copy, cli, corrupt, problem):
    corrupt(copy)
    code, _, err = cli("dataset", "check", copy)
    assert code == 2 and problem in err and "dataset.json" in err
    assert err.startswith("empathic: error: ") and len(err.strip().splitlines()) == 1
    with pytest.raises(Exception) as caught:
        load_dataset(copy, FeatureConfig())
    assert is_known_error(caught.value)


def test_every_problem_is_reported_in_one_run(copy, cli):
    rows = {row[0]: row for row in PROBLEMS}
    chosen = ["frames-missing", "au-intensity-99", "no-clock-offset", "annotation-nan",
              "one-episode", "id-listed-twice", "id-dot-dot", "face-never-tracked"]  # fmt: skip
    for name in chosen:
        rows[name][1](copy)
    code, out, _ = cli("dataset", "check", copy)
    assert code == 1
    for name in chosen:
        assert rows[name][2] in out, name
    assert f"{len(chosen)} problem(s)" in out
    # a missing frames.csv hides nothing: every participant is still summarised
    assert "4 participants" in out
    report = check_dataset(copy)
    assert len(report.problems) == len(chosen) and report.participants == 4


def test_nothing_outside_the_dataset_is_read(copy, tmp_path):
    an_id_outside("../outside")(copy)
    (tmp_path / "outside" / "episode_1" / "frames.csv").write_text("never read\n")
    with pytest.raises(ValueError, match="names a folder inside the dataset"):
        Dataset.open(copy)
    report = check_dataset(copy)
    assert not any("never read" in p or "outside/episode_1" in p for p in report.problems)
    assert report.participants == 4


def drop_rows(root: Path, pid: str, name: str, keep: Callable[[float], bool]) -> None:
    """Drop frames (and their annotation rows) whose camera time fails ``keep``."""
    folder = ep(root, pid, name)
    gone: set[int] = set()

    def frames(header, rows):
        i = header.index("timestamp")
        gone.update(n for n, r in enumerate(rows) if not keep(float(r[i])))
        rows[:] = [r for n, r in enumerate(rows) if n not in gone]

    def annotations(header, rows):
        rows[:] = [r for n, r in enumerate(rows) if n not in gone]

    edit_csv(folder / "frames.csv", frames)
    edit_csv(folder / "annotations.csv", annotations)


def camera_starts_at_the_first_event(root: Path) -> None:
    tl = Timeline.load(ep(root) / "timeline.json")
    first = tl.events()[0].t + tl.clock_offset
    drop_rows(root, "P01", "episode_1", lambda t: t >= first + 0.1)


def camera_stops_before_the_end(root: Path) -> None:
    tl = Timeline.load(ep(root) / "timeline.json")
    end = tl.end + tl.clock_offset
    drop_rows(root, "P01", "episode_1", lambda t: t <= end - 0.02)  # less than a frame short


def no_rewards(timeline: dict) -> None:
    for step in timeline["steps"]:
        step.update(reward=0.0, object=None)


# (id, corruption, text the warning must contain)
WARNINGS: list[tuple[str, Callable[[Path], None], str]] = [
    ("camera-starts-late", camera_starts_at_the_first_event, "1 lose some"),
    ("camera-stops-early", camera_stops_before_the_end, "0 of "),
    ("two-episodes", set_participant(lambda d: d["episodes"].pop()), "cross-validation"),
    (
        "some-not-annotated",
        remove("P02/episode_2/annotations.csv"),
        "11 of 12 episodes are annotated",
    ),
    ("no-events", set_timeline(no_rewards), "no reward events"),
]


@pytest.mark.parametrize(("corrupt", "warning"), [row[1:] for row in WARNINGS],
                         ids=[row[0] for row in WARNINGS])  # fmt: skip
def test_what_costs_only_some_windows_is_a_warning(copy, cli, corrupt, warning):
    corrupt(copy)
    code, out, _ = cli("dataset", "check", copy)
    assert code == 0 and out.rstrip().endswith("ok"), out
    assert "warning(s):" in out and warning in out.split("warning(s):")[1]
    load_dataset(copy, FeatureConfig())  # and train reads it


def test_json_output_lists_problems_and_warnings(copy, cli):
    one_episode(copy)
    set_participant(lambda d: d["episodes"].pop(), pid="P03")(copy)
    code, out, _ = cli("dataset", "check", copy, "--json")
    report = json.loads(out)
    assert code == 1 and report["ok"] is False
    assert len(report["problems"]) == 1 and "P04" in report["problems"][0]
    assert len(report["warnings"]) == 1 and "P03" in report["warnings"][0]


def test_help_documents_the_exit_status(cli):
    code, out, _ = cli("dataset", "check", "--help")
    out = " ".join(out.split())
    assert code == 0
    assert "0 no problem" in out and "1 problems found" in out and "2 DIR cannot be read" in out
