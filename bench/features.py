"""Feature-extraction speed and memory.

Run: python bench/features.py [--minutes M] [--repeats R] [--csv-mb MB] [--quick]

Speed: a simulated 30 fps recording (OpenFace schema, with lost faces) goes through the batch
path (a whole recording) and the streaming path (frame by frame, as live); prints the median
time of several runs and how many times faster than real time each path is.

Memory (``--csv-mb``): writes an OpenFace-like CSV of about that size (with the ~650 landmark
and gaze columns a real FeatureExtraction file has, so a megabyte holds as many frames as in
a real one) into a temporary folder, runs ``empathic features FILE --out OUT.csv`` on it in a
child process and prints the child's peak resident memory.

``--quick``: both parts, small (a 0.5-minute recording timed once, a 1 MB CSV): a smoke test
whose figures mean little.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from reaction.features import StreamingExtractor, extract
from reaction.openface import write_openface
from reaction.simulator import SimulatedParticipant
from reaction.timeline import Step, Timeline

# the machine line every table carries (bench/ is scripts, not a package)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line

FILLER_COLUMNS = 650  # landmarks, gaze, shape parameters: read past, never parsed


def recording(minutes: float):
    steps = [
        Step(0.79 * (i + 1), 6.0 if i % 4 == 0 else 0.0, "passenger" if i % 4 == 0 else None)
        for i in range(int(minutes * 60 / 0.79))
    ]
    return SimulatedParticipant(seed=0).watch(Timeline(steps)).frames


def speed(minutes: float, repeats: int) -> None:
    frames = recording(minutes)
    seconds = len(frames) / 30.0
    rows = []
    for name, fn in (
        ("batch (whole file)", lambda: extract(frames)),
        ("streaming (frame by frame)", lambda: _stream(frames)),
    ):
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        rows.append((name, float(np.median(times))))
    print(machine_line())
    print(f"{len(frames):,} frames = {seconds / 60:.1f} min at 30 fps; median of {repeats}")
    print(f"{'path':<28} {'seconds':>9} {'x real time':>12} {'us/frame':>9}")
    for name, t in rows:
        print(f"{name:<28} {t:>9.3f} {seconds / t:>12.0f} {t / len(frames) * 1e6:>9.1f}")


def _stream(frames) -> None:
    ex = StreamingExtractor()
    for f in frames.frames():
        ex.push(f)


def write_large_csv(path: Path, megabytes: float, filler_columns: int = FILLER_COLUMNS) -> int:
    """An OpenFace-like CSV of about ``megabytes`` MB: a simulated 3-minute recording, padded
    with filler columns and repeated with shifted timestamps. Returns its frame count."""
    small = path.with_name("small.csv")
    write_openface(recording(3.0), small)
    header, *lines = small.read_text().splitlines()
    small.unlink()
    filler = "".join(f", x_{i}" for i in range(filler_columns))
    pad = ", 123.4" * filler_columns
    cut = header.split(", ").index("AU01_r")  # after the pose columns, as in OpenFace
    fields = header.split(", ")
    out_header = ", ".join(fields[:cut]) + filler + ", " + ", ".join(fields[cut:])
    parsed = [line.split(", ") for line in lines]
    span = float(parsed[-1][2]) + 1 / 30
    target = megabytes * 1e6
    n = 0
    with open(path, "w") as f:
        f.write(out_header + "\n")
        size, rep = len(out_header), 0
        while size < target:
            for row in parsed:
                frame = str(n + 1)
                ts = f"{float(row[2]) + rep * span:.3f}"
                line = ", ".join([frame, row[1], ts, *row[3:cut]]) + pad + ", "
                line += ", ".join(row[cut:]) + "\n"
                f.write(line)
                size += len(line)
                n += 1
                if size >= target:
                    break
            rep += 1
    return n


def peak_rss(megabytes: float, filler_columns: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        csv = Path(tmp) / "large.csv"
        n = write_large_csv(csv, megabytes, filler_columns)
        size = csv.stat().st_size / 1e6
        cmd = [sys.executable, "-m", "app.cli", "features", str(csv), "--out", f"{tmp}/out.csv"]
        t = time.perf_counter()
        child = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
        try:
            _, status, usage = os.wait4(child.pid, 0)  # wait4: the child's own peak RSS
            child.returncode = os.waitstatus_to_exitcode(status)  # reaped here, not by Popen
        finally:
            if child.returncode is None:  # interrupted: never leave it running
                child.kill()
                child.wait()
        seconds = time.perf_counter() - t
        rss = usage.ru_maxrss / 1024  # kB on Linux
        print(machine_line())
        print(f"{'CSV MB':>7} {'frames':>9} {'peak RSS MB':>12} {'x the file':>11} {'s':>6} exit")
        print(
            f"{size:>7.0f} {n:>9,} {rss:>12.0f} {rss / size:>11.1f} {seconds:>6.1f}"
            f" {child.returncode}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=3.0, help="length of the recording")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--csv-mb", type=float, default=None, help="measure 'empathic features' memory instead"
    )
    parser.add_argument(
        "--filler-columns",
        type=int,
        default=FILLER_COLUMNS,
        help=f"with --csv-mb: unparsed columns per row (default {FILLER_COLUMNS}, as OpenFace)",
    )
    parser.add_argument("--quick", action="store_true", help="both parts, small: a smoke test")
    args = parser.parse_args()
    if args.quick:
        speed(0.5, 1)
        print()
        peak_rss(1.0, args.filler_columns)
    elif args.csv_mb is not None:
        peak_rss(args.csv_mb, args.filler_columns)
    else:
        speed(args.minutes, args.repeats)


if __name__ == "__main__":
    main()
