"""Live-session speed.

Run: python bench/online.py [--steps N] [--time-scale X] [--episodes N] [--quick]

Prints one table:

- event -> belief-update latency once the event's window has closed (from the arrival of the
  last frame the event needs to the belief update; target p99 < 50 ms): from a real
  ``empathic online`` session (the ``wall_latency_ms`` of its predictions.jsonl) and
  in-process;
- per-step decision latency (a ``Step`` in, the ``Action`` out; target p99 < 20 ms): the agent
  node's own figure from the session's events.log, and in-process;
- frames per second the agent's learner ingests (in-process: simulated episodes pushed through
  :class:`app.live.learner.OnlineLearner` with their events scored as they become ready, in
  3-frame messages as the reaction node sends them, and in 1024-frame messages);
- peak memory (VmHWM from /proc/<pid>/status) of each process of the session.

The in-process part needs no bus: a :class:`app.live.game_loop.GameLoop` plays the episodes
on a virtual clock, a :class:`reaction.simulator.LiveParticipant` reacts on the same clock
(offset 0), and only the learner's calls are timed. ``--quick``: 20 steps, one in-process
episode: a smoke test whose figures mean little.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from app.live.supervisor import descendants

# the machine line every table carries (bench/ is scripts, not a package)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line

ROOT = Path(__file__).resolve().parents[1]
NODE_NAMES = ("game", "reaction", "agent")


def pct(values, q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else float("nan")


# --- in-process ------------------------------------------------------------------------------


def in_process(episodes: int, steps: int, seed: int) -> dict:
    """Simulated episodes through the learner, timing its calls."""
    import torch

    from app.live.game_loop import GameLoop
    from app.live.learner import OnlineLearner
    from app.live.protocol import Offset
    from reaction.mapping import load_model
    from reaction.simulator import SimulatedParticipant
    from robotaxi.level import load_level

    torch.set_num_threads(1)  # as the agent node runs it
    model = load_model("default")
    level = load_level("8x8-blank")
    latencies, decisions = [], []
    ingest_s, ingest_frames = 0.0, 0
    all_frames = []
    for ep in range(episodes):
        learner = OnlineLearner(model, level, seed=seed + ep)
        learner.on_offset(Offset(offset=0.0, rtt=0.0, camera_t=0.0))
        loop = GameLoop(level, steps=steps, seed=seed + ep)
        face = SimulatedParticipant(seed=seed + ep).live(seed=seed + ep)
        msg = loop.start()
        while not loop.done:
            action = learner.decide(msg)
            loop.offer(action, arrived=loop.due(loop.k))
            out = loop.advance(loop.next_due)
            msg = out.step
            reward = loop.screen().reward  # the participant sees it; the learner never does
            if reward:
                face.event(msg.game_t, reward, msg.step)
            stream = face.frames_until(msg.game_t)
            frames = list(stream.frames()) if stream is not None else []
            all_frames += frames
            t0 = time.perf_counter()
            for i in range(0, len(frames), 3):  # the reaction node's ~0.1 s messages
                learner.on_frames(frames[i : i + 3])
            learner.on_step(msg)
            ingest_s += time.perf_counter() - t0
            ingest_frames += len(frames)
        due = loop.next_due
        _, end = loop.finish(due)
        tail = face.frames_until(due + 4.0)
        t0 = time.perf_counter()
        learner.on_end(end)
        if tail is not None:
            learner.on_frames(list(tail.frames()))
            ingest_frames += len(tail)
        learner.close()
        ingest_s += time.perf_counter() - t0
        latencies += list(learner.latencies_ms)
        decisions += list(learner.decide_ms)

    # the same frames again in full messages, events scored at the end
    learner = OnlineLearner(model, level, seed=seed)
    learner.on_offset(Offset(offset=0.0, rtt=0.0, camera_t=0.0))
    t0 = time.perf_counter()
    for i in range(0, min(len(all_frames), 30_000), 1024):
        learner.on_frames(all_frames[i : i + 1024])
    bulk_s = time.perf_counter() - t0
    bulk_n = min(len(all_frames), 30_000)
    return {
        "latency_ms": latencies,
        "decide_ms": decisions,
        "fps_small": ingest_frames / ingest_s if ingest_s else float("nan"),
        "fps_bulk": bulk_n / bulk_s if bulk_s else float("nan"),
        "frames": ingest_frames,
    }


# --- a real session --------------------------------------------------------------------------


def _name(pid: int) -> str | None:
    with contextlib.suppress(OSError):
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
        if "node" in argv:
            i = argv.index("node")
            return argv[i + 1] if i + 1 < len(argv) else "node"
        if "online" in argv:
            return "online (supervisor, recorder)"
        return Path(argv[0]).name or None
    return None


def _hwm_kib(pid: int) -> int | None:
    with contextlib.suppress(OSError):
        m = re.search(r"^VmHWM:\s+(\d+) kB", Path(f"/proc/{pid}/status").read_text(), re.M)
        return int(m.group(1)) if m else None
    return None


def run_online(options: list[str], out: Path, timeout: float) -> tuple[int, str, dict]:
    """Run ``empathic online OPTIONS --out OUT`` to its end, sampling the peak memory of it and
    of every process it starts; stops them all by PID on every path (its own process group,
    then each node, which leads its own). Returns (exit code, its output, {pid: (name, KiB)})."""
    out.parent.mkdir(parents=True, exist_ok=True)
    log_path = out.parent / f"{out.name}.log"
    cmd = [sys.executable, "-m", "app.cli", "online", *options, "--out", str(out)]
    log = open(log_path, "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
        start_new_session=True,
    )  # fmt: skip
    peak: dict[int, tuple[str, int]] = {}
    started = time.monotonic()
    try:
        while proc.poll() is None:
            if time.monotonic() - started > timeout:
                raise TimeoutError(f"the session ran past {timeout:.0f} s: {' '.join(cmd)}")
            for pid in [proc.pid, *descendants(proc.pid)]:
                kib = _hwm_kib(pid)
                name = peak.get(pid, (None, 0))[0] or _name(pid)
                if kib is not None and name is not None:
                    peak[pid] = (name, max(kib, peak.get(pid, (name, 0))[1]))
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)
        for pid in set(peak) - {proc.pid}:
            if _name(pid) == peak[pid][0]:  # still that node, not a recycled PID
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.kill(pid, signal.SIGKILL)
        log.close()
    return proc.returncode, log_path.read_text(errors="replace"), peak


def session(steps: int, time_scale: float, seed: int, source: str, timeout: float) -> dict:
    """Run ``empathic online`` headless; its latencies and every process's peak memory."""
    out = Path(tempfile.mkdtemp(prefix="bench-online-")) / "run"
    options = [
        "--headless", "--steps", str(steps), "--time-scale", str(time_scale), "--seed",
        str(seed), "--source", source, "--session", f"bench-{os.getpid()}",
    ]  # fmt: skip
    started = time.monotonic()
    code, text, peak = run_online(options, out, timeout)
    wall = time.monotonic() - started
    if code != 0:
        raise RuntimeError(f"empathic online exited {code}: {text[-2000:]}")
    preds = [json.loads(ln) for ln in (out / "predictions.jsonl").read_text().splitlines() if ln]
    usable = [p["wall_latency_ms"] for p in preds if p.get("probs") is not None]
    events_log = (out / "events.log").read_text(errors="replace")
    m = re.search(r"decision p99 ([\d.]+) ms", events_log)
    summary = re.search(r"\[agent\] (agent: .*event->belief.*)$", events_log, re.M)
    return {
        "latency_ms": usable,
        "events": len(preds),
        "decide_p99_ms": float(m.group(1)) if m else float("nan"),
        "agent_summary": summary.group(1) if summary else "",
        "peak_kib": sorted(peak.values()),
        "wall_s": wall,
        "out": out,
    }


# --- the table -------------------------------------------------------------------------------


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=200, help="steps per episode (default 200)")
    parser.add_argument("--time-scale", type=float, default=20.0, help="of the session (20)")
    parser.add_argument("--episodes", type=int, default=3, help="in-process episodes (3)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--source", default="sim", help="the session's --source (sim)")
    parser.add_argument("--no-session", action="store_true", help="in-process figures only")
    parser.add_argument("--timeout", type=float, default=300.0, help="session limit, real s")
    parser.add_argument("--quick", action="store_true", help="20 steps, 1 episode: a smoke test")
    args = parser.parse_args()
    if args.quick:
        args.steps, args.episodes = 20, 1

    rows = []
    ses = None
    if not args.no_session:
        ses = session(args.steps, args.time_scale, args.seed, args.source, args.timeout)
        lat = ses["latency_ms"]
        rows.append((
            f"event -> belief (session, {len(lat)} of {ses['events']} events usable)",
            f"{pct(lat, 50):.1f} ms", f"{pct(lat, 99):.1f} ms",
            f"p99 < 50 ms (max {max(lat, default=float('nan')):.1f} ms,"
            f" {sum(x > 50 for x in lat)} over 50)",
        ))  # fmt: skip
        rows.append((
            "decision per step (session, agent's own count)", "-",
            f"{ses['decide_p99_ms']:.1f} ms", "p99 < 20 ms",
        ))  # fmt: skip
    ip = in_process(args.episodes, args.steps, args.seed)
    rows.append((
        f"event -> belief (in-process, {len(ip['latency_ms'])} events)",
        f"{pct(ip['latency_ms'], 50):.1f} ms", f"{pct(ip['latency_ms'], 99):.1f} ms", "p99 < 50 ms",
    ))  # fmt: skip
    rows.append((
        f"decision per step (in-process, {len(ip['decide_ms'])} steps)",
        f"{pct(ip['decide_ms'], 50):.2f} ms", f"{pct(ip['decide_ms'], 99):.2f} ms", "p99 < 20 ms",
    ))  # fmt: skip
    rows.append((
        "frames/s ingested (3-frame messages, events scored)",
        f"{ip['fps_small']:,.0f}", "", "> 30 (one camera)",
    ))  # fmt: skip
    rows.append(("frames/s ingested (1024-frame messages)", f"{ip['fps_bulk']:,.0f}", "", ""))
    if ses is not None:
        for name, kib in ses["peak_kib"]:
            rows.append((f"peak memory (VmHWM): {name}", f"{kib / 1024:.0f} MiB", "", ""))

    w = max(len(r[0]) for r in rows)
    print(machine_line())
    print(f"{'measure':<{w}}  {'median':>10}  {'p99':>10}  target")
    for name, med, p99, target in rows:
        print(f"{name:<{w}}  {med:>10}  {p99:>10}  {target}")
    if ses is not None:
        print(
            f"\nsession: {args.steps} steps at --time-scale {args.time_scale:g},"
            f" --source {args.source}, {ses['wall_s']:.1f} s wall; folder {ses['out']}"
        )
        if ses["agent_summary"]:
            print(f"agent: {ses['agent_summary']}")
    print(f"in-process: {args.episodes} episodes x {args.steps} steps, {ip['frames']} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
