"""Frames from a webcam or a video file, through OpenCV.

``cv2.VideoCapture`` never raises: a camera that is not there or a file it cannot decode gives a
capture whose ``isOpened()`` is False or whose first ``read()`` fails. :func:`open_video` checks
both and raises :class:`CaptureError` naming the device or the file, so that the command line
can print it as a known error.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

__all__ = ["CaptureError", "VideoInput", "open_video"]

DEFAULT_FPS = 30.0
"""Used when a file or camera does not say its frame rate (and OpenFace's usual webcam rate)."""


class CaptureError(ValueError):
    """A camera or video file that cannot be read: ``"camera 0: ..."`` or ``"<path>: ..."``."""


@contextlib.contextmanager
def _quiet_opencv() -> Iterator[None]:
    # OpenCV prints backend warnings to stderr when a camera index is absent; the CaptureError
    # says it better, once.
    logging = getattr(getattr(cv2, "utils", None), "logging", None)
    if logging is None:
        yield
        return
    old = logging.getLogLevel()
    logging.setLogLevel(logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        logging.setLogLevel(old)


class VideoInput:
    """An opened camera or video file whose first frame has been read. A context manager."""

    def __init__(self, capture: Any, name: str, is_camera: bool, first: np.ndarray) -> None:
        self._capture = capture
        self._first: np.ndarray | None = first
        self._opened_at = time.monotonic()
        self.name = name
        self.is_camera = is_camera
        fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
        # Some containers report 0 or absurd rates (1000 for variable-rate webm): fall back.
        self.fps: float = fps if 0.0 < fps <= 1000.0 and np.isfinite(fps) else DEFAULT_FPS
        self.size: tuple[int, int] = (int(first.shape[1]), int(first.shape[0]))
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.n_frames: int | None = None if is_camera or count <= 0 else count

    def frames(self) -> Iterator[tuple[int, float, np.ndarray]]:
        """(index from 0, timestamp in seconds, BGR uint8 image) until the input ends.

        A file's timestamp is ``index / fps`` (stable and reproducible, like OpenFace's
        ``timestamp`` column); a camera's is ``time.monotonic()`` since it was opened."""
        index = 0
        while True:
            if self._first is not None:
                image, self._first = self._first, None
            else:
                ok, image = self._capture.read()
                if not ok or image is None:
                    return
            stamp = time.monotonic() - self._opened_at if self.is_camera else index / self.fps
            yield index, stamp, _as_bgr(image)
            index += 1

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    def __enter__(self) -> VideoInput:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        kind = "camera" if self.is_camera else "file"
        return f"VideoInput({kind} {self.name!r}, {self.size[0]}x{self.size[1]}, {self.fps:g} fps)"


def _as_bgr(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


def _camera_index(spec: int | str | os.PathLike[str]) -> int | None:
    if isinstance(spec, bool):
        raise TypeError("a camera index or a video path, not a bool")
    if isinstance(spec, int):
        return spec
    if isinstance(spec, str) and spec.strip().isdigit():
        return int(spec.strip())
    return None


def open_video(spec: int | str | os.PathLike[str]) -> VideoInput:
    """A camera (an int or a string of digits: the device index) or a video file (a path).

    Raises CaptureError when the camera does not open or gives no frame, or when the file is
    missing, a folder, or not a video OpenCV can decode."""
    index = _camera_index(spec)
    if index is not None:
        name = f"camera {index}"
        with _quiet_opencv():
            capture = cv2.VideoCapture(index)
            if not capture.isOpened():
                capture.release()
                raise CaptureError(
                    f"{name}: no camera (cv2.VideoCapture({index}) did not open); "
                    "check the device index and that no other program holds the camera"
                )
            ok, first = capture.read()
        if not ok or first is None:
            capture.release()
            raise CaptureError(f"{name}: the camera opened but gave no frame")
        return VideoInput(capture, name, True, first)

    path = Path(os.fspath(spec))
    if not path.exists():
        raise CaptureError(f"{path}: no such file")
    if path.is_dir():
        raise CaptureError(f"{path}: a folder, not a video file")
    if not path.is_file():  # OpenCV would block on a FIFO for ever
        raise CaptureError(f"{path}: not a regular file (a FIFO, socket or device)")
    with _quiet_opencv():
        capture = cv2.VideoCapture(str(path))
        ok, first = capture.read() if capture.isOpened() else (False, None)
    if not ok or first is None:
        capture.release()
        raise CaptureError(f"{path}: not a video OpenCV can read")
    return VideoInput(capture, str(path), False, first)
