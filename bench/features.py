"""Feature-extraction speed against real time. Run: python bench/features.py [--minutes M]

A simulated 30 fps recording (OpenFace schema, with lost faces) goes through the batch path
(a whole file) and the streaming path (frame by frame, as live); prints the median time of
several runs and how many times faster than real time each path is.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from reaction.features import StreamingExtractor, extract
from reaction.simulator import SimulatedParticipant
from reaction.timeline import Step, Timeline


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=3.0, help="length of the recording")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    steps = [
        Step(0.79 * (i + 1), 6.0 if i % 4 == 0 else 0.0, "passenger" if i % 4 == 0 else None)
        for i in range(int(args.minutes * 60 / 0.79))
    ]
    frames = SimulatedParticipant(seed=0).watch(Timeline(steps)).frames
    seconds = len(frames) / 30.0
    rows = []
    for name, fn in (
        ("batch (whole file)", lambda: extract(frames)),
        ("streaming (frame by frame)", lambda: _stream(frames)),
    ):
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        rows.append((name, float(np.median(times))))
    print(f"{len(frames):,} frames = {seconds / 60:.1f} min at 30 fps; median of {args.repeats}")
    print(f"{'path':<28} {'seconds':>9} {'x real time':>12} {'us/frame':>9}")
    for name, t in rows:
        print(f"{name:<28} {t:>9.3f} {seconds / t:>12.0f} {t / len(frames) * 1e6:>9.1f}")


def _stream(frames) -> None:
    ex = StreamingExtractor()
    for f in frames.frames():
        ex.push(f)


if __name__ == "__main__":
    main()
