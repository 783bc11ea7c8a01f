"""The stage-1 dataset layout: one folder per participant, one per episode watched.

See docs/dataset.md for the format. In short::

    DATASET/
      dataset.json                  format, how it was made, participant ids
      P01/
        participant.json            id, episodes, survey answers, (simulated: its parameters)
        episode_1/
          frames.csv                OpenFace 2.x CSV, camera clock
          timeline.json             what was on screen when (game clock + clock offset)
          annotations.csv           optional: per-frame gesture annotations (aux task)

Data recorded with the study rig and data brought from elsewhere (OpenFace CSVs plus an event
log turned into timeline.json) share this layout, so everything downstream reads one format.
Every file is written atomically and the dataset index is rewritten after each episode, so an
interrupted run leaves a smaller dataset marked incomplete, never a corrupt one.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from reaction.openface import OpenFaceError, read_openface, write_openface
from reaction.schema import FrameStream
from reaction.timeline import REWARD_CLASSES, Timeline, TimelineError

DATASET_FORMAT = "empathic-dataset/1"
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class DatasetError(ValueError):
    """A dataset folder that does not follow the layout, with the path at fault."""


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing") from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON (line {e.lineno}: {e.msg})") from None


# --- annotations ---------------------------------------------------------------------------------


def write_annotations(
    path: Path, timestamps: np.ndarray, names: Sequence[str], values: np.ndarray
) -> None:
    lines = [", ".join(["timestamp", *names])]
    for t, row in zip(timestamps, values, strict=True):
        lines.append(", ".join([f"{t:.6f}", *(f"{v:g}" for v in row)]))
    _atomic_text(path, "\n".join(lines) + "\n")


def read_annotations(path: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(names, timestamps (N,), values (N, A)) of an annotations.csv."""
    text = path.read_text().splitlines()
    if not text:
        raise DatasetError(f"{path}: empty")
    header = [h.strip() for h in text[0].split(",")]
    if header[0] != "timestamp":
        raise DatasetError(f"{path}, line 1: the first column must be 'timestamp'")
    rows = []
    for n, line in enumerate(text[1:], start=2):
        if not line.strip():
            continue
        parts = line.split(",")
        if len(parts) != len(header):
            raise DatasetError(f"{path}, line {n}: {len(parts)} fields, expected {len(header)}")
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise DatasetError(f"{path}, line {n}: a value is not a number") from None
    arr = np.array(rows, dtype=np.float64).reshape(len(rows), len(header))
    return header[1:], arr[:, 0], arr[:, 1:]


# --- reading -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeRef:
    """One episode a participant watched: where its files are, loaded on demand."""

    participant: str
    name: str
    path: Path

    @property
    def frames_path(self) -> Path:
        return self.path / "frames.csv"

    @property
    def timeline_path(self) -> Path:
        return self.path / "timeline.json"

    @property
    def annotations_path(self) -> Path:
        return self.path / "annotations.csv"

    def frames(self) -> FrameStream:
        return read_openface(self.frames_path)

    def timeline(self) -> Timeline:
        return Timeline.load(self.timeline_path)

    def annotations(self) -> tuple[list[str], np.ndarray] | None:
        """(names, (N, A) values) or None when the episode is not annotated."""
        if not self.annotations_path.exists():
            return None
        names, _, values = read_annotations(self.annotations_path)
        return names, values


@dataclass(frozen=True)
class Participant:
    id: str
    episodes: tuple[str, ...]
    meta: dict[str, Any] = field(default_factory=dict)


class Dataset:
    """A stage-1 dataset on disk. ``Dataset.open(path)`` checks the layout (cheaply: it does not
    read the frame files; :func:`check_dataset` does)."""

    def __init__(self, root: Path, info: dict[str, Any], participants: list[Participant]):
        self.root, self.info, self.participants = root, info, participants

    @classmethod
    def open(cls, root: str | Path) -> Dataset:
        root = Path(root)
        if not root.is_dir():
            raise DatasetError(f"{root}: not a folder")
        info = _read_json(root / "dataset.json")
        if not isinstance(info, dict) or info.get("format") != DATASET_FORMAT:
            found = info.get("format") if isinstance(info, dict) else None
            raise DatasetError(
                f"{root / 'dataset.json'}: format is {found!r}, expected {DATASET_FORMAT!r}"
            )
        ids = info.get("participants")
        if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
            raise DatasetError(f"{root / 'dataset.json'}: 'participants' must be a list of ids")
        participants = []
        for pid in ids:
            meta = _read_json(root / pid / "participant.json")
            episodes = meta.get("episodes") if isinstance(meta, dict) else None
            if not isinstance(episodes, list) or not all(isinstance(e, str) for e in episodes):
                raise DatasetError(
                    f"{root / pid / 'participant.json'}: 'episodes' must be a list of names"
                )
            for e in episodes:
                for name in ("frames.csv", "timeline.json"):
                    if not (root / pid / e / name).is_file():
                        raise DatasetError(f"{root / pid / e / name}: missing")
            participants.append(Participant(pid, tuple(episodes), meta))
        return cls(root, info, participants)

    def participant(self, pid: str) -> Participant:
        for p in self.participants:
            if p.id == pid:
                return p
        raise KeyError(f"no participant {pid!r} in {self.root}")

    def episodes(self, participant: str | None = None) -> list[EpisodeRef]:
        out = []
        for p in self.participants:
            if participant is None or p.id == participant:
                out.extend(EpisodeRef(p.id, e, self.root / p.id / e) for e in p.episodes)
        return out

    @property
    def complete(self) -> bool:
        return bool(self.info.get("complete", False))

    def fingerprint(self) -> str:
        """A short hash of the index and participant files: tells whether a model's training
        dataset is this one (frames are not hashed: that would read gigabytes)."""
        h = hashlib.sha256((self.root / "dataset.json").read_bytes())
        for p in self.participants:
            h.update((self.root / p.id / "participant.json").read_bytes())
            for e in p.episodes:
                h.update((self.root / p.id / e / "timeline.json").read_bytes())
        return h.hexdigest()[:16]


# --- writing -------------------------------------------------------------------------------------


class DatasetWriter:
    """Writes a dataset episode by episode; the index is valid after every episode."""

    def __init__(self, root: str | Path, info: dict[str, Any], overwrite: bool = False):
        self.root = Path(root)
        if self.root.exists() and any(self.root.iterdir()) and not overwrite:
            raise DatasetError(f"{self.root}: exists and is not empty (choose another folder)")
        self.root.mkdir(parents=True, exist_ok=True)
        self.info = {
            "format": DATASET_FORMAT,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "complete": False,
            **info,
            "participants": [],
        }
        self._meta: dict[str, dict[str, Any]] = {}
        self._write_index()

    def add_participant(self, pid: str, meta: dict[str, Any] | None = None) -> None:
        if not _ID.match(pid):
            raise DatasetError(f"participant id {pid!r}: use letters, digits, '_', '-', '.'")
        if pid in self._meta:
            raise DatasetError(f"participant {pid!r} added twice")
        (self.root / pid).mkdir(exist_ok=True)
        self._meta[pid] = {"id": pid, "episodes": [], **(meta or {})}
        self._write_participant(pid)
        self.info["participants"].append(pid)
        self._write_index()

    def add_episode(
        self,
        pid: str,
        name: str,
        frames: FrameStream,
        timeline: Timeline,
        annotations: tuple[Sequence[str], np.ndarray] | None = None,
    ) -> EpisodeRef:
        if pid not in self._meta:
            raise DatasetError(f"add participant {pid!r} before its episodes")
        if not _ID.match(name):
            raise DatasetError(f"episode name {name!r}: use letters, digits, '_', '-', '.'")
        folder = self.root / pid / name
        folder.mkdir(exist_ok=True)
        write_openface(frames, folder / "frames.csv")
        timeline.save(folder / "timeline.json")
        if annotations is not None:
            names, values = annotations
            if len(values) != len(frames):
                raise DatasetError(
                    f"{folder}: {len(values)} annotation rows for {len(frames)} frames"
                )
            write_annotations(folder / "annotations.csv", frames.timestamp, names, values)
        self._meta[pid]["episodes"].append(name)
        self._write_participant(pid)
        return EpisodeRef(pid, name, folder)

    def close(self) -> None:
        self.info["complete"] = True
        self._write_index()

    def _write_participant(self, pid: str) -> None:
        _atomic_text(self.root / pid / "participant.json", json.dumps(self._meta[pid], indent=2))

    def _write_index(self) -> None:
        _atomic_text(self.root / "dataset.json", json.dumps(self.info, indent=2) + "\n")


# --- checking ------------------------------------------------------------------------------------


@dataclass
class EpisodeSummary:
    participant: str
    name: str
    frames: int
    face_lost: int
    nan_frames: int
    duration: float
    events: tuple[int, int, int]  # per reward class (-5, -1, +6)
    clock_offset: float
    annotated: bool


@dataclass
class DatasetReport:
    root: Path
    complete: bool
    episodes: list[EpisodeSummary]
    problems: list[str]

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def participants(self) -> int:
        return len({e.participant for e in self.episodes})

    def totals(self) -> dict[str, Any]:
        frames = sum(e.frames for e in self.episodes)
        lost = sum(e.face_lost for e in self.episodes)
        events = np.sum([e.events for e in self.episodes], axis=0) if self.episodes else [0] * 3
        return {
            "participants": self.participants,
            "episodes": len(self.episodes),
            "frames": frames,
            "hours": sum(e.duration for e in self.episodes) / 3600,
            "events": {f"{REWARD_CLASSES[c]:+g}": int(events[c]) for c in range(3)},
            "face_lost_ratio": lost / frames if frames else 0.0,
            "annotated_episodes": sum(e.annotated for e in self.episodes),
        }


def check_dataset(root: str | Path, progress=None) -> DatasetReport:
    """Read every file of a dataset and report its summary and every problem found.

    ``progress`` wraps the episode iterator (e.g. tqdm) on long datasets."""
    try:
        dataset = Dataset.open(root)
    except DatasetError as e:
        return DatasetReport(Path(root), False, [], [str(e)])
    problems: list[str] = []
    if not dataset.complete:
        problems.append(f"{dataset.root}: marked incomplete (an interrupted run?)")
    summaries = []
    episodes = dataset.episodes()
    for ref in progress(episodes) if progress else episodes:
        try:
            frames = ref.frames()
            timeline = ref.timeline()
        except (OpenFaceError, TimelineError) as e:
            problems.append(str(e))
            continue
        events = [0, 0, 0]
        for ev in timeline.events():
            try:
                events[ev.label] += 1
            except ValueError as e:
                problems.append(f"{ref.timeline_path}: step {ev.step + 1}: {e}")
        annotated = False
        if ref.annotations_path.exists():
            try:
                _, _, values = read_annotations(ref.annotations_path)
                if len(values) != len(frames):
                    problems.append(
                        f"{ref.annotations_path}: {len(values)} rows for {len(frames)} frames"
                    )
                annotated = True
            except DatasetError as e:
                problems.append(str(e))
        if len(frames):
            first, last = (
                timeline.start + timeline.clock_offset,
                timeline.end + timeline.clock_offset,
            )
            if frames.timestamp[0] > first or frames.timestamp[-1] < last:
                problems.append(
                    f"{ref.path}: the frames (camera {frames.timestamp[0]:.2f}-"
                    f"{frames.timestamp[-1]:.2f} s) do not cover the episode (camera"
                    f" {first:.2f}-{last:.2f} s with clock_offset {timeline.clock_offset:g})"
                )
        else:
            problems.append(f"{ref.frames_path}: no frames")
        summaries.append(EpisodeSummary(
            ref.participant, ref.name, len(frames), frames.n_face_lost, frames.n_nan_frames,
            frames.duration, tuple(events), timeline.clock_offset, annotated))  # fmt: skip
    return DatasetReport(dataset.root, dataset.complete, summaries, problems)
