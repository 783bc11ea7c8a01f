"""PNG figures of evaluation results (matplotlib, no display needed)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only: these machines have no display
import matplotlib.pyplot as plt
import numpy as np


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def sorted_tau_chart(
    taus: Mapping[str, float],
    path: Path,
    title: str = "",
    baseline: Mapping[str, float] | None = None,
) -> Path:
    """The thesis's figure: per-participant tau of the MAP ranking, sorted."""
    order = sorted(taus, key=lambda k: -taus[k])
    values = [taus[k] for k in order]
    fig, ax = plt.subplots(figsize=(max(6, 0.45 * len(order) + 2), 4))
    colours = ["#2e7d32" if v > 0 else "#c62828" if v < 0 else "#9e9e9e" for v in values]
    ax.bar(range(len(order)), values, color=colours, label="mapping")
    if baseline is not None:
        ax.scatter(
            range(len(order)),
            [baseline[k] for k in order],
            marker="x",
            color="black",
            zorder=3,
            label="random ranking",
        )
    ax.axhline(
        float(np.mean(values)), color="#1565c0", ls="--", label=f"mean {np.mean(values):.3f}"
    )
    ax.axhline(0, color="black", lw=0.8)
    ax.set_xticks(range(len(order)), order, rotation=60, fontsize=8)
    ax.set_ylim(-1.1, 1.1)
    ax.set_yticks([-1, -1 / 3, 0, 1 / 3, 1], ["-1", "-1/3", "0", "1/3", "1"])
    ax.set_ylabel("Kendall tau of the MAP ranking")
    ax.set_title(title or "holdout: per-participant tau, sorted")
    ax.legend(loc="lower left", fontsize=8)
    return _save(fig, path)


def loss_profile(
    history: Sequence[Mapping[str, float]], path: Path, best_epoch: int = 0, title: str = ""
) -> Path:
    epochs = [h["epoch"] for h in history]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(epochs, [h["train_loss"] for h in history], label="training loss (3-part)")
    ax.plot(epochs, [h["test_ce"] for h in history], label="test cross-entropy (early stopping)")
    if best_epoch:
        ax.axvline(best_epoch, color="grey", ls=":", label=f"kept: epoch {best_epoch}")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.set_title(title or "loss profile")
    ax.legend(fontsize=8)
    return _save(fig, path)


def tau_vs_events(curves: Mapping[str, Mapping[str, Any]], path: Path) -> Path:
    """Mean tau after n events, one line per model (e.g. the full model and its ablations)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, after in curves.items():
        ns = sorted(int(n) for n in after)
        ax.plot(ns, [after[str(n)]["mean_tau"] for n in ns], marker="o", label=name)
    ax.axhline(0, color="black", lw=0.8)
    ax.set_xlabel("reward events seen")
    ax.set_ylabel("mean Kendall tau of the MAP ranking")
    ax.set_ylim(-1, 1)
    ax.legend(fontsize=8)
    return _save(fig, path)


def prior_curves(result: Mapping[str, Any], path: Path) -> Path:
    ns = result["n_events"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for name, c in result["priors"].items():
        a.plot(ns, c["tau_mean"], marker="o", label=name)
        b.plot(ns, c["kl_mean"], marker="o", label=name)
    a.set_xlabel("reward events")
    a.set_ylabel("mean tau of the MAP ranking")
    a.set_ylim(-1.05, 1.05)
    b.set_xlabel("reward events")
    b.set_ylabel(f"KL(soft truth || belief), lambda = {result['lambda']:g}")
    for ax in (a, b):
        ax.set_xscale("symlog", linthresh=1)
        ax.set_xlim(left=0)
    a.legend(fontsize=7)
    fig.suptitle(f"recovering the ranking from 7 priors ({result['repetitions']} repetitions)")
    return _save(fig, path)
