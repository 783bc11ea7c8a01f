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

Participant ids and episode names name folders inside the dataset: they are checked
(letters, digits, ``_-.``, no ``..``) wherever a dataset is opened, so nothing outside it is
ever read or written.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from reaction.fileio import write_atomically
from reaction.jsonfile import JSONFileError, read_json
from reaction.openface import OpenFaceError, read_openface, write_openface
from reaction.schema import ANNOTATION_COLUMNS, FrameStream
from reaction.timeline import REWARD_CLASSES, Timeline, TimelineError

DATASET_FORMAT = "empathic-dataset/1"
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
_VOLATILE_KEYS = frozenset({"created", "modified", "updated", "complete"})
"""Keys of dataset.json / participant.json that say when or how far, not what: left out of
the content fingerprints."""
MIN_EPISODES_SPLIT = 2  # one episode per participant is held out, the rest trains
MIN_EPISODES_FOLDS = 3  # cross-validation also needs a validation episode


class DatasetError(ValueError):
    """A dataset folder that does not follow the layout, with the path at fault."""


def name_problem(name: Any, what: str) -> str | None:
    """Why ``name`` cannot be a participant id or episode name (None if it can): it names a
    folder inside the dataset, so it must be a plain name, never a path."""
    if not isinstance(name, str):
        return f"{what} {name!r} is not a string"
    if not _ID.match(name) or ".." in name:
        return (
            f"{what} {name!r}: use at most 128 letters, digits, '_', '-', '.' starting with a"
            " letter or digit, without '..' (it names a folder inside the dataset)"
        )
    return None


def reaction_params_problem(meta: Any) -> str | None:
    """Why a participant file's ``reaction_params`` (a simulated participant's drawn
    parameters) cannot be used to redraw its reactions (None if it can, or if it has none).
    Only the seed is read back (the rest is compared with what the seed redraws), and numpy
    seeds with a non-negative integer only."""
    if not isinstance(meta, dict) or "reaction_params" not in meta:
        return None
    params = meta["reaction_params"]
    if params is None:
        return None
    if not isinstance(params, dict):
        return f"'reaction_params' must be an object, got {type(params).__name__}"
    seed = params.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        return f"'reaction_params'.'seed' must be an integer >= 0, got {seed!r}"
    return None


def _file_problem(path: Path) -> str | None:
    if path.is_file():
        return None
    if path.exists() or path.is_symlink():
        return f"{path}: not a regular file"
    return f"{path}: missing"


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _size(path: Path) -> int | None:
    try:
        return path.stat().st_size
    except OSError:
        return None


# --- annotations ---------------------------------------------------------------------------------


def write_annotations(
    path: Path, timestamps: np.ndarray, names: Sequence[str], values: np.ndarray
) -> None:
    """Write an annotations.csv (columns ANNOTATION_COLUMNS, values 0/1) atomically."""
    _check_annotations(path, list(names), np.asarray(values, dtype=np.float64))
    lines = [", ".join(["timestamp", *names])]
    for t, row in zip(timestamps, values, strict=True):
        lines.append(", ".join([f"{t:.6f}", *(f"{v:g}" for v in row)]))
    write_atomically(path, ("\n".join(lines) + "\n").encode())


def _check_annotations(path: Path, names: list[str], values: np.ndarray) -> None:
    if tuple(names) != ANNOTATION_COLUMNS:
        raise DatasetError(
            f"{path}: annotation columns are {', '.join(names) or 'none'};"
            f" expected {', '.join(ANNOTATION_COLUMNS)}"
        )
    bad = ~((values == 0) | (values == 1))
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise DatasetError(
            f"{path}: line {row + 2}, column {names[col]}: {values[row, col]:g} is not 0 or 1"
        )


def read_annotations(path: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(names, timestamps (N,), values (N, A)) of an annotations.csv.

    The columns must be ``timestamp`` and ANNOTATION_COLUMNS; every value 0 or 1 (a NaN or a
    2 would become a training target); timestamps finite. Raises DatasetError naming the
    file and line."""
    path = Path(path)
    if path.exists() and not path.is_file():  # a FIFO would block the read for ever
        raise DatasetError(f"{path}: not a regular file (a folder, FIFO, socket or device)")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise DatasetError(f"{path}: cannot read ({e.strerror or e})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise DatasetError(f"{path}, line {line}: not UTF-8 text") from None
    lines = [line.rstrip("\r") for line in text.split("\n")]
    if not text.strip():
        raise DatasetError(f"{path}: empty")
    header = [h.strip() for h in lines[0].split(",")]
    if header[0] != "timestamp":
        raise DatasetError(f"{path}, line 1: the first column must be 'timestamp'")
    names = header[1:]
    _check_annotations(path, names, np.zeros((0, len(names))))
    rows = []
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        parts = line.split(",")
        if len(parts) != len(header):
            raise DatasetError(f"{path}, line {n}: {len(parts)} fields, expected {len(header)}")
        try:
            row = [float(p) for p in parts]
        except ValueError:
            raise DatasetError(f"{path}, line {n}: a value is not a number") from None
        if not np.isfinite(row[0]):
            raise DatasetError(f"{path}, line {n}: the timestamp is not a finite number")
        for col, v in enumerate(row[1:], start=1):
            if v != 0.0 and v != 1.0:
                raise DatasetError(
                    f"{path}, line {n}, column {header[col]}: {parts[col].strip()!r} is not 0 or 1"
                )
        rows.append(row)
    arr = np.array(rows, dtype=np.float64).reshape(len(rows), len(header))
    return names, arr[:, 0], arr[:, 1:]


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
        if not (self.annotations_path.exists() or self.annotations_path.is_symlink()):
            return None
        names, _, values = read_annotations(self.annotations_path)
        return names, values


@dataclass(frozen=True)
class Participant:
    id: str
    episodes: tuple[str, ...]
    meta: dict[str, Any] = field(default_factory=dict)


def _read_index(root: Path) -> dict[str, Any]:
    """dataset.json, or DatasetError when ``root`` cannot be read as a dataset at all."""
    if not root.is_dir():
        what = "does not exist" if not root.exists() else "is not a folder"
        raise DatasetError(f"{root}: {what} (a dataset is a folder with a dataset.json)")
    index = root / "dataset.json"
    try:
        info = read_json(index, "dataset index")
    except JSONFileError as e:
        raise DatasetError(str(e)) from None
    if not isinstance(info, dict) or info.get("format") != DATASET_FORMAT:
        found = info.get("format") if isinstance(info, dict) else None
        raise DatasetError(f"{index}: format is {found!r}, expected {DATASET_FORMAT!r}")
    return info


@dataclass
class _Layout:
    """What the index and participant files say, with every problem found on the way."""

    participants: list[Participant] = field(default_factory=list)
    listed: dict[str, int] = field(default_factory=dict)  # episodes each participant lists
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def _scan(root: Path, info: dict[str, Any]) -> _Layout:
    """Check the layout without reading frames or timelines: ids, participant files, that each
    episode's files exist. Every problem is collected; nothing outside ``root`` is opened."""
    out = _Layout()
    index = root / "dataset.json"
    ids = info.get("participants")
    if not isinstance(ids, list):
        out.problems.append(f"{index}: 'participants' must be a list of participant ids")
        return out
    seen: set[str] = set()
    for n, pid in enumerate(ids):
        bad = name_problem(pid, "participant id")
        if bad:
            out.problems.append(f"{index}: participants[{n}]: {bad}")
            continue
        if pid in seen:
            out.problems.append(f"{index}: participant {pid!r} is listed twice")
            continue
        seen.add(pid)
        folder = root / pid
        meta_path = folder / "participant.json"
        try:
            meta = read_json(meta_path, "participant file")
        except JSONFileError as e:
            out.problems.append(str(e))
            continue
        episodes = meta.get("episodes") if isinstance(meta, dict) else None
        if not isinstance(episodes, list):
            out.problems.append(f"{meta_path}: 'episodes' must be a list of episode names")
            continue
        if meta.get("id", pid) != pid:
            out.warnings.append(f"{meta_path}: id {meta['id']!r} is not its folder's, {pid!r}")
        good, names = [], set()
        for e in episodes:
            bad = name_problem(e, "episode name")
            if bad:
                out.problems.append(f"{meta_path}: {bad}")
                continue
            if e in names:
                out.problems.append(f"{meta_path}: episode {e!r} is listed twice")
                continue
            names.add(e)
            missing = [
                p for f in ("frames.csv", "timeline.json") if (p := _file_problem(folder / e / f))
            ]
            out.problems.extend(missing)
            if not missing:
                good.append(e)
        out.listed[pid] = len(names)
        out.participants.append(Participant(pid, tuple(good), meta))
    return out


class Dataset:
    """A stage-1 dataset on disk. ``Dataset.open(path)`` checks the layout (cheaply: it does not
    read the frame files; :func:`check_dataset` does)."""

    def __init__(self, root: Path, info: dict[str, Any], participants: list[Participant]):
        self.root, self.info, self.participants = root, info, participants

    @classmethod
    def open(cls, root: str | Path) -> Dataset:
        """Open a dataset; DatasetError names the first problem of its layout (unsafe or
        duplicate ids, unreadable participant files, missing episode files)."""
        root = Path(root)
        info = _read_index(root)
        layout = _scan(root, info)
        if layout.problems:
            more = len(layout.problems) - 1
            raise DatasetError(
                layout.problems[0]
                + (f" (and {more} more: `dataset check` lists every problem)" if more else "")
            )
        return cls(root, info, layout.participants)

    def participant(self, pid: str) -> Participant:
        for p in self.participants:
            if p.id == pid:
                return p
        raise DatasetError(f"{self.root}: no participant {pid!r}")

    def episodes(self, participant: str | None = None) -> list[EpisodeRef]:
        out = []
        for p in self.participants:
            if participant is None or p.id == participant:
                out.extend(EpisodeRef(p.id, e, self.root / p.id / e) for e in p.episodes)
        return out

    @property
    def complete(self) -> bool:
        return self.info.get("complete", False) is True

    def participant_fingerprint(self, pid: str) -> str:
        """A short hash of one participant's content: its id, participant.json (without
        timestamps), and per episode its name, timeline and the sizes of frames.csv and
        annotations.csv. Adding, removing or changing other participants leaves it alone;
        formatting (key order, indentation) does not count. Frames are not hashed: that would
        read gigabytes; their size stands in for them."""
        p = self.participant(pid)
        episodes = []
        for name in p.episodes:
            ref = EpisodeRef(pid, name, self.root / pid / name)
            try:
                timeline = read_json(ref.timeline_path, "timeline")
            except JSONFileError as e:
                raise DatasetError(str(e)) from None
            episodes.append({
                "name": name, "timeline": timeline, "frames_bytes": _size(ref.frames_path),
                "annotations_bytes": _size(ref.annotations_path),
            })  # fmt: skip
        meta = {k: v for k, v in p.meta.items() if k not in _VOLATILE_KEYS}
        content = {"id": pid, "meta": meta, "episodes": episodes}
        return hashlib.sha256(_canonical(content)).hexdigest()[:16]

    def fingerprint(self) -> str:
        """A short hash of the dataset's content: its participants in order, each by
        :meth:`participant_fingerprint`. When or by what the dataset was written (dataset.json's
        ``created``, ``name``, ``generator``, ``complete``) is not content and does not count,
        so the same data written again has the same fingerprint."""
        content = {
            "format": DATASET_FORMAT,
            "participants": [[p.id, self.participant_fingerprint(p.id)] for p in self.participants],
        }
        return hashlib.sha256(_canonical(content)).hexdigest()[:16]


# --- writing -------------------------------------------------------------------------------------


def enclosing_dataset(path: str | Path) -> Path | None:
    """The dataset folder that ``path`` lies inside (not ``path`` itself), if any."""
    p = Path(path).resolve()
    for parent in p.parents:
        if (parent / "dataset.json").is_file():
            return parent
    return None


class DatasetWriter:
    """Writes a dataset episode by episode; the index is valid after every episode.

    ``root`` must be absent or an empty folder (``overwrite`` allows a non-empty one), never a
    symbolic link or a folder inside another dataset. Every file is written atomically and is
    never written through a symbolic link."""

    def __init__(self, root: str | Path, info: dict[str, Any], overwrite: bool = False):
        self.root = Path(root)
        if self.root.is_symlink() or (self.root.exists() and not self.root.is_dir()):
            raise DatasetError(f"{self.root}: not a folder (a file or a symbolic link)")
        if self.root.exists() and any(self.root.iterdir()) and not overwrite:
            raise DatasetError(f"{self.root}: exists and is not empty (choose another folder)")
        outer = enclosing_dataset(self.root)
        if outer is not None:
            raise DatasetError(f"{self.root}: lies inside the dataset {outer}")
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

    def _folder(self, path: Path) -> Path:
        if path.is_symlink() or (path.exists() and not path.is_dir()):
            raise DatasetError(f"{path}: not a folder (a file or a symbolic link)")
        path.mkdir(exist_ok=True)
        return path

    def add_participant(self, pid: str, meta: dict[str, Any] | None = None) -> None:
        bad = name_problem(pid, "participant id")
        if bad:
            raise DatasetError(bad)
        if pid in self._meta:
            raise DatasetError(f"participant {pid!r} added twice")
        self._folder(self.root / pid)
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
        bad = name_problem(name, "episode name")
        if bad:
            raise DatasetError(bad)
        if name in self._meta[pid]["episodes"]:
            raise DatasetError(f"episode {name!r} of {pid!r} added twice")
        folder = self.root / pid / name
        if annotations is not None:  # checked before anything is written
            names, values = annotations
            if len(values) != len(frames):
                raise DatasetError(
                    f"{folder}: {len(values)} annotation rows for {len(frames)} frames"
                )
            _check_annotations(folder / "annotations.csv", list(names), np.asarray(values))
        self._folder(folder)
        write_openface(frames, folder / "frames.csv")
        timeline.save(folder / "timeline.json")
        if annotations is not None:
            names, values = annotations
            write_annotations(folder / "annotations.csv", frames.timestamp, names, values)
        self._meta[pid]["episodes"].append(name)
        self._write_participant(pid)
        return EpisodeRef(pid, name, folder)

    def close(self) -> None:
        self.info["complete"] = True
        self._write_index()

    def _write_participant(self, pid: str) -> None:
        text = json.dumps(self._meta[pid], indent=2) + "\n"
        write_atomically(self.root / pid / "participant.json", text.encode())

    def _write_index(self) -> None:
        write_atomically(
            self.root / "dataset.json", (json.dumps(self.info, indent=2) + "\n").encode()
        )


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
    """What :func:`check_dataset` found. ``problems`` are errors (what ``train`` would refuse
    or get wrong); ``warnings`` cost some data but not correctness; ``unreadable`` is set when
    the folder cannot be read as a dataset at all (then there is nothing else)."""

    root: Path
    complete: bool
    episodes: list[EpisodeSummary]
    problems: list[str]
    warnings: list[str] = field(default_factory=list)
    unreadable: str | None = None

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


def check_dataset(
    root: str | Path, progress: Callable[[Iterable[EpisodeRef]], Iterable[EpisodeRef]] | None = None
) -> DatasetReport:
    """Read every file of a dataset and report its summary and every problem found (one
    broken file never hides the others). Never raises for a dataset's content.

    ``progress`` wraps the episode iterator (e.g. tqdm) on long datasets."""
    root = Path(root)
    try:
        info = _read_index(root)
    except DatasetError as e:
        return DatasetReport(root, False, [], [str(e)], unreadable=str(e))
    layout = _scan(root, info)
    problems, warnings = layout.problems, layout.warnings
    index = root / "dataset.json"
    complete = info.get("complete", False)
    if not isinstance(complete, bool):
        problems.append(f"{index}: 'complete' must be true or false, got {complete!r}")
        complete = False
    elif not complete:
        problems.append(f"{index}: marked incomplete (an interrupted run?)")
    if isinstance(info.get("participants"), list) and not info["participants"]:
        problems.append(f"{index}: no participants (an empty dataset)")
    for pid, n in layout.listed.items():
        where = root / pid / "participant.json"
        if n < MIN_EPISODES_SPLIT:
            problems.append(
                f"{where}: {n} episode(s); train needs at least {MIN_EPISODES_SPLIT} per"
                " participant (one is held out for the final evaluation)"
            )
        elif n < MIN_EPISODES_FOLDS:
            warnings.append(
                f"{where}: {n} episodes; cross-validation (search, train --cv) needs"
                f" {MIN_EPISODES_FOLDS} per participant"
            )
    for p in layout.participants:
        # not a layout problem (training never reads it): only the ideal observer does
        bad = reaction_params_problem(p.meta)
        if bad:
            problems.append(f"{root / p.id / 'participant.json'}: {bad}")
    summaries = []
    episodes = [ref for p in layout.participants for ref in _refs(root, p)]
    for ref in progress(episodes) if progress else episodes:
        summary = _check_episode(ref, problems, warnings)
        if summary is not None:
            summaries.append(summary)
    annotated = sum(e.annotated for e in summaries)
    if 0 < annotated < len(summaries):
        warnings.append(
            f"{root}: {annotated} of {len(summaries)} episodes are annotated; train uses the"
            " auxiliary task only when all are"
        )
    return DatasetReport(root, complete, summaries, problems, warnings)


def _refs(root: Path, p: Participant) -> list[EpisodeRef]:
    return [EpisodeRef(p.id, e, root / p.id / e) for e in p.episodes]


def _check_episode(
    ref: EpisodeRef, problems: list[str], warnings: list[str]
) -> EpisodeSummary | None:
    frames: FrameStream | None = None
    timeline: Timeline | None = None
    try:
        frames = ref.frames()
    except OpenFaceError as e:
        problems.append(str(e))
    except OSError as e:
        problems.append(f"{ref.frames_path}: cannot read ({e.strerror or e})")
    try:
        timeline = ref.timeline()
    except TimelineError as e:
        problems.append(str(e))
    annotated = False
    if ref.annotations_path.exists() or ref.annotations_path.is_symlink():
        try:
            _, stamps, _ = read_annotations(ref.annotations_path)
            annotated = True
        except DatasetError as e:
            problems.append(str(e))
        else:
            if frames is not None and len(stamps) != len(frames):
                problems.append(
                    f"{ref.annotations_path}: {len(stamps)} rows for {len(frames)} frames"
                )
            elif frames is not None and len(stamps):
                apart = np.abs(stamps - frames.timestamp)
                if apart.max() > 1e-3:
                    row = int(np.argmax(apart > 1e-3))
                    problems.append(
                        f"{ref.annotations_path}: line {row + 2}: timestamp {stamps[row]:g} is"
                        f" not that of frame {row + 1} ({frames.timestamp[row]:g})"
                    )
    if frames is None or timeline is None:
        return None
    events = [0, 0, 0]
    evs = timeline.events()
    for ev in evs:
        events[ev.label] += 1
    if not evs:
        warnings.append(f"{ref.timeline_path}: no reward events (the episode gives no windows)")
    if not len(frames):
        problems.append(f"{ref.frames_path}: no frames")
    elif frames.n_face_lost == len(frames):
        problems.append(
            f"{ref.frames_path}: the face was never tracked (success = 0 in all {len(frames)}"
            " frames): the episode gives no windows"
        )
    else:
        _check_coverage(ref, frames, timeline, problems, warnings)
    return EpisodeSummary(
        ref.participant, ref.name, len(frames), frames.n_face_lost, frames.n_nan_frames,
        frames.duration, (events[0], events[1], events[2]), timeline.clock_offset, annotated,
    )  # fmt: skip


def _check_coverage(
    ref: EpisodeRef,
    frames: FrameStream,
    timeline: Timeline,
    problems: list[str],
    warnings: list[str],
) -> None:
    """Frames must cover the episode on the camera clock. An event whose step interval holds
    no frame loses all its windows, one partly outside the frames some: a warning with counts
    while some events keep theirs, a problem when none does (a wrong clock_offset?)."""
    ts, offset = frames.timestamp, timeline.clock_offset
    first, last = float(ts[0]), float(ts[-1])
    start, end = timeline.start + offset, timeline.end + offset
    if first <= start and last >= end:
        return
    evs = timeline.events()
    lost = partial = 0
    for ev in evs:
        lo = np.searchsorted(ts, ev.t + offset, side="left")
        hi = np.searchsorted(ts, ev.end + offset, side="left")
        if hi <= lo:
            lost += 1
        elif ev.t + offset < first or ev.end + offset > last:
            partial += 1
    where = (
        f"{ref.path}: the frames (camera {first:.2f}-{last:.2f} s) do not cover the episode"
        f" (camera {start:.2f}-{end:.2f} s with clock_offset {offset:g})"
    )
    if evs and lost == len(evs):
        problems.append(f"{where}: none of its {len(evs)} reward events has a frame")
    else:
        warnings.append(
            f"{where}: {lost} of {len(evs)} reward events have no frame and lose their"
            f" windows, {partial} lose some"
        )
