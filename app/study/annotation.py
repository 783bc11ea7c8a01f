"""Frame-by-frame gesture annotation of a collected episode, without pygame (docs/annotate.md).

What an annotator marks: the onset and offset of each of the 7 gestures of the auxiliary task
and the sentiment of the reaction (positive or negative; a frame with neither is neutral).
Each of these 9 *tracks* is a per-frame on/off array; a toggle at frame ``f`` either opens an
interval there (it runs until the next marked frame or the end, until it is closed) or, inside
an interval, closes it at ``f`` (``f`` itself is off).

- :class:`Annotation`: the tracks, the current frame, playback speed and the undo stack;
- :func:`parse_script`: the key-script format of ``empathic annotate --script``;
- :func:`save_work` / :func:`load_work`: the autosave of one annotator (atomic, resumable);
- :func:`annotation_values` / :func:`write_annotations_csv`: the dataset's annotations.csv;
- :func:`cohen_kappa`, :func:`agreement`: inter-annotator agreement, frame-level;
- :func:`report_data`: gesture proportions (thesis Fig. A.5) and reward events around onsets
  (Fig. A.6).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.errors import CommandError
from app.outputs import write_text
from reaction.schema import ANNOTATION_COLUMNS, GESTURES

TRACKS: tuple[str, ...] = (*GESTURES, "positive", "negative")
"""What an annotator toggles: the 7 gestures and the two sentiments (neutral = neither)."""

SPEEDS: tuple[float, ...] = (0.25, 0.5, 1.0, 1.5, 2.0)
WORK_FORMAT = "empathic-annotation-work/1"
ANNOTATOR_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
MAX_UNDO = 10_000

# key name (pygame.key.name spelling) -> action. The window and the key script share it.
KEYS: dict[str, str] = {
    "1": "toggle:smile",
    "2": "toggle:pout",
    "3": "toggle:eyebrow_raise",
    "4": "toggle:eyebrow_frown",
    "5": "toggle:head_nod",
    "6": "toggle:head_shake",
    "7": "toggle:eye_roll",
    "p": "toggle:positive",
    "n": "toggle:negative",
    "space": "play",
    "right": "step:1",
    "left": "step:-1",
    "up": "step:10",
    "down": "step:-10",
    "page down": "step:100",
    "page up": "step:-100",
    "home": "seek:start",
    "end": "seek:end",
    "]": "speed:up",
    "[": "speed:down",
    "u": "undo",
    "escape": "quit",
}
LEGEND: tuple[tuple[str, str], ...] = (
    ("1-7", "smile pout brow-raise brow-frown nod shake eye-roll"),
    ("P / N", "positive / negative sentiment (neither = neutral)"),
    ("Space", "play / pause"),
    ("Left Right", "1 frame"),
    ("Up Down", "10 frames"),
    ("PgUp PgDn", "100 frames"),
    ("Home End", "start / end"),
    ("[ ]", "speed 0.25x - 2x"),
    ("U", "undo"),
    ("Esc", "save and quit"),
)


def check_annotator(name: str) -> str:
    if not isinstance(name, str) or not ANNOTATOR_RE.fullmatch(name) or ".." in name:
        raise CommandError(
            "--annotator",
            f"{name!r} is not an annotator name (letters, digits, '_', '-', '.', at most 64)",
        )
    return name


@dataclass
class Annotation:
    """One annotator's marks on one episode of ``n`` frames."""

    n: int
    tracks: dict[str, np.ndarray] = field(default_factory=dict)
    frame: int = 0
    speed: float = 1.0
    playing: bool = False
    undo_stack: list[tuple[str, int, np.ndarray]] = field(default_factory=list)

    def __post_init__(self) -> None:
        for name in TRACKS:
            self.tracks.setdefault(name, np.zeros(self.n, dtype=bool))

    # --- marking ---------------------------------------------------------------------------------

    def toggle(self, track: str, frame: int | None = None) -> None:
        """Open an interval of ``track`` at ``frame`` (to the next marked frame or the end), or
        close the interval that holds it there."""
        f = self.frame if frame is None else frame
        on = self.tracks[track]
        if not 0 <= f < self.n:
            return
        if on[f]:
            end = f + _run_length(on[f:], True)
            old = on[f:end].copy()
            on[f:end] = False
        else:
            end = f + _run_length(on[f:], False)
            old = on[f:end].copy()
            on[f:end] = True
        self.undo_stack.append((track, f, old))
        del self.undo_stack[:-MAX_UNDO]

    def undo(self) -> bool:
        if not self.undo_stack:
            return False
        track, f, old = self.undo_stack.pop()
        self.tracks[track][f : f + len(old)] = old
        self.frame = f
        return True

    def intervals(self, track: str) -> list[tuple[int, int]]:
        """``[(onset, offset), ...]`` of ``track``, offsets exclusive."""
        return runs(self.tracks[track])

    # --- playback --------------------------------------------------------------------------------

    def seek(self, frame: int) -> None:
        self.frame = max(0, min(self.n - 1, int(frame)))

    def apply(self, action: str) -> bool:
        """Do ``action`` (a value of :data:`KEYS`); returns whether the marks changed."""
        kind, _, arg = action.partition(":")
        if kind == "toggle":
            self.toggle(arg)
            return True
        if kind == "undo":
            return self.undo()
        if kind == "play":
            self.playing = not self.playing
        elif kind == "step":
            self.playing = False
            self.seek(self.frame + int(arg))
        elif kind == "seek":
            self.seek(0 if arg == "start" else self.n - 1)
        elif kind == "speed":
            i = SPEEDS.index(self.speed) + (1 if arg == "up" else -1)
            self.speed = SPEEDS[max(0, min(len(SPEEDS) - 1, i))]
        return False

    def values(self) -> np.ndarray:
        """(n, 10) 0/1 values in ANNOTATION_COLUMNS order."""
        return annotation_values(self.tracks, self.n)


def _run_length(a: np.ndarray, value: bool) -> int:
    other = np.flatnonzero(a != value)
    return int(other[0]) if len(other) else len(a)


def runs(on: np.ndarray) -> list[tuple[int, int]]:
    """The ``[start, end)`` runs of True in a bool array."""
    d = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def annotation_values(tracks: dict[str, np.ndarray], n: int) -> np.ndarray:
    out = np.zeros((n, len(ANNOTATION_COLUMNS)))
    for i, name in enumerate(GESTURES):
        out[:, i] = tracks[name]
    pos, neg = tracks["positive"], tracks["negative"]
    out[:, len(GESTURES)] = pos
    out[:, len(GESTURES) + 1] = neg
    out[:, len(GESTURES) + 2] = ~(pos | neg)
    return out


def tracks_from_values(values: np.ndarray) -> dict[str, np.ndarray]:
    """The tracks of an annotations.csv's values (ANNOTATION_COLUMNS order)."""
    v = np.asarray(values) > 0.5
    tracks = {name: v[:, i].copy() for i, name in enumerate(GESTURES)}
    tracks["positive"] = v[:, len(GESTURES)].copy()
    tracks["negative"] = v[:, len(GESTURES) + 1].copy()
    return tracks


# --- the key script ------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScriptLine:
    line: int
    frame: int | None  # seek here first (None: stay)
    seconds: float | None  # or here, seconds after the first frame
    keys: tuple[str, ...]
    wait: float = 0.0  # `wait S`: pause S seconds of wall time


def parse_script(text: str, where: str | os.PathLike[str]) -> list[ScriptLine]:
    """Parse a key script. One command per line (``#`` starts a comment)::

        f120 1          at frame 120 (0-based) press 1 (smile on/off)
        4.5s 1 p        at 4.5 s after the first frame press 1 then p
        . right right   at the current frame, press right twice
        wait 0.2        pause 0.2 s of wall time (to watch a setup, or a test's kill)

    Keys are spelt as in :data:`KEYS` (``space``, ``left``, ``page down`` as ``page_down``).
    Raises CommandError naming the file and line."""
    out: list[ScriptLine] = []
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue

        def bad(what: str, n: int = n) -> CommandError:
            return CommandError(f"{os.fspath(where)}, line {n}", what)

        head, *rest = line.split()
        if head == "wait":
            if len(rest) != 1:
                raise bad("'wait' takes one number of seconds")
            try:
                s = float(rest[0])
            except ValueError:
                raise bad(f"{rest[0]!r} is not a number of seconds") from None
            if not (math.isfinite(s) and 0 <= s <= 60):
                raise bad("a wait must be 0 to 60 seconds")
            out.append(ScriptLine(n, None, None, (), s))
            continue
        frame = seconds = None
        if re.fullmatch(r"f\d{1,9}", head):
            frame = int(head[1:])
        elif re.fullmatch(r"\d{1,7}(\.\d+)?s", head):
            seconds = float(head[:-1])
        elif head != ".":
            raise bad(f"{head!r} is not a position (fN, SECONDSs or '.') nor 'wait'")
        if not rest:
            raise bad("no key after the position")
        keys = tuple(k.replace("_", " ") for k in rest)
        for k in keys:
            if k not in KEYS:
                raise bad(f"unknown key {k!r} (keys: {', '.join(sorted(KEYS))})")
        out.append(ScriptLine(n, frame, seconds, keys))
    return out


def script_digest(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def script_frame(line: ScriptLine, timestamps: np.ndarray, where: str) -> int | None:
    """The frame a script line seeks to (None: stay); refuses one past the episode."""
    n = len(timestamps)
    if line.frame is not None:
        if line.frame >= n:
            raise CommandError(f"{where}, line {line.line}", f"frame {line.frame} >= {n} frames")
        return line.frame
    if line.seconds is not None:
        t = timestamps[0] + line.seconds
        i = int(np.searchsorted(timestamps, t - 1e-9))
        if i >= n:
            raise CommandError(f"{where}, line {line.line}", f"{line.seconds:g} s is past the end")
        return i
    return None


# --- the autosave --------------------------------------------------------------------------------


def save_work(path: Path, ann: Annotation, meta: dict[str, Any]) -> None:
    """Write the annotator's work atomically (tracks as intervals, position, script progress)."""
    doc = {
        "format": WORK_FORMAT,
        **meta,
        "frames": ann.n,
        "frame": ann.frame,
        "speed": ann.speed,
        "tracks": {name: [list(r) for r in ann.intervals(name)] for name in TRACKS},
        "undo": [[t, f, runs(old), len(old)] for t, f, old in ann.undo_stack[-200:]],
    }
    write_text(path, json.dumps(doc, indent=1) + "\n")


def load_work(path: Path, n: int) -> tuple[Annotation, dict[str, Any]]:
    """An autosave back (CommandError naming the file when it is not one of ``n`` frames)."""

    def bad(what: str) -> CommandError:
        return CommandError(path, what)

    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise bad(f"not an annotation work file ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != WORK_FORMAT:
        raise bad(f"not an annotation work file (format {WORK_FORMAT})")
    if doc.get("frames") != n:
        raise bad(f"made for {doc.get('frames')!r} frames; this episode has {n}")
    ann = Annotation(n)
    try:
        for name in TRACKS:
            for a, b in doc["tracks"][name]:
                if not (isinstance(a, int) and isinstance(b, int) and 0 <= a < b <= n):
                    raise bad(f"track {name}: interval {[a, b]} outside 0..{n}")
                ann.tracks[name][a:b] = True
        for t, f, rr, length in doc.get("undo", []):
            old = np.zeros(int(length), dtype=bool)
            for a, b in rr:
                old[a:b] = True
            if t not in TRACKS or not 0 <= f <= n - len(old):
                raise bad("a damaged undo entry")
            ann.undo_stack.append((t, int(f), old))
        ann.seek(int(doc.get("frame", 0)))
        speed = doc.get("speed", 1.0)
        ann.speed = speed if speed in SPEEDS else 1.0
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, CommandError):
            raise
        raise bad(f"a damaged annotation work file ({type(e).__name__}: {e})") from None
    return ann, doc


# --- annotations.csv -----------------------------------------------------------------------------


def write_annotations_csv(path: Path, timestamps: np.ndarray, values: np.ndarray) -> None:
    """The dataset's annotations.csv, in the format (and with the writer) of docs/dataset.md."""
    from reaction.dataset import write_annotations

    write_annotations(Path(path), timestamps, ANNOTATION_COLUMNS, values)


# --- agreement -----------------------------------------------------------------------------------


def cohen_kappa(a: np.ndarray, b: np.ndarray) -> float:
    """Cohen's kappa of two binary per-frame labellings (1 when they agree on everything,
    including both constant; NaN never)."""
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if len(a) != len(b):
        raise ValueError("labellings of different lengths")
    if len(a) == 0:
        return 1.0
    po = float(np.mean(a == b))
    pa, pb = float(a.mean()), float(b.mean())
    pe = pa * pb + (1 - pa) * (1 - pb)
    if pe >= 1.0:
        return 1.0 if po == 1.0 else 0.0
    return (po - pe) / (1 - pe)


def agreement(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """Per annotation column, Cohen's kappa of two (n, 10) value arrays."""
    return {name: cohen_kappa(a[:, i], b[:, i]) for i, name in enumerate(ANNOTATION_COLUMNS)}


# --- the report ----------------------------------------------------------------------------------


def report_data(
    episodes: Iterable[tuple[np.ndarray, np.ndarray, Sequence[tuple[float, float]]]],
    window: float = 3.0,
    bin_seconds: float = 0.25,
) -> dict[str, Any]:
    """From ``(frame timestamps (camera clock), values (n, 10), reward events [(camera time,
    reward)])`` per episode: the share of frames showing each gesture, the onsets per gesture,
    and the histogram of non-zero reward events relative to each gesture onset (event time
    minus onset, within +-``window`` s)."""
    frames = 0
    shown = np.zeros(len(GESTURES))
    onsets = np.zeros(len(GESTURES), dtype=int)
    edges = np.arange(-window, window + bin_seconds / 2, bin_seconds)
    hist = np.zeros(len(edges) - 1, dtype=int)
    episodes_n = 0
    for stamps, values, events in episodes:
        episodes_n += 1
        frames += len(stamps)
        shown += values[:, : len(GESTURES)].sum(axis=0)
        times = np.array([t for t, r in events if r != 0], dtype=float)
        for g in range(len(GESTURES)):
            for start, _end in runs(values[:, g] > 0.5):
                onsets[g] += 1
                if len(times):
                    d = times - stamps[start]
                    d = d[(d >= -window) & (d < window)]
                    hist += np.histogram(d, bins=edges)[0]
    share = shown / frames if frames else shown
    return {
        "episodes": episodes_n,
        "frames": frames,
        "proportion": {g: float(share[i]) for i, g in enumerate(GESTURES)},
        "onsets": {g: int(onsets[i]) for i, g in enumerate(GESTURES)},
        "events_around_onsets": {
            "bin_edges": [round(float(e), 6) for e in edges],
            "counts": hist.tolist(),
            "window_seconds": window,
        },
    }


MARKER = "episode.json"  # in a store episode's annotation folder: which episode it holds
MARKER_FORMAT = "empathic-annotations/1"


def read_marker(folder: Path) -> dict[str, Any] | None:
    """A store episode annotation folder's ``episode.json``, or None when it has none."""
    from reaction.jsonfile import read_json

    path = Path(folder) / MARKER
    if not path.exists():
        return None
    doc = read_json(path)
    if not isinstance(doc, dict) or doc.get("format") != MARKER_FORMAT:
        raise CommandError(path, f"not an annotation folder's {MARKER} ({MARKER_FORMAT})")
    if not isinstance(doc.get("episode_id"), int) or not isinstance(doc.get("pid"), str):
        raise CommandError(path, "episode_id (a number) and pid (text) are needed")
    return doc
