"""Steps per second through the Gymnasium wrapper against the raw environment.

Run: python bench/gym.py [--steps N] [--repeats R] [--seed S] [--quick]   (needs the [gym] extra)

Each row plays N steps of random actions (the same actions for every row) on the 8x8 study
level, starting a new 200-step episode whenever one is truncated, R times; it prints the median
and the range of steps per second, and the overhead ratio raw / wrapper of the medians:

- raw: ``robotaxi.env.RobotaxiEnv.step`` (no observation array);
- wrapper: ``robotaxi.gym.RobotaxiGymEnv.step`` (the rules plus the observation planes);
- gymnasium.make: the same behind the wrappers ``make`` adds (order enforcing, env checker);
- SyncVectorEnv x8: eight copies, counted in environment steps (8 per vector step);
- rgb_array: one rendered 80 px frame per step (``render()`` after each step).

``--quick``: 400 steps, one run: a smoke test whose rates mean little.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium
import numpy as np
from gymnasium.vector import SyncVectorEnv
from tqdm import tqdm

from robotaxi.env import RobotaxiEnv
from robotaxi.gym import ENV_ID, RobotaxiGymEnv

# the machine line every table carries (bench/ is scripts, not a package)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line


def raw_run(actions: np.ndarray) -> int:
    env = RobotaxiEnv("8x8-blank")
    env.reset(seed=0)
    limit = env.level.step_limit
    for a in actions.tolist():
        if env.state.t >= limit:
            env.reset()
        env.step(a)
    return len(actions)


def gym_run(env: gymnasium.Env, actions: np.ndarray, render: bool = False) -> int:
    env.reset(seed=0)
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if render:
            env.render()
        if terminated or truncated:
            env.reset()
    return len(actions)


def vector_run(actions: np.ndarray, n: int = 8) -> int:
    envs = SyncVectorEnv([lambda: gymnasium.make(ENV_ID) for _ in range(n)])
    envs.reset(seed=0)
    batch = np.resize(actions, (len(actions) // n, n))
    for a in batch:
        envs.step(a)  # truncated copies start again on their next step (autoreset)
    envs.close()
    return batch.size


def rate(run: Callable[[np.ndarray], int], actions: np.ndarray) -> float:
    t = time.perf_counter()
    steps = run(actions)
    return steps / (time.perf_counter() - t)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=20_000, help="steps per timed run")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per row")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random actions")
    parser.add_argument("--quick", action="store_true", help="400 steps, one run: a smoke test")
    args = parser.parse_args()
    if args.quick:
        args.steps, args.repeats = 400, 1
    if args.steps < 8 or args.repeats < 1:
        parser.error("--steps must be >= 8 and --repeats >= 1")

    actions = np.random.default_rng(args.seed).integers(3, size=args.steps, dtype=np.int64)
    frames = actions[: max(8, args.steps // 100)]  # rendering is far slower: fewer steps
    rows: dict[str, Callable[[], float]] = {
        "raw RobotaxiEnv": lambda: rate(raw_run, actions),
        "RobotaxiGymEnv (wrapper)": lambda: rate(lambda a: gym_run(RobotaxiGymEnv(), a), actions),
        "gymnasium.make (+ its wrappers)": lambda: rate(
            lambda a: gym_run(gymnasium.make(ENV_ID), a), actions
        ),
        "SyncVectorEnv x8 (env steps)": lambda: rate(vector_run, actions),
        "wrapper + rgb_array frame each step": lambda: rate(
            lambda a: gym_run(RobotaxiGymEnv(render_mode="rgb_array"), a, render=True), frames
        ),
    }
    for run in rows.values():  # warm-up: imports, fonts, the level's caches
        run()
    results: dict[str, list[float]] = {name: [] for name in rows}
    for _ in tqdm(range(args.repeats), desc="repeats", leave=False):
        for name, run in rows.items():  # interleaved, so a slow moment hits every row alike
            results[name].append(run())

    print(machine_line())
    print(f"{'8x8-blank, random actions':<38} {'median steps/s':>15} {'min':>10} {'max':>10}")
    for name, rates in results.items():
        print(f"{name:<38} {np.median(rates):>15,.0f} {min(rates):>10,.0f} {max(rates):>10,.0f}")
    raw = np.median(results["raw RobotaxiEnv"])
    print(f"\n{args.steps:,} steps x {args.repeats} runs (rgb_array: {len(frames):,} steps)")
    for name in ("RobotaxiGymEnv (wrapper)", "gymnasium.make (+ its wrappers)"):
        print(f"overhead ratio raw / {name}: {raw / np.median(results[name]):.2f}x")


if __name__ == "__main__":
    main()
