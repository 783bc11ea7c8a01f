"""Training and inference cost of the reaction mapping.

Run: python bench/training.py [--dataset DIR] [--folds N] [--runs N] [--quick]

Simulates a 17 x 3 stage-1 dataset (or reads --dataset DIR), then times:
- the full per-participant model selection for one hyper-parameter set (17 folds, the thesis's
  protocol; --folds N for fewer), and so the median time of one fold;
- the final model's training;
- ``train --runs N --ensemble --calibrate`` (N runs of the final model, one ensemble, its
  temperature fitted; --runs, default 4), with the runs' early-stopping losses;
- inference for one window (the live path) and for batches, median and p99.
All on the CPU (torch threads as the training config sets them: 1). Prints a table.
``--quick``: a 4 x 3 dataset, one fold, 2 runs of 2 short epochs, few inference calls: a smoke
test whose timings mean little.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from app.bridges.stage1 import SimulationConfig, simulate_dataset
from reaction.dataset import Dataset
from reaction.features import FeatureConfig
from reaction.training import (
    TrainConfig,
    cross_validate,
    episodes_by_participant,
    holdout_split,
    load_episodes,
    mapping_for,
    participant_folds,
    train_final,
    train_runs,
)

# the machine line every table carries (bench/ is scripts, not a package)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, default=None)
    parser.add_argument("--folds", type=int, default=None, help="default: all participants")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--runs", type=int, default=4, help="runs of the ensemble row (4)")
    parser.add_argument("--quick", action="store_true", help="tiny and short: a smoke test")
    args = parser.parse_args()
    simulation, config = SimulationConfig(seed=args.seed), TrainConfig(device="cpu")
    calls = {1: 1000, 64: 200}  # timed inference calls per batch size
    if args.quick:
        simulation = SimulationConfig(participants=4, episodes=3, pool=3, seed=args.seed)
        config = TrainConfig(device="cpu", max_epochs=2, epoch_windows=300)
        args.folds, args.runs, calls = 1, 2, {1: 50, 64: 10}

    with tempfile.TemporaryDirectory() as tmp:
        root = args.dataset
        if root is None:
            root = Path(tmp) / "ds"
            simulate_dataset(root, simulation)
        features = FeatureConfig()
        t = time.perf_counter()
        data = load_episodes(Dataset.open(root), features)
        load_s = time.perf_counter() - t
    mapping = mapping_for(features, data)
    holdout = holdout_split(episodes_by_participant(data), 0)
    folds = participant_folds(episodes_by_participant(data), holdout, 0)[: args.folds]
    fold_times: list[float] = []
    last = [time.perf_counter()]

    def lap(i: int, loss: float) -> None:
        now = time.perf_counter()
        fold_times.append(now - last[0])
        last[0] = now
        print(
            f"  fold {i + 1}/{len(folds)}: {fold_times[-1]:.1f} s, validation CE {loss:.4f}",
            flush=True,
        )

    t = time.perf_counter()
    cv = cross_validate(data, features, mapping, config, holdout, folds, lap)
    cv_s = time.perf_counter() - t
    t = time.perf_counter()
    model, fit, _ = train_final(data, features, mapping, config, holdout)
    final_s = time.perf_counter() - t
    t = time.perf_counter()
    runs = train_runs(data, features, mapping, config, holdout, args.runs, args.runs > 1, True)
    runs_s = time.perf_counter() - t

    rng = np.random.default_rng(0)
    latency = {}
    for batch in (1, 64):
        fau = rng.integers(0, 2, (batch, features.window, 35)).astype(np.float32)
        head = rng.normal(0, 0.1, (batch, features.window, 54)).astype(np.float32)
        torch.set_num_threads(1)
        for _ in range(min(50, calls[batch])):
            model.predict(fau, head, features)
        times = []
        for _ in range(calls[batch]):
            s = time.perf_counter()
            model.predict(fau, head, features)
            times.append(time.perf_counter() - s)
        latency[batch] = np.array(times) * 1e3

    n = len(folds)
    print(f"\n{machine_line()}")
    print(
        f"{len(data)} episodes ({load_s:.1f} s to extract features);"
        f" {torch.get_num_threads()} torch thread(s), CPU"
    )
    print(f"{'what':<46} {'median':>10} {'max | total':>12}")
    print(
        f"{'one fold (train + validate), of ' + str(n):<46} {np.median(fold_times):>9.1f}s"
        f" {max(fold_times):>11.1f}s"
    )
    print(f"{f'model selection, {n} per-participant folds':<46} {'':>10} {cv_s:>11.1f}s")
    print(
        f"{f'final model ({len(fit.history)} epochs, best {fit.best_epoch})':<46} {'':>10}"
        f" {final_s:>11.1f}s"
    )
    print(
        f"{f'{args.runs} runs + ensemble + temperature (train --runs {args.runs})':<46} {'':>10}"
        f" {runs_s:>11.1f}s"
    )
    for batch, ms in latency.items():
        print(
            f"{f'inference, batch of {batch} window(s)':<46} {np.median(ms):>8.3f}ms"
            f" {np.percentile(ms, 99):>10.3f}ms"
        )
    print(f"mean validation cross-entropy: {cv['mean_validation_ce']:.4f}")
    r, c = runs.runs, runs.calibration
    sd = r["best_test_ce_sd"]
    print(
        f"{args.runs} runs: best early-stopping CE {r['best_test_ce_mean']:.4f}"
        + (f" +- {sd:.4f}" if sd is not None else "")
        + f" (epochs {[x['best_epoch'] for x in r['per_run']]})"
        + (f", ensemble {r['ensemble_test_ce']:.4f}" if "ensemble_test_ce" in r else "")
    )
    print(
        f"temperature {c['temperature']:.3f} on {c['events']} early-stopping events:"
        f" NLL {c['nll_before']:.4f} -> {c['nll_after']:.4f},"
        f" ECE {c['ece_before']:.4f} -> {c['ece_after']:.4f}"
    )


if __name__ == "__main__":
    main()
