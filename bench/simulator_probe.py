"""How informative is the simulated participant?

Run: python bench/simulator_probe.py [--seed S] [--participants N] [--quick]

Simulates a 17 x 3 stage-1 dataset, extracts the event windows and cross-validates a linear
probe (multinomial logistic regression on the flattened windows, participants held out in 5
groups). Prints the probe's recall per reward class, the same for the ideal observer (which
sees every latent reaction exactly: an upper bound) and chance, and the Kendall tau of the
MAP ranking when one episode's probe predictions update a uniform belief. ``--quick``: 5
participants x 1 episode and a small ideal observer: a smoke test whose figures mean little.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from app.bridges.stage1 import SimulationConfig, simulate_dataset
from belief import Belief
from reaction.align import LabelledWindows, event_windows
from reaction.dataset import Dataset
from reaction.features import FeatureConfig, extract
from reaction.simulator import ideal_observer
from reaction.timeline import REWARD_CLASSES

# the machine line every table carries (bench/ is scripts, not a package)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_line

OBJECT_OF_CLASS = {0: "parked_car", 1: "road_block", 2: "passenger"}  # under the true ranking


def probe_predict(x_tr, y_tr, x_te, l2=1e-2, seed=0) -> np.ndarray:
    torch.manual_seed(seed)
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    xt = torch.tensor((x_tr - mu) / sd, dtype=torch.float32)
    yt = torch.tensor(y_tr)
    w = torch.zeros(xt.shape[1], 3, requires_grad=True)
    b = torch.zeros(3, requires_grad=True)
    weights = torch.tensor(len(y_tr) / (3 * np.bincount(y_tr, minlength=3)), dtype=torch.float32)
    opt = torch.optim.LBFGS([w, b], max_iter=200, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(xt @ w + b, yt, weight=weights)
        loss = loss + l2 * (w**2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        z = torch.tensor((x_te - mu) / sd, dtype=torch.float32) @ w + b
        return torch.softmax(z, 1).numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=20261213)
    parser.add_argument("--participants", type=int, default=17)
    parser.add_argument("--quick", action="store_true", help="5 participants x 1 episode")
    args = parser.parse_args()
    episodes, ideal_size = 3, {"participants": 200, "events_per_class": 50}
    if args.quick:
        args.participants, episodes = 5, 1
        ideal_size = {"participants": 20, "events_per_class": 10}

    config = FeatureConfig()
    with tempfile.TemporaryDirectory() as tmp:
        simulation = SimulationConfig(
            participants=args.participants, episodes=episodes, seed=args.seed
        )
        simulate_dataset(tmp, simulation)
        ds = Dataset.open(tmp)
        per_episode, owner = [], []
        for k, p in enumerate(ds.participants):
            for ref in ds.episodes(p.id):
                tl = ref.timeline()
                w = event_windows(
                    extract(ref.frames(), config), tl, tl.clock_offset, anchors="onset"
                )
                per_episode.append(w)
                owner.append(k)
    windows = LabelledWindows.concatenate(per_episode)
    x = np.concatenate(
        [windows.fau.reshape(len(windows), -1), windows.head.reshape(len(windows), -1)], axis=1
    )
    y = windows.label
    who = np.concatenate([[o] * len(w) for o, w in zip(owner, per_episode, strict=True)])
    proba = np.zeros((len(y), 3))
    folds = np.arange(args.participants) % 5
    for f in range(5):
        test = np.isin(who, np.nonzero(folds == f)[0])
        proba[test] = probe_predict(x[~test], y[~test], x[test])
    pred = proba.argmax(1)
    recall = [float((pred[y == c] == c).mean()) for c in range(3)]
    ideal = ideal_observer(**ideal_size, seed=args.seed)

    print(machine_line())
    print(
        f"simulated dataset: {args.participants} participants x {episodes} episodes"
        f" (seed {args.seed}),"
        f" {len(y)} event windows (one per event, k={config.k}, l={config.l})"
    )
    print(f"{'per-event accuracy':<34} {'-5':>7} {'-1':>7} {'+6':>7} {'balanced':>9}")
    print(f"{'chance':<34} {1 / 3:>7.3f} {1 / 3:>7.3f} {1 / 3:>7.3f} {1 / 3:>9.3f}")
    print(
        f"{'linear probe (participants held out)':<34} {recall[0]:>7.3f} {recall[1]:>7.3f}"
        f" {recall[2]:>7.3f} {np.mean(recall):>9.3f}"
    )
    iv = [ideal[f"recall_{REWARD_CLASSES[c]:+g}"] for c in range(3)]
    print(
        f"{'ideal observer (latent reactions)':<34} {iv[0]:>7.3f} {iv[1]:>7.3f} {iv[2]:>7.3f}"
        f" {ideal['balanced_accuracy']:>9.3f}"
    )

    taus, start = [], 0
    for w in per_episode:
        b = Belief.uniform()
        for label, p in zip(w.label, proba[start : start + len(w)], strict=True):
            b.update(OBJECT_OF_CLASS[int(label)], p / p.sum())
        taus.append(b.tau())
        start += len(w)
    taus = np.array(taus)
    print(
        f"\nprobe -> belief over one episode (~50 events), {len(taus)} episodes:"
        f" mean tau {taus.mean():.3f}; tau = 1 in {np.mean(taus == 1):.0%},"
        f" tau <= 0 in {np.mean(taus <= 0):.0%}"
    )


if __name__ == "__main__":
    main()
