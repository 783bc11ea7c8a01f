"""Replay speed against real time, and the study store's write throughput.

    python bench/replay.py [--runs 5] [--seconds 3] [--quick]

1. Replay of one 3-minute episode (200 steps at 0.9 s), median of ``--runs`` runs after one
   warm-up: a recorded dataset episode through the batch path (``empathic evaluate``'s) and
   through the live learner (``--engine stream``), and a stored live session (200 steps,
   recorded once with ``empathic online --headless --time-scale 20 --store``) through the
   agent's exact replay. Speed = game seconds / replay seconds.
2. Store throughput: P writer processes, each its own session and episode in one store file,
   writing 3-frame messages (the reaction node's usual size) as fast as they can for
   ``--seconds``, with one ledger entry a second (synchronous=FULL, committed at once), then
   closing. The entries are the ones a collect session appends, made as it makes them
   (``app.study.payout``: the starting chips, then each episode's lease and earnings). Frames/s
   committed in all, and how many 30 frames/s sessions that sustains.

``--quick``: one run, a 20-step live session and 0.5 s of writes: a smoke test whose speeds
mean little.
"""

from __future__ import annotations

import argparse
import itertools
import multiprocessing as mp
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# the machine line every table carries, and the live-session runner that stops every process
# it started by PID (bench/ is scripts, not a package)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line
from online import run_online

if TYPE_CHECKING:
    from app.study.payout import LedgerEntry


def _median_replay(fn, runs: int) -> tuple[float, float]:
    fn()  # warm-up: torch's first call, imports
    times, duration = [], 0.0
    for _ in range(runs):
        r = fn()
        times.append(r.seconds)
        duration = r.duration
    return statistics.median(times), duration


def bench_replay(runs: int, tmp: Path, steps: int | None) -> list[tuple[str, float, float]]:
    import torch

    from app.bridges.stage1 import SimulationConfig, simulate_dataset
    from app.study.replay import AgentSettings, dataset_recordings, replay_agent, replay_recording
    from app.study.store import Store
    from reaction.mapping import load_model

    torch.set_num_threads(1)
    model = load_model(None)
    data = tmp / "data"
    simulate_dataset(data, SimulationConfig(participants=1, episodes=1, pool=1, seed=4,
                                            step_period=0.9, pickup_period=1.3))  # fmt: skip
    (rec,) = dataset_recordings(data)
    rows = []
    for engine in ("batch", "stream"):
        med, dur = _median_replay(lambda e=engine: replay_recording(rec, model, engine=e), runs)
        rows.append((f"recorded episode, {engine}", dur, med))
    db = tmp / "study.db"
    options = ["--headless", "--time-scale", "20", "--step-period", "0.9", "--store", str(db)]
    if steps is not None:
        options += ["--steps", str(steps)]
    code, text, _ = run_online(options, tmp / "online", timeout=300)
    if code != 0:
        raise RuntimeError(f"empathic online exited {code}: {text[-2000:]}")
    with Store.open(db, create=False) as store:
        settings = AgentSettings.from_dict(store.session(1)["config"]["agent"])
        messages = list(store.messages(store.episodes(1)[0]["id"]))
    med, dur = _median_replay(lambda: replay_agent(messages, model, settings), runs)
    rows.append(("stored live session, agent", dur, med))
    return rows


def _ledger_entries(k: int) -> Iterator[LedgerEntry]:
    """Writer ``k``'s ledger entries in a collect session's order, from its payout rules."""
    from app.study.payout import ROBOTAXI, episode_entries, start_entry

    yield start_entry(ROBOTAXI, f"bench/{k}/start")
    for j in itertools.count():
        yield from episode_entries(ROBOTAXI, f"bench/{k}/episode_{j}", ["passenger"] * 3)


def _writer(args: tuple[str, int, float, int]) -> tuple[int, float]:
    import numpy as np

    from app.study.store import Store
    from reaction.schema import Frame

    path, k, seconds, batch = args
    frame = lambda t: Frame(t, True, np.zeros(6), np.zeros(17), np.zeros(18))  # noqa: E731
    with Store.open(path) as s:
        pid = f"W{k}"
        s.add_participant(pid, consent_data=True, consent_video=False)
        sid = s.start_session(pid, "collect", {"bench": True})
        eid = s.start_episode(sid, 0, name="bench", kind="mixed", seed=k, level="8x8-blank",
                              skin=None, source="bench")  # fmt: skip
        entries = _ledger_entries(k)
        n, t0, next_ledger = 0, time.perf_counter(), 0.0
        while (now := time.perf_counter() - t0) < seconds:
            s.add_frames(eid, [frame(n / 30 + i / 30) for i in range(batch)])
            n += batch
            if now >= next_ledger:
                e = next(entries)  # as collect appends them (app/study/collect.py)
                s.ledger_append(pid, e.key, e.kind, e.amount, e.note, session_id=sid,
                                episode_id=eid)  # fmt: skip
                next_ledger = now + 1.0
        s.flush()
        took = time.perf_counter() - t0
    return n, took


def bench_store(seconds: float, tmp: Path) -> list[tuple[int, float]]:
    rows = []
    for procs in (1, 2, 4):
        path = str(tmp / f"store{procs}.db")
        ctx = mp.get_context("spawn")
        with ctx.Pool(procs) as pool:
            res = pool.map(_writer, [(path, k, seconds, 3) for k in range(procs)])
        total = sum(n for n, _ in res) / max(t for _, t in res)
        rows.append((procs, total))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--quick", action="store_true", help="1 run, 20 steps, 0.5 s: a smoke test")
    a = ap.parse_args()
    steps = None  # the level's 200
    if a.quick:
        a.runs, a.seconds, steps = 1, 0.5, 20
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rows = bench_replay(a.runs, tmp, steps)  # before the line: it names torch's kernels
        print(f"{machine_line()}\n")
        print(f"replay, median of {a.runs} runs (one thread)\n")
        print("| source, path | game s | replay s (median) | x real time |")
        print("|---|---|---|---|")
        for name, dur, med in rows:
            print(f"| {name} | {dur:.1f} | {med:.3f} | {dur / med:.0f} |")
        rows = bench_store(a.seconds, tmp)
        print(f"\n{machine_line()}\n")
        print(f"store writes, {a.seconds:g} s, 3-frame messages, 1 ledger entry/s per writer\n")
        print("| writer processes | frames/s committed | 30 fps sessions sustained |")
        print("|---|---|---|")
        for procs, fps in rows:
            print(f"| {procs} | {fps:,.0f} | {fps / 30:,.0f} |")


if __name__ == "__main__":
    main()
