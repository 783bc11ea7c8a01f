"""Planner and environment speed. Run: python bench/planner.py [--calls N] [--quick]

Prints median and p99 time to plan one step on a fresh map (objects placed anew for every
call) for one reward ranking and for all six at once, on the 8x8 study level and a 20x20
level; a pure-Python Gauss-Seidel value iteration (the original planner's method, 0.05
tolerance) as the baseline; and environment steps per second. ``--quick``: 30 calls per row
and 2,000 environment steps, a smoke test whose timings mean little.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from app.bridges.rankings import reward_tables
from robotaxi.agents import TRUE_RANKING, ranking_rewards
from robotaxi.env import RobotaxiEnv
from robotaxi.level import Heading, load_level
from robotaxi.planner import dynamics, solve
from robotaxi.rules import ACTIONS, move

# the machine line every table carries (bench/ is scripts, not a package)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line


def fresh_maps(level, n, seed=0):
    env = RobotaxiEnv(level)
    return [env.reset(seed=seed + i).objects for i in range(n)]


def timed(fn, inputs):
    for x in inputs[:20]:  # warm caches (the level's transition table) and the allocator
        fn(x)
    out = []
    for x in inputs:
        t = time.perf_counter()
        fn(x)
        out.append(time.perf_counter() - t)
    return np.array(out) * 1e3


def gauss_seidel_python(level, objects, rewards, gamma=0.95, tol=0.05):
    """Baseline: pure-Python Gauss-Seidel sweeps from a cold start, as the original planned."""
    states = [(c, h) for c in level.road_cells for h in Heading]
    succ = {}
    for c, h in states:
        succ[(c, h)] = []
        for a in ACTIONS:
            nc, nh, _ = move(level, c, h, a)
            succ[(c, h)].append(((nc, nh), rewards[objects[nc]] if nc in objects else 0.0))
    v = dict.fromkeys(states, 0.0)
    while True:
        delta = 0.0
        for s in states:
            best = max(r + gamma * v[n] for n, r in succ[s])
            delta = max(delta, abs(best - v[s]))
            v[s] = best
        if delta < tol:
            return v


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--calls", type=int, default=500, help="timed calls per row")
    parser.add_argument("--quick", action="store_true", help="30 calls per row, fewer env steps")
    args = parser.parse_args()
    if args.quick:
        args.calls = 30

    true = ranking_rewards(TRUE_RANKING)
    six = reward_tables()  # the six in belief.HYPOTHESES order
    rows = []
    for name in ("8x8-blank", "20x20-blank"):
        level = load_level(name)
        dynamics(level)
        maps = fresh_maps(level, args.calls)
        n_states = dynamics(level).n_states
        rows.append(
            (
                f"{name} ({n_states} states), 1 ranking",
                timed(lambda m, lv=level: solve(lv, m, true), maps),
            )
        )
        rows.append(
            (
                f"{name} ({n_states} states), 6 rankings at once",
                timed(lambda m, lv=level: solve(lv, m, six), maps),
            )
        )
    level = load_level("8x8-blank")
    maps = fresh_maps(level, max(20, args.calls // 10), seed=10_000)
    baseline = timed(lambda m: gauss_seidel_python(level, m, true), maps)
    rows.append(("8x8-blank, 1 ranking, pure-Python Gauss-Seidel (baseline)", baseline))

    print(machine_line())
    print(f"{'planning one step on a fresh map':<62} {'median ms':>10} {'p99 ms':>8} {'calls':>6}")
    for label, ms in rows:
        print(f"{label:<62} {np.median(ms):>10.3f} {np.percentile(ms, 99):>8.3f} {len(ms):>6}")
    ours = np.median(rows[0][1])
    print(
        f"\nspeed-up over the baseline (8x8, 1 ranking, medians): {np.median(baseline) / ours:.0f}x"
    )

    env = RobotaxiEnv(level)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.integers(3, size=2_000 if args.quick else 20_000)
    t = time.perf_counter()
    steps = 0
    for a in actions:
        if env.state.t >= level.step_limit:
            env.reset()
        env.step(int(a))
        steps += 1
    rate = steps / (time.perf_counter() - t)
    print(f"environment: {rate:,.0f} steps/s (random actions, 8x8-blank, 200-step episodes)")


if __name__ == "__main__":
    main()
