"""Offline evaluation of a reaction mapping: from holdout reactions to reward rankings (thesis 5.1).

For each participant, the mapping's predictions for the reward events of their holdout
episode update a uniform belief over the 6 rankings, event by event; the Kendall tau of the
MAP ranking against the truth is the score (after 5, 10, 25, 50 and all events); a MAP tied
between hypotheses scores the mean tau of the tied ones, so that no tie rule can flatter it. Across
participants, a one-sided Wilcoxon signed-rank test asks whether tau > 0; a uniformly random
ranking per participant is the baseline. This module wires reaction (torch) and belief
(numpy) together, which is why it lives in app/.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import wilcoxon

from belief import HYPOTHESES, TRUE_HYPOTHESIS, Belief, Hypothesis, kendall_tau, prior_recovery
from reaction.mapping import MappingModel
from reaction.timeline import REWARD_CLASSES
from reaction.training import EpisodeData, EpisodeKey

CHECKPOINTS: tuple[int, ...] = (5, 10, 25, 50)


@dataclass(frozen=True)
class EventPredictions:
    """One episode's reward events as the mapping reads them."""

    objects: list[str]
    probs: np.ndarray  # (E, 3) class probabilities, class order -5, -1, +6
    labels: np.ndarray  # (E,) true classes
    skipped: int  # events with no usable window (face lost, outside the recording)

    def truth(self) -> Hypothesis:
        """The true ranking, read from which object paid which reward in the episode."""
        seen: dict[str, int] = {}
        for obj, label in zip(self.objects, self.labels, strict=True):
            seen[obj] = int(REWARD_CLASSES[int(label)])
        if len(seen) == 3:
            return Hypothesis.from_rewards(seen)
        if all(TRUE_HYPOTHESIS.reward(o) == r for o, r in seen.items()):
            return TRUE_HYPOTHESIS
        raise ValueError(f"cannot tell the true ranking from the rewards seen: {seen}")


def event_predictions(
    model: MappingModel, episode: EpisodeData, anchors: str = "step"
) -> EventPredictions:
    """Class probabilities per reward event. An event's windows (one per pooled frame of its
    step, by default) are combined by averaging their log-probabilities: one update per event,
    however long its step was shown."""
    feats = episode.features.with_window(model.features.k, model.features.l)
    model.check_features(feats.config)
    w = episode.windows(model.features, anchors)  # type: ignore[arg-type]
    events = episode.timeline.events()
    if len(w) == 0:
        return EventPredictions([], np.zeros((0, 3)), np.zeros(0, np.int64), len(events))
    p = model.predict(w.fau, w.head, model.features)
    objects, probs, labels = [], [], []
    for e in np.unique(w.event):
        rows = w.event == e
        logp = np.log(np.clip(p[rows], 1e-12, 1.0)).mean(axis=0)
        q = np.exp(logp - logp.max())
        probs.append(q / q.sum())
        objects.append(events[int(e)].object)
        labels.append(int(w.label[rows][0]))
    return EventPredictions(objects, np.array(probs), np.array(labels), len(events) - len(objects))


def tau_trace(
    pred: EventPredictions, checkpoints: Sequence[int] = CHECKPOINTS, weight: float = 1.0
) -> dict[str, Any]:
    """Tau of the MAP ranking after n events (n in checkpoints that the episode reaches) and
    after all, with the final entropy and MAP."""
    truth = pred.truth() if len(pred.objects) else TRUE_HYPOTHESIS
    belief = Belief.uniform()
    after: dict[str, float] = {}
    for n, (obj, p) in enumerate(zip(pred.objects, pred.probs, strict=True), start=1):
        belief.update(obj, p, weight)
        if n in checkpoints:
            after[str(n)] = belief.tau(truth, ties="mean")
    return {
        "tau": belief.tau(truth, ties="mean"),
        "tau_after": after,
        "entropy": belief.entropy(),
        "map": str(belief.map()),
        "events": len(pred.objects),
        "skipped": pred.skipped,
        "truth": str(truth),
    }


def wilcoxon_greater(values: Sequence[float]) -> float:
    """One-sided Wilcoxon signed-rank p-value for 'the median is above 0'."""
    v = np.asarray(values, dtype=float)
    if np.all(v == 0) or len(v) == 0:
        return 1.0
    return float(wilcoxon(v, alternative="greater").pvalue)


def summarise(taus: Sequence[float]) -> dict[str, Any]:
    taus = [float(t) for t in taus]
    return {
        "mean_tau": float(np.mean(taus)),
        "median_tau": float(np.median(taus)),
        "wilcoxon_p": wilcoxon_greater(taus),
        "n": len(taus),
        "share_tau_1": float(np.mean(np.isclose(taus, 1.0))),
    }


def evaluate_holdout(
    model: MappingModel,
    data: dict[EpisodeKey, EpisodeData],
    holdout: dict[str, str],
    checkpoints: Sequence[int] = CHECKPOINTS,
    seed: int = 0,
    anchors: str = "step",
) -> dict[str, Any]:
    """Per-participant holdout tau, its summary, and the random-ranking baseline."""
    rng = np.random.default_rng([seed, 0xBA5E])
    rows = {}
    for pid in sorted(holdout):
        pred = event_predictions(model, data[(pid, holdout[pid])], anchors)
        row = tau_trace(pred, checkpoints)
        row["episode"] = holdout[pid]
        row["accuracy"] = (
            float((pred.probs.argmax(1) == pred.labels).mean()) if len(pred.labels) else None
        )
        truth = pred.truth() if len(pred.objects) else TRUE_HYPOTHESIS
        row["random_tau"] = kendall_tau(HYPOTHESES[int(rng.integers(len(HYPOTHESES)))], truth)
        rows[pid] = row
    taus = [r["tau"] for r in rows.values()]
    after = {}
    for n in checkpoints:
        vals = [r["tau_after"][str(n)] for r in rows.values() if str(n) in r["tau_after"]]
        if vals:
            after[str(n)] = summarise(vals)
    return {
        "participants": rows,
        "model": summarise(taus),
        "after_events": after,
        "random_baseline": summarise([r["random_tau"] for r in rows.values()]),
    }


def prior_experiment(
    model: MappingModel,
    data: dict[EpisodeKey, EpisodeData],
    holdout: dict[str, str],
    n_events: Sequence[int] = (0, 1, 2, 5, 10, 20, 50, 100),
    repetitions: int = 100,
    seed: int = 0,
    lam: float = 3.0,
) -> dict[str, Any]:
    """Thesis 5.1.4: recover the true ranking from 7 priors with the mapping's holdout
    predictions (pooled over participants), sampled without replacement; tau of the MAP and
    KL(soft truth || belief) after n events, 100 repetitions."""
    objects, probs = [], []
    for pid in sorted(holdout):
        pred = event_predictions(model, data[(pid, holdout[pid])])
        objects += pred.objects
        probs.append(pred.probs)
    pool = np.concatenate(probs)
    n_events = [n for n in n_events if n <= len(objects)]
    rng = np.random.default_rng(seed)
    priors = [("uniform", None)] + [
        (k, p) for k in ("worst", "best", "second_best") for p in (0.5, 0.9)
    ]
    out = {}
    for kind, p in priors:
        curves = prior_recovery(
            pool, objects, kind, p, n_events, repetitions, rng, lam, ties="mean"
        )
        name = kind if p is None else f"{kind} {p}"
        out[name] = {
            "tau_mean": curves.tau.mean(0).tolist(),
            "tau_sd": curves.tau.std(0).tolist(),
            "kl_mean": curves.kl.mean(0).tolist(),
            "kl_sd": curves.kl.std(0).tolist(),
        }
    return {
        "n_events": list(n_events),
        "repetitions": repetitions,
        "lambda": lam,
        "pool_events": len(objects),
        "priors": out,
    }
