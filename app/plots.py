"""PNG figures of evaluation results (matplotlib, no display needed).

Every figure is written atomically (``app.outputs.write_bytes``): a failed plot leaves the old
file and no temporary behind. The caller checks the paths before its work starts. Each
``*_figure`` function builds the figure without writing it, and :func:`png_bytes` renders it:
a command that writes several files renders them all before it writes the first, so a
failure never leaves part of a report.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only: these machines have no display
import matplotlib.pyplot as plt
import numpy as np

from app.outputs import write_bytes

CHANCE_CE = math.log(3)
"""The cross-entropy of a uniform guess over the 3 reward classes."""


def png_bytes(fig) -> bytes:
    """The PNG of a figure; the figure is closed."""
    try:
        fig.tight_layout()
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=110)
    finally:
        plt.close(fig)
    return buffer.getvalue()


def _save(fig, path: Path) -> Path:
    write_bytes(path, png_bytes(fig))
    return path


def sorted_tau_chart(
    taus: Mapping[str, float],
    path: Path,
    title: str = "",
    baseline: Mapping[str, float] | None = None,
    excluded: Sequence[str] = (),
    baseline_label: str = "random ranking",
) -> Path:
    """The thesis's figure: per-participant tau of the MAP ranking, sorted. ``excluded``
    participants (no usable event) are named below the axis, not drawn as a tau of 0."""
    return _save(sorted_tau_chart_figure(taus, title, baseline, excluded, baseline_label), path)


def sorted_tau_chart_figure(
    taus: Mapping[str, float],
    title: str = "",
    baseline: Mapping[str, float] | None = None,
    excluded: Sequence[str] = (),
    baseline_label: str = "random ranking",
):
    """The figure of :func:`sorted_tau_chart` (a matplotlib Figure; the caller closes it)."""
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
            label=baseline_label,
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
    if excluded:
        names = ", ".join(excluded)
        ax.set_xlabel(f"left out (no usable event): {names}", fontsize=8, color="#c62828")
    return fig


def early_stopping_ce(entry: Mapping[str, float]) -> float:
    """The cross-entropy on the early-stopping split of one history entry (the training code
    has called it ``test_ce``; it is not the holdout)."""
    for key in ("early_stopping_ce", "test_ce"):
        if key in entry:
            return float(entry[key])
    raise KeyError("early_stopping_ce")


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def history_problem(history: Any) -> str | None:
    """Why a model's training history cannot be drawn by :func:`loss_profile` (None if it
    can): a list of objects, each with a number for 'epoch', 'train_loss' and the
    early-stopping cross-entropy ('early_stopping_ce' or 'test_ce')."""
    if not isinstance(history, list):
        return "its training 'history' is not a list of epochs"
    for i, h in enumerate(history):
        if not isinstance(h, Mapping):
            return f"its training 'history'[{i}] is not an object: {h!r}"
        ce = h.get("early_stopping_ce", h.get("test_ce"))
        for key, value in (("epoch", h.get("epoch")), ("train_loss", h.get("train_loss"))):
            if not _number(value):
                return f"its training 'history'[{i}] has no number {key!r} ({value!r})"
        if not _number(ce):
            return f"its training 'history'[{i}] has no number 'test_ce' ({ce!r})"
    return None


def loss_profile(
    history: Sequence[Mapping[str, float]], path: Path, best_epoch: int = 0, title: str = ""
) -> Path:
    """Training loss and early-stopping cross-entropy per epoch, with the chance line ln 3."""
    return _save(loss_profile_figure(history, best_epoch, title), path)


def loss_profile_figure(
    history: Sequence[Mapping[str, float]], best_epoch: int = 0, title: str = ""
):
    """The figure of :func:`loss_profile` (a matplotlib Figure; the caller closes it).
    ValueError when :func:`history_problem` finds one."""
    bad = history_problem(history)
    if bad:
        raise ValueError(bad)
    epochs = [h["epoch"] for h in history]
    fig, ax = plt.subplots(figsize=(6.5, 4))
    ax.plot(epochs, [h["train_loss"] for h in history], label="training loss (3-part objective)")
    ax.plot(
        epochs,
        [early_stopping_ce(h) for h in history],
        label="early-stopping cross-entropy (not the holdout)",
    )
    ax.axhline(
        CHANCE_CE,
        color="#c62828",
        ls="--",
        lw=1,
        label=f"chance cross-entropy (uniform guess): ln 3 = {CHANCE_CE:.3f}",
    )
    if best_epoch:
        ax.axvline(best_epoch, color="grey", ls=":", label=f"kept: epoch {best_epoch}")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (nats)")
    ax.set_ylim(bottom=0)
    ax.set_title(title or "loss profile")
    ax.legend(fontsize=8)
    return fig


def mean_curve(curves: Sequence[Sequence[float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n, mean tau after n events, participants reaching n) for n = 0 .. the longest
    curve; n = 0 is the uniform prior (tau 0 with ties scored by their mean). A participant
    counts only up to the events their episode had."""
    longest = max((len(c) for c in curves), default=0)
    ns = np.arange(longest + 1)
    sums, counts = np.zeros(longest + 1), np.zeros(longest + 1, dtype=int)
    counts[0] = len(curves)
    for c in curves:
        sums[1 : len(c) + 1] += np.asarray(c, dtype=float)
        counts[1 : len(c) + 1] += 1
    return ns, sums / np.maximum(counts, 1), counts


def tau_vs_events(
    curves: Mapping[str, Sequence[Sequence[float]]],
    path: Path,
    random_tau: float = 0.0,
    title: str = "",
) -> Path:
    """Mean tau of the MAP ranking after every event, one line per model (e.g. the full model
    and its ablations); each model's ``curves`` hold one tau per event per participant. The
    random-ranking baseline is a line; the grey steps count the participants behind each
    mean (episodes differ in length)."""
    return _save(tau_vs_events_figure(curves, random_tau, title), path)


def tau_vs_events_figure(
    curves: Mapping[str, Sequence[Sequence[float]]], random_tau: float = 0.0, title: str = ""
):
    """The figure of :func:`tau_vs_events` (a matplotlib Figure; the caller closes it)."""
    fig, ax = plt.subplots(figsize=(7.5, 5))
    counts = None
    for name, per_participant in curves.items():
        ns, mean, counts_of = mean_curve(per_participant)
        ax.plot(ns, mean, lw=1.6, label=name)
        counts = counts_of if counts is None else counts
    ax.axhline(
        random_tau,
        color="black",
        ls="--",
        lw=1,
        label=f"random ranking (expected tau {random_tau:g})",
    )
    ax.set_xlabel("reward events seen")
    ax.set_ylabel("mean Kendall tau of the MAP ranking")
    ax.set_ylim(-1.05, 1.05)
    ax.set_xlim(left=0)
    handles, labels = ax.get_legend_handles_labels()
    if counts is not None and len(counts) > 1:
        twin = ax.twinx()
        (steps,) = twin.step(np.arange(len(counts)), counts, where="post", color="#9e9e9e", lw=0.8)
        handles.append(steps)
        labels.append("participants behind the mean (right axis)")
        twin.set_ylabel("participants with this many events", color="#757575")
        twin.set_ylim(0, max(counts.max(), 1) * 1.05)
        twin.tick_params(axis="y", colors="#757575")
        twin.yaxis.get_major_locator().set_params(integer=True)
    ax.set_title(title or "holdout: tau after n reward events")
    # below the axes: curves wander over the whole range, a legend inside would hide some
    ax.legend(handles, labels, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3)
    return fig


def prior_curves(result: Mapping[str, Any], path: Path) -> Path:
    """Tau and KL after n events from each prior
    (:func:`app.bridges.evaluation.prior_experiment`)."""
    return _save(prior_curves_figure(result), path)


def prior_curves_figure(result: Mapping[str, Any]):
    """The figure of :func:`prior_curves` (a matplotlib Figure; the caller closes it)."""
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
    return fig


def reliability(calibration: Mapping[str, Any], path: Path) -> Path:
    """The reliability diagram of :func:`app.bridges.evaluation.calibration_report`."""
    return _save(reliability_figure(calibration), path)


def reliability_figure(calibration: Mapping[str, Any]):
    """Top-label reliability of the per-event probabilities: mean confidence against accuracy
    per confidence bin (the diagonal is perfect calibration), and the events in each bin as
    bars below; the raw (T = 1) probabilities beside the scaled ones when the model has a
    temperature. A matplotlib Figure; the caller closes it."""
    versions = [("predicted", "#1565c0")] + ([("raw", "#ef6c00")] if "raw" in calibration else [])
    t = calibration.get("temperature", 1.0)
    fig, (top, bottom) = plt.subplots(
        2, 1, figsize=(6, 6.5), sharex=True, gridspec_kw={"height_ratios": [3, 1]}
    )
    top.plot([0, 1], [0, 1], color="grey", ls=":", lw=1, label="perfectly calibrated")
    width = 1.0 / max(len(calibration["predicted"]["reliability"]), 1) / len(versions)
    for k, (name, colour) in enumerate(versions):
        m = calibration[name]
        bins = [b for b in m["reliability"] if b["count"]]
        label = "mapping" if name == "predicted" else "raw (T = 1)"
        if name == "predicted" and "raw" in calibration:
            label = f"scaled (T = {t:.3g})"
        top.plot(
            [b["confidence"] for b in bins],
            [b["accuracy"] for b in bins],
            marker="o",
            color=colour,
            label=f"{label}: ECE {m['ece']:.3f}, cross-entropy {m['cross_entropy']:.3f}",
        )
        bottom.bar(
            [b["lo"] + (k + 0.5) * width for b in m["reliability"]],
            [b["count"] for b in m["reliability"]],
            width=width,
            color=colour,
        )
    top.set_xlim(0, 1)
    top.set_ylim(0, 1)
    top.set_ylabel("accuracy (share of events whose top class is right)")
    top.set_title(
        f"holdout reliability: {calibration['predicted']['events']} reward events,"
        " top-class confidence"
    )
    top.legend(fontsize=8, loc="upper left")
    bottom.set_xlabel("confidence (the top class's probability)")
    bottom.set_ylabel("events")
    # 3 classes: a confidence below 1/3 cannot happen
    for ax in (top, bottom):
        ax.axvspan(0, 1 / 3, color="#eeeeee", zorder=0)
    return fig
