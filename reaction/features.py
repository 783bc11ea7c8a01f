"""The EMPATHIC reaction features: head motion (54 per frame) and facial action units (35).

Per raw frame (thesis 4.2.2, appendix A.3.1):

- head motion: pitch (pose_Rx) and yaw (pose_Ry) minus a baseline pose (the mean of the first
  ``baseline_frames`` tracked frames; while fewer have been seen, the mean of those so far, so
  that a live stream needs no warm-up); nod = pitch minus the mean of a ring of its last
  ``history`` values, shake likewise from yaw; the ring starts filled with zeros (the baseline
  pose), as the original's did. The 54 features are
  ``[10 nod^2, 10 shake^2, Re rfft(last 50 nod) (26), Re rfft(last 50 shake) (26)]``; before
  the first tracked frame they are 0.
- FAU: the 18 AU presences then the 17 AU intensities (the order the original network reads).

Then every feature is max-pooled over ``pool_size`` consecutive frames, and the intensities are
binarised (>= ``binarize_threshold`` -> 1). Pooling is computed for every raw frame (a sliding
window ending at that frame), which is what a live stream can produce frame by frame; offline
windows take every ``pool_stride``-th pooled frame. The batch path (:func:`extract`) and the
streaming path (:class:`StreamingExtractor`) share the arithmetic and give identical numbers.

Lost faces: a frame whose face was not tracked contributes no AU values (its pooled window
takes the max over the tracked frames only, and holds the last pooled value when none was
tracked) and holds the last tracked head pose. Every pooled frame carries ``face``, the share of
tracked frames in its pool, and every window its ``face_ratio``, so that windows where the face
was mostly lost can be left out rather than read as a neutral face.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from reaction.configs import config_from_dict
from reaction.fileio import write_atomically
from reaction.jsonfile import read_json
from reaction.schema import AU_C_COLUMNS, AU_R_COLUMNS, Frame, FrameStream

N_FAU = len(AU_C_COLUMNS) + len(AU_R_COLUMNS)  # 35
FAU_NAMES: tuple[str, ...] = AU_C_COLUMNS + AU_R_COLUMNS

# Upper bounds on the sizes a config may ask for: the batch path allocates (frames x history)
# arrays, so an unchecked value from a file could ask for gigabytes before anything fails.
_MAX_FRAMES_SETTING = 1000  # about 33 s at 30 fps; the thesis uses at most 50
_REAL_FIELDS = ("head_scale", "binarize_threshold", "min_face_ratio")


class FeatureConfigError(ValueError):
    """A feature config that cannot be used; the message says which field and why."""


class FramesEvictedError(ValueError):
    """A :class:`StreamingExtractor` was asked about frames it no longer keeps."""


@dataclass(frozen=True)
class FeatureConfig:
    """Everything that decides what the mapping sees. Saved with every model and dataset."""

    baseline_frames: int = 25
    history: int = 50  # frames in the nod/shake means and the rfft
    head_scale: float = 10.0  # the factor on nod^2 and shake^2
    pool_size: int = 5
    pool_stride: int = 5  # raw frames between consecutive frames of a window
    binarize_threshold: float | None = 1.0  # AU intensity -> 0/1; None keeps intensities
    k: int = 0  # pooled frames before the event frame
    l: int = 12  # pooled frames after the event frame
    min_face_ratio: float = 0.5  # windows with fewer tracked frames are not used

    def __post_init__(self) -> None:
        # Values come from JSON files too: check types before comparing anything.
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "binarize_threshold" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int | float):
                ok = False  # bool is an int to Python, never a size or a scale here
            elif f.name in _REAL_FIELDS:
                ok = math.isfinite(value)
            else:
                ok = isinstance(value, int)
            if not ok:
                kind = "a finite number" if f.name in _REAL_FIELDS else "an integer"
                raise FeatureConfigError(f"FeatureConfig.{f.name} must be {kind}, got {value!r}")
        for name in ("baseline_frames", "history", "pool_size", "pool_stride"):
            if getattr(self, name) < 1:
                raise FeatureConfigError(
                    f"FeatureConfig.{name} must be >= 1, got {getattr(self, name)}"
                )
        if self.k < 0 or self.l < 0:
            raise FeatureConfigError(f"window sizes must be >= 0, got k={self.k}, l={self.l}")
        for name in ("history", "pool_size", "pool_stride", "k", "l"):
            if getattr(self, name) > _MAX_FRAMES_SETTING:
                raise FeatureConfigError(
                    f"FeatureConfig.{name} = {getattr(self, name)} is more than"
                    f" {_MAX_FRAMES_SETTING} frames"
                )
        if not 0.0 <= self.min_face_ratio <= 1.0:
            raise FeatureConfigError(f"min_face_ratio must be in [0, 1], got {self.min_face_ratio}")

    @property
    def window(self) -> int:
        """Pooled frames per window (k + 1 + l)."""
        return self.k + 1 + self.l

    @property
    def window_ends(self) -> np.ndarray:
        """Offsets from a window's anchor frame to the last raw frame of each of its pools."""
        return self.pool_size - 1 + self.pool_stride * np.arange(-self.k, self.l + 1)

    @property
    def n_head(self) -> int:
        return 2 + 2 * (self.history // 2 + 1)

    @property
    def span_frames(self) -> tuple[int, int]:
        """Raw frames a window covers before and after its anchor frame."""
        return self.k * self.pool_stride, self.l * self.pool_stride + self.pool_size - 1

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FeatureConfig:
        """A config from a dict (a JSON object); raises FeatureConfigError for unknown keys,
        wrong types or values out of range."""
        try:
            return config_from_dict(cls, data, "feature config")
        except FeatureConfigError:
            raise
        except (TypeError, ValueError) as e:  # config_from_dict's refusals are bare ones
            raise FeatureConfigError(str(e)) from None

    def save(self, path: str | Path) -> None:
        """Write the config as JSON, atomically (a temporary file beside it, then a rename)."""
        write_atomically(Path(path), (json.dumps(self.to_dict(), indent=2) + "\n").encode())

    @classmethod
    def load(cls, path: str | Path) -> FeatureConfig:
        """Read a config saved by :meth:`save`; every failure is a ValueError subclass whose
        message starts with the file."""
        data = read_json(path, "feature config")
        try:
            return cls.from_dict(data)
        except FeatureConfigError as e:
            raise FeatureConfigError(f"{path}: {e}") from None


@dataclass(frozen=True, eq=False)
class Features:
    """Pooled features for every raw frame (a sliding pool ending at that frame).

    A complete recording: it satisfies :class:`reaction.events.FeatureSource` as a source to
    which nothing more will arrive.
    """

    timestamp: np.ndarray  # (N,)
    fau: np.ndarray  # (N, 35): AU presences then (binarised) intensities
    head: np.ndarray  # (N, 54)
    face: np.ndarray  # (N,) share of tracked frames in the pool
    config: FeatureConfig

    def __len__(self) -> int:
        return len(self.timestamp)

    def with_window(self, k: int, l: int) -> Features:
        """The same per-frame features read with other window sizes (no recomputation)."""
        config = replace(self.config, k=k, l=l)
        return Features(self.timestamp, self.fau, self.head, self.face, config)

    # --- the FeatureSource interface (see reaction.events) ---

    @property
    def frames_seen(self) -> int:
        return len(self.timestamp)

    @property
    def first_kept(self) -> int:
        return 0  # a batch keeps every frame

    @property
    def complete(self) -> bool:
        return True

    def frame_index_at(self, t: float) -> int | None:
        """The index of the first frame at or after camera time ``t``; None if none is."""
        i = int(np.searchsorted(self.timestamp, t, side="left"))
        return None if i >= len(self.timestamp) else i

    def window(self, anchor: int) -> Window | None:
        """The window whose event frame pools raw frames [anchor, anchor + pool_size), or None
        when the stream does not cover it."""
        c = self.config
        ends = anchor + c.window_ends
        if ends[0] < c.pool_size - 1 or ends[-1] >= len(self):
            return None
        return Window(
            self.fau[ends],
            self.head[ends],
            float(self.face[ends].mean()),
            float(self.timestamp[anchor]),
        )


@dataclass(frozen=True, eq=False)
class Window:
    """The network's input around one event: (W, 35) FAU and (W, 54) head motion."""

    fau: np.ndarray
    head: np.ndarray
    face_ratio: float
    timestamp: float  # of the anchor frame


# --- the shared arithmetic ---------------------------------------------------------------------
# Both paths call these on (M, history) arrays - M rows in batch, one row live - so the
# floating-point operations, and so the results, are the same.


def _deviation(hist: np.ndarray) -> np.ndarray:
    """The last value of each row minus the row's mean over all ``history`` slots (slots not
    filled yet hold 0, the baseline pose: the original's zero-padded ring buffer)."""
    return hist[:, -1] - hist.sum(axis=1) / hist.shape[1]


def _head_features(
    nod: np.ndarray,
    shake: np.ndarray,
    nod_hist: np.ndarray,
    shake_hist: np.ndarray,
    config: FeatureConfig,
) -> np.ndarray:
    out = np.empty((len(nod), config.n_head))
    half = config.history // 2 + 1
    out[:, 0] = config.head_scale * nod**2
    out[:, 1] = config.head_scale * shake**2
    out[:, 2 : 2 + half] = np.fft.rfft(nod_hist, axis=1).real
    out[:, 2 + half :] = np.fft.rfft(shake_hist, axis=1).real
    return out


def _fau_raw(au_c: np.ndarray, au_r: np.ndarray, valid: np.ndarray) -> np.ndarray:
    x = np.concatenate([au_c, au_r], axis=1)
    return np.where(valid[:, None], x, np.nan)


def _binarize(fau: np.ndarray, config: FeatureConfig) -> np.ndarray:
    if config.binarize_threshold is None:
        return fau
    out = fau.copy()
    r = slice(len(AU_C_COLUMNS), None)
    out[:, r] = (fau[:, r] >= config.binarize_threshold).astype(np.float64)
    return out


# --- batch -------------------------------------------------------------------------------------


def _histories(values: np.ndarray, first: int, size: int) -> np.ndarray:
    """(N, size) rows: row i holds values[first .. i] (at most ``size``) right-aligned, zeros
    before; rows before ``first`` are all zero."""
    n = len(values)
    v = values.copy()
    v[:first] = 0.0
    padded = np.concatenate([np.zeros(size - 1), v])
    return np.ascontiguousarray(np.lib.stride_tricks.sliding_window_view(padded, size)[:n])


def _baselines(x: np.ndarray, valid: np.ndarray, n_base: int) -> np.ndarray:
    """Per frame: the mean of the tracked values so far, frozen once ``n_base`` were seen
    (added left to right, as the live path does)."""
    out = np.zeros(len(x))
    total = 0.0
    for count, i in enumerate(np.nonzero(valid)[0][:n_base], start=1):
        total += float(x[i])
        out[i:] = total / count
    return out


def extract(stream: FrameStream, config: FeatureConfig | None = None) -> Features:
    """Features of a whole recording."""
    config = config or FeatureConfig()
    n, h = len(stream), config.history
    valid = stream.valid
    head = np.zeros((n, config.n_head))
    if valid.any():
        first = int(np.argmax(valid))  # head motion starts at the first tracked frame
        # lost frames hold the last tracked pose
        pitch, yaw = (_forward_fill(stream.pose[:, j], valid) for j in (3, 4))
        p = pitch - _baselines(stream.pose[:, 3], valid, config.baseline_frames)
        y = yaw - _baselines(stream.pose[:, 4], valid, config.baseline_frames)
        nod = _deviation(_histories(p, first, h))
        shake = _deviation(_histories(y, first, h))
        nod[:first] = shake[:first] = 0.0
        head = _head_features(
            nod, shake, _histories(nod, first, h), _histories(shake, first, h), config
        )
        head[:first] = 0.0
    fau = _fau_raw(stream.au_c, stream.au_r, valid)
    pooled_fau, face = _pool_fau(fau, valid, config.pool_size)
    pooled_head = _pool_max(head, config.pool_size)
    return Features(
        stream.timestamp.copy(), _binarize(pooled_fau, config), pooled_head, face, config
    )


def _push(row: np.ndarray, value: float) -> np.ndarray:
    """Shift a (1, history) ring left by one and put ``value`` last."""
    row[0, :-1] = row[0, 1:]
    row[0, -1] = value
    return row


def _forward_fill(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    idx = np.where(valid, np.arange(len(x)), -1)
    np.maximum.accumulate(idx, out=idx)
    out = np.where(idx >= 0, x[np.maximum(idx, 0)], 0.0)
    return out


def _pool_max(x: np.ndarray, size: int) -> np.ndarray:
    if len(x) == 0:
        return x.copy()
    padded = np.concatenate([np.repeat(x[:1], size - 1, axis=0), x])
    return np.lib.stride_tricks.sliding_window_view(padded, size, axis=0).max(axis=-1)


def _pool_fau(fau: np.ndarray, valid: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    n = len(fau)
    if n == 0:
        return fau.copy(), np.zeros(0)
    padded = np.concatenate([np.full((size - 1, fau.shape[1]), np.nan), fau])
    win = np.lib.stride_tricks.sliding_window_view(padded, size, axis=0)  # (N, 35, size)
    any_valid = ~np.isnan(win).all(axis=-1)  # (N, 35)
    pooled = np.where(any_valid, np.max(np.where(np.isnan(win), -np.inf, win), axis=-1), np.nan)
    pooled = _hold_rows(pooled)
    vpad = np.concatenate([np.zeros(size - 1, dtype=bool), valid])
    tracked = np.lib.stride_tricks.sliding_window_view(vpad, size).sum(axis=1)
    face = tracked / np.minimum(np.arange(1, n + 1), size)  # the first pools are shorter
    return pooled, face


def _hold_rows(x: np.ndarray) -> np.ndarray:
    """Fill all-NaN rows with the previous row (zeros before the first tracked face)."""
    ok = ~np.isnan(x).any(axis=1)
    idx = np.where(ok, np.arange(len(x)), -1)
    np.maximum.accumulate(idx, out=idx)
    out = np.where((idx >= 0)[:, None], x[np.maximum(idx, 0)], 0.0)
    return out


# --- streaming ---------------------------------------------------------------------------------


class StreamingExtractor:
    """Frame-by-frame features for live use: ``push(frame)`` returns that frame's pooled
    features (the same numbers :func:`extract` gives for the frame). Keeps the last
    ``keep_frames`` frames so :meth:`window` can serve windows around recent events; older
    frames are evicted. Frame indices are absolute (0 = the first frame pushed) whatever was
    evicted. Call :meth:`close` when the stream has ended, so that events whose windows run
    past the end can be scored (see :class:`reaction.events.EventScorer`)."""

    def __init__(self, config: FeatureConfig | None = None, keep_frames: int = 900) -> None:
        self.config = config or FeatureConfig()
        c = self.config
        self._base_sum = [0.0, 0.0]
        self._base_n = 0
        self._last_pose: tuple[float, float] | None = None
        self._pitch = np.zeros((1, c.history))
        self._yaw = np.zeros((1, c.history))
        self._nod = np.zeros((1, c.history))
        self._shake = np.zeros((1, c.history))
        self._raw_fau: deque[np.ndarray] = deque(maxlen=c.pool_size)
        self._raw_valid: deque[bool] = deque(maxlen=c.pool_size)
        self._raw_head: deque[np.ndarray] = deque(maxlen=c.pool_size)
        self._held_fau = np.zeros(N_FAU)
        # enough raw frames for the windows of recent events
        self._keep = max(keep_frames, sum(c.span_frames) + c.pool_size + 1)
        self._t: deque[float] = deque(maxlen=self._keep)
        self._fau: deque[np.ndarray] = deque(maxlen=self._keep)
        self._head: deque[np.ndarray] = deque(maxlen=self._keep)
        self._face: deque[float] = deque(maxlen=self._keep)
        self._evicted_t = -math.inf  # timestamp of the newest evicted frame
        self.frames_seen = 0
        self.complete = False

    def push(self, frame: Frame) -> tuple[np.ndarray, np.ndarray, float]:
        """Add one raw frame; returns its pooled (fau, head, face)."""
        if self.complete:
            raise RuntimeError("push() after close(): the stream has ended")
        c = self.config
        pose = np.asarray(frame.pose, dtype=np.float64)
        au_c = np.asarray(frame.au_c, dtype=np.float64)
        au_r = np.asarray(frame.au_r, dtype=np.float64)
        valid = bool(frame.success) and bool(
            np.isfinite(pose).all() and np.isfinite(au_c).all() and np.isfinite(au_r).all()
        )
        if valid:
            self._last_pose = (float(pose[3]), float(pose[4]))
            if self._base_n < c.baseline_frames:
                self._base_sum[0] += self._last_pose[0]
                self._base_sum[1] += self._last_pose[1]
                self._base_n += 1

        head = np.zeros(c.n_head)
        if self._last_pose is not None:
            p = self._last_pose[0] - self._base_sum[0] / self._base_n
            y = self._last_pose[1] - self._base_sum[1] / self._base_n
            nod = _deviation(_push(self._pitch, p))
            shake = _deviation(_push(self._yaw, y))
            _push(self._nod, float(nod[0]))
            _push(self._shake, float(shake[0]))
            head = _head_features(nod, shake, self._nod, self._shake, c)[0]

        self._raw_fau.append(_fau_raw(au_c[None], au_r[None], np.array([valid]))[0])
        self._raw_valid.append(valid)
        self._raw_head.append(head)
        win = np.array(self._raw_fau)
        if np.isnan(win).all(axis=0).any():
            fau = self._held_fau  # no tracked frame in the pool: hold the last pooled value
        else:
            fau = np.max(np.where(np.isnan(win), -np.inf, win), axis=0)
            self._held_fau = fau
        fau = _binarize(fau[None], c)[0]
        pooled_head = np.array(self._raw_head).max(axis=0)
        face = sum(self._raw_valid) / len(self._raw_valid)
        if len(self._t) == self._keep:
            self._evicted_t = self._t[0]
        self._t.append(float(frame.timestamp))
        self._fau.append(fau)
        self._head.append(pooled_head)
        self._face.append(face)
        self.frames_seen += 1
        return fau, pooled_head, face

    def close(self) -> None:
        """Mark the end of the stream: no frame will follow."""
        self.complete = True

    @property
    def first_kept(self) -> int:
        """The absolute index of the oldest frame still buffered."""
        return self.frames_seen - len(self._t)

    def window(self, anchor: int) -> Window | None:
        """The window anchored at absolute raw frame ``anchor`` (0 = first frame pushed), if
        all its frames have arrived and are still buffered (the anchor frame included: its
        timestamp is the window's)."""
        c = self.config
        ends = anchor + c.window_ends
        first_kept = self.first_kept
        if min(anchor, ends[0]) < first_kept or ends[0] < c.pool_size - 1:
            return None
        if ends[-1] >= self.frames_seen:
            return None
        rel = ends - first_kept
        fau = np.array([self._fau[i] for i in rel])
        head = np.array([self._head[i] for i in rel])
        face = float(np.mean([self._face[i] for i in rel]))
        return Window(fau, head, face, self._t[anchor - first_kept])

    def timestamp_of(self, index: int) -> float | None:
        """The camera time of absolute raw frame ``index``, if it has arrived and is kept."""
        if not self.first_kept <= index < self.frames_seen:
            return None
        return self._t[index - self.first_kept]

    def frame_index_at(self, t: float) -> int | None:
        """The absolute index of the first frame at or after camera time ``t``; None while no
        such frame has arrived. Raises FramesEvictedError when that frame may have been
        evicted already (``t`` is not after the newest evicted frame's time)."""
        if t <= self._evicted_t:
            raise FramesEvictedError(
                f"camera time {t:.3f} s is no longer buffered (frames up to"
                f" {self._evicted_t:.3f} s were evicted; keep_frames={self._keep})"
            )
        if not self._t or t > self._t[-1]:
            return None  # the common live case, answered without building an array
        ts = np.fromiter(self._t, dtype=np.float64, count=len(self._t))
        return self.first_kept + int(np.searchsorted(ts, t, side="left"))


def head_feature_names(config: FeatureConfig | None = None) -> tuple[str, ...]:
    """Names of the head-motion features, in order."""
    config = config or FeatureConfig()
    half = config.history // 2 + 1
    return (
        "nod_energy",
        "shake_energy",
        *(f"nod_fft_{i}" for i in range(half)),
        *(f"shake_fft_{i}" for i in range(half)),
    )
