"""Face pipeline speed per stage.

Run: python bench/camera.py [--frames N] [--backend B] [--face F] [--face-scale S] [--quick]

Makes a 640x480 clip in memory (a portrait photograph pasted on a grey background, drifting,
turning a little and zooming; for the last tenth of the clip she has stepped out of view) or
reads ``--video FILE``, runs it through ``FacePipeline`` frame by frame and prints, per
backend: median and 90th-percentile milliseconds of each stage (detect includes the per-frame
check of the tracked region), end-to-end frames per second (from the median frame time, and
overall), frames with a face, and peak memory (Python allocations by tracemalloc, and the
process's peak resident set). Backends that are not installed are reported as such.

The portrait (``--face``): ``hopper`` (default), matplotlib's sample photograph of Grace
Hopper (a U.S. Navy portrait, public domain; matplotlib comes with the package), or
``astronaut``, scikit-image's astronaut (public domain; needs scikit-image, which only the
``test`` extra installs), the clip of docs/face.md's earlier tables. Either is scaled so that
the face is about 90 px wide at ``--face-scale 1``. ``--quick``: 20 frames, a smoke test whose
timings mean little.
"""

from __future__ import annotations

import argparse
import math
import resource
import sys
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from reaction.face import FaceConfig, FacePipeline, open_video
from reaction.face.landmarks import BackendUnavailable
from reaction.face.pipeline import BACKENDS, STAGES

# the machine line every table carries (bench/ is scripts, not a package)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line

W, H = 640, 480
FACE_PX = 90  # the face's width at --face-scale 1: a person about 1 m from the camera


def _hopper() -> np.ndarray:
    from matplotlib import cbook

    return cv2.imread(str(cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)))


def _astronaut() -> np.ndarray:
    try:
        from skimage import data
    except ImportError:
        raise SystemExit(
            "bench/camera.py: --face astronaut needs scikit-image (pip install scikit-image,"
            " or the test extra); the default --face hopper needs nothing more"
        ) from None
    return np.ascontiguousarray(data.astronaut()[:, :, ::-1])


@dataclass(frozen=True)
class Portrait:
    """A photograph the clip is made of, and where its face is (pixels of the photograph)."""

    load: Callable[[], np.ndarray]  # -> BGR
    centre: tuple[float, float]  # the point kept at the frame's upper third
    width: float  # the face's width (dlib's frontal detector box)
    name: str


PORTRAITS = {
    # 512x600; dlib's box (180, 139, 366, 325)
    "hopper": Portrait(_hopper, (273, 232), 187, "Grace Hopper"),
    # 512x512; the point and scale the clip always had, so that the earlier tables still hold
    "astronaut": Portrait(_astronaut, (290, 110), FACE_PX, "astronaut"),
}


def synthetic_clip(
    n: int, face_scale: float, seed: int = 0, face: str = "hopper"
) -> list[np.ndarray]:
    """``n`` BGR frames: the portrait moving smoothly; gone for the last tenth."""
    rng = np.random.default_rng(seed)
    source = PORTRAITS[face]
    portrait = source.load()
    scale = face_scale * FACE_PX / source.width
    if scale != 1.0:
        portrait = cv2.resize(portrait, None, fx=scale, fy=scale)
    face_x, face_y = source.centre[0] * scale, source.centre[1] * scale
    background = np.full((H, W, 3), 90, np.uint8)
    away = n - max(n // 10, 1) if n > 1 else n
    frames = []
    for i in range(n):
        if i >= away:
            frames.append(background.copy())
            continue
        phase = 2 * math.pi * i / 90  # a 3 s cycle at 30 fps
        dx, dy = 25 * math.sin(phase), 12 * math.sin(2 * phase)
        angle, zoom = 6 * math.sin(phase / 2), 1 + 0.04 * math.sin(phase / 3)
        m = cv2.getRotationMatrix2D((face_x, face_y), angle, zoom)
        m[:, 2] += (W / 2 - face_x + dx, H / 3 - face_y + dy)
        frame = cv2.warpAffine(portrait, m, (W, H), borderValue=(90, 90, 90))
        noise = rng.normal(0, 2, frame.shape)  # sensor noise, so frames are never identical
        frames.append(np.clip(frame + noise, 0, 255).astype(np.uint8))
    return frames


def read_clip(path: str, n: int) -> list[np.ndarray]:
    with open_video(path) as video:
        frames = []
        for _, _, image in video.frames():
            frames.append(image)
            if len(frames) >= n:
                break
    return frames


def run(backend: str, frames: list[np.ndarray], fps: float) -> dict | str:
    try:
        pipe = FacePipeline(FaceConfig(backend=backend), fps=fps)
    except BackendUnavailable as e:
        return str(e)
    stages = {s: [] for s in STAGES}
    total, found = [], 0
    tracemalloc.start()
    try:
        for i, image in enumerate(frames):
            t = time.perf_counter()
            result = pipe.process(image, i / fps, i)
            total.append(time.perf_counter() - t)
            found += bool(result.frame.success)
            for s in STAGES:
                stages[s].append(result.timings[s])
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
        pipe.close()
    return {
        "stages": {s: (np.median(v) * 1e3, np.percentile(v, 90) * 1e3) for s, v in stages.items()},
        "total": (np.median(total) * 1e3, np.percentile(total, 90) * 1e3),
        "fps_median": 1.0 / float(np.median(total)),
        "fps_overall": len(total) / float(np.sum(total)),
        "found": found,
        "py_peak_mb": peak / 2**20,
        "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=300, help="frames to process (300)")
    parser.add_argument("--backend", choices=(*BACKENDS, "all"), default="all")
    parser.add_argument("--video", help="read this video file instead of the synthetic clip")
    parser.add_argument(
        "--face", choices=sorted(PORTRAITS), default="hopper", help="the clip's portrait (hopper)"
    )
    parser.add_argument(
        "--face-scale",
        type=float,
        default=1.0,
        help="scale the portrait (1.0: her face is ~90 px wide, a person ~1 m from the camera; "
        "1.6: ~140 px, ~60 cm)",
    )
    parser.add_argument("--quick", action="store_true", help="20 frames: a smoke test")
    args = parser.parse_args()
    if args.quick:
        args.frames = 20
    if args.frames < 1:
        parser.error("--frames must be at least 1")
    if args.video:
        frames, source = read_clip(args.video, args.frames), args.video
    else:
        frames = synthetic_clip(args.frames, args.face_scale, face=args.face)
        portrait = PORTRAITS[args.face].name
        source = f"synthetic clip of the {portrait} portrait, face scale {args.face_scale:g}"
    h, w = frames[0].shape[:2]
    away = 0 if args.video else max(len(frames) // 10, 1)
    backends = BACKENDS if args.backend == "all" else (args.backend,)
    results = {name: run(name, frames, 30.0) for name in backends}
    print(machine_line())
    print(f"{len(frames)} frames {w}x{h} ({source}); face out of view in the last {away}")
    print(f"{'backend':<10} {'stage':<10} {'median ms':>10} {'p90 ms':>8}")
    for name, out in results.items():
        if isinstance(out, str):
            print(f"{name:<10} not available: {out}")
            continue
        for stage, (med, p90) in out["stages"].items():
            print(f"{name:<10} {stage:<10} {med:>10.2f} {p90:>8.2f}")
        med, p90 = out["total"]
        print(f"{name:<10} {'total':<10} {med:>10.2f} {p90:>8.2f}")
        print(
            f"{name:<10} fps {out['fps_median']:.0f} (median frame), {out['fps_overall']:.0f} "
            f"(overall); face in {out['found']}/{len(frames)} frames; peak Python memory "
            f"{out['py_peak_mb']:.1f} MB, process peak RSS {out['rss_mb']:.0f} MB"
        )


if __name__ == "__main__":
    main()
