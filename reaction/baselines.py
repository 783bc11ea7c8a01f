"""Baselines for the reaction mapping: a pooled logistic regression and the ideal observer.

- :class:`PooledLogistic`: a multinomial logistic regression on a few numbers per window: the
  max and the mean over the window's frames of the 35 FAU values and of the nod and shake
  energies (74 in all), standardised on the training windows, classes balanced. The max says
  whether a gesture showed at all, the mean how long it lasted (a blink or a flicker of the
  tracker is short, a frown is not); on the default model's early-stopping parts the means
  raised balanced accuracy from 0.45 to 0.47 at no cost in cross-entropy. It has the
  ``predict(fau, head, feature_config)`` and ``check_features`` that
  :class:`reaction.events.EventScorer` calls, so its per-event probabilities come from the very
  path the mapping's do (same windows, same pooling of log-probabilities).
- :func:`ideal_posterior`: the class posterior of the Bayes-optimal reader that sees an event's
  latent reaction exactly (whether there was one, its gestures, its intensity) and knows the
  participant's parameters (the reader of :func:`reaction.simulator.ideal_observer`);
  :func:`latent_event_reactions` redraws a simulated episode's reactions to its reward events
  from the participant's seed, as ``SimulatedParticipant.watch`` drew them.

Pure logic, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from sklearn.linear_model import LogisticRegression
from threadpoolctl import threadpool_limits

from reaction.align import LabelledWindows
from reaction.features import N_FAU, FeatureConfig
from reaction.mapping import FeatureMismatchError
from reaction.simulator import (
    Participant,
    Reaction,
    ReactionModel,
    SimulatedParticipant,
    reaction_log_likelihoods,
)
from reaction.timeline import REWARD_CLASSES, Timeline

N_CLASSES = len(REWARD_CLASSES)
N_POOLED = 2 * (N_FAU + 2)
"""Pooled features per window: max and mean of the 35 FAU values and the 2 energies."""


class BaselineError(ValueError):
    """A baseline cannot be fitted on the data given (e.g. a reward class without windows)."""


def pooled_features(fau: np.ndarray, head: np.ndarray) -> np.ndarray:
    """(M, W, 35) FAU and (M, W, 54) head windows -> (M, 74): max then mean over the frames of
    the FAU values and the nod and shake energies (head columns 0 and 1)."""
    fau = np.asarray(fau, dtype=np.float64)
    head = np.asarray(head, dtype=np.float64)
    if fau.ndim == 2:  # one window
        fau, head = fau[None], head[None]
    energy = head[:, :, :2]
    return np.concatenate([fau.max(1), energy.max(1), fau.mean(1), energy.mean(1)], axis=1)


@dataclass(frozen=True)
class LogisticConfig:
    """How :class:`PooledLogistic` is fitted (saved in the evaluation report)."""

    c_grid: tuple[float, ...] = (0.001, 0.01, 0.1, 1.0)  # inverse L2 strengths tried
    c: float = 0.01  # used when there is no selection set to choose from the grid
    max_iter: int = 2000
    seed: int = 0

    def __post_init__(self) -> None:
        values = (*self.c_grid, self.c)
        if not self.c_grid or not all(math.isfinite(v) and v > 0 for v in values):
            raise ValueError("c_grid and c must be finite and > 0 (and c_grid not empty)")
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class PooledLogistic:
    """Multinomial logistic regression on pooled window features, a drop-in predictor for
    :class:`reaction.events.EventScorer`. ``fit`` first; ``predict`` gives (B, 3) class
    probabilities in the class order -5, -1, +6."""

    features: FeatureConfig
    config: LogisticConfig = field(default_factory=LogisticConfig)
    chosen_c: float | None = None
    selection: dict[str, float] = field(default_factory=dict)  # C -> selection NLL
    windows: dict[str, int] = field(default_factory=dict)  # windows fitted / selected on
    _mean: np.ndarray | None = field(default=None, repr=False)
    _scale: np.ndarray | None = field(default=None, repr=False)
    _fitted: LogisticRegression | None = field(default=None, repr=False)

    def fit(self, train: LabelledWindows, select: LabelledWindows | None = None) -> PooledLogistic:
        """Fit on ``train``. With a non-empty ``select`` (the mapping's early-stopping
        windows), C is the grid value whose fit has the lowest mean cross-entropy on it; the
        fit kept is that one, on ``train`` only, as the mapping kept its epoch. Without one,
        ``config.c``."""
        labels = np.asarray(train.label, dtype=np.int64)
        missing = sorted(set(range(N_CLASSES)) - set(labels.tolist()))
        if missing:
            names = ", ".join(f"{REWARD_CLASSES[c]:+g}" for c in missing)
            raise BaselineError(f"no training window of the reward class(es) {names}")
        x = pooled_features(train.fau, train.head)
        self._mean = x.mean(0)
        scale = x.std(0)
        self._scale = np.where(scale > 1e-9, scale, 1.0)  # a constant feature stays 0
        z = (x - self._mean) / self._scale
        self.windows = {"train": len(labels), "select": 0 if select is None else len(select)}
        self.selection = {}
        # one BLAS thread: on a busy machine more make these small fits ~40x slower
        with threadpool_limits(1):
            if select is None or len(select) == 0:
                self.chosen_c = self.config.c
                self._fitted = self._fit_one(z, labels, self.config.c)
                return self
            zs = (pooled_features(select.fau, select.head) - self._mean) / self._scale
            ys = np.asarray(select.label, dtype=np.int64)
            best = None
            for c in self.config.c_grid:
                fitted = self._fit_one(z, labels, c)
                p = np.clip(fitted.predict_proba(zs)[np.arange(len(ys)), ys], 1e-12, None)
                nll = float(-np.log(p).mean())
                self.selection[f"{c:g}"] = nll
                if best is None or nll < best[0] - 1e-12:
                    best = (nll, c, fitted)
        _, self.chosen_c, self._fitted = best
        return self

    def _fit_one(self, z: np.ndarray, labels: np.ndarray, c: float) -> LogisticRegression:
        model = LogisticRegression(
            C=c, class_weight="balanced", max_iter=self.config.max_iter,
            random_state=self.config.seed,
        )  # fmt: skip
        return model.fit(z, labels)

    def check_features(self, config: FeatureConfig) -> None:
        """Refuse features made with another configuration (as ``MappingModel`` does)."""
        if config != self.features:
            raise FeatureMismatchError(
                f"features do not match the baseline's ({config} against {self.features})"
            )

    def predict(
        self, fau: np.ndarray, head: np.ndarray, feature_config: FeatureConfig
    ) -> np.ndarray:
        """Class probabilities (B, 3) for windows (B, W, 35) and (B, W, 54)."""
        self.check_features(feature_config)
        if self._fitted is None:
            raise RuntimeError("PooledLogistic.predict before fit")
        z = (pooled_features(fau, head) - self._mean) / self._scale
        with threadpool_limits(1):
            return self._fitted.predict_proba(z).astype(np.float64)

    def describe(self) -> dict[str, Any]:
        """What was fitted, for a report."""
        return {
            "features": "max and mean over the window's frames of the 35 FAU values and the"
            " nod and shake energies, standardised",
            "n_features": N_POOLED,
            "config": self.config.to_dict(),
            "chosen_c": self.chosen_c,
            "selection_cross_entropy": dict(self.selection),
            "windows": dict(self.windows),
        }


# --- the ideal observer -------------------------------------------------------------------------


def ideal_posterior(
    model: ReactionModel, person: Participant, reaction: Reaction | None
) -> np.ndarray:
    """(3,) posterior over the reward classes (equal priors) of an event whose latent reaction
    is ``reaction`` (None: the participant did not react), for a reader who knows ``person``'s
    parameters: the likelihood of reacting or not, of the gestures drawn from the negative or
    positive habits (mixed with the amused habits for a participant amused by crashes), and of
    the intensity under each class's uniform jitter."""
    latent = None if reaction is None else (reaction.gestures, reaction.intensity)
    log_like = reaction_log_likelihoods(model, person, latent)
    q = np.exp(log_like - log_like.max())
    return q / q.sum()


def latent_event_reactions(
    model: ReactionModel, person_seed: int, participant_id: str, timeline: Timeline, watch_seed: int
) -> tuple[Participant, list[Reaction]]:
    """The participant and every reaction ``SimulatedParticipant(model, person_seed,
    participant_id).watch(timeline, seed=watch_seed)`` drew (reward events first, then near
    misses and idle ones; ``Reaction.event`` indexes ``timeline.events()``). Each is drawn
    from a generator of its own, keyed by what it answers, so they need no frames; a caller
    that must be sure they are the recorded ones checks them against the recording (e.g. its
    gesture annotations)."""
    person = SimulatedParticipant(model, seed=person_seed, participant_id=participant_id)
    return person.params, person.reactions(timeline, watch_seed)


def reactions_by_event(reactions: list[Reaction], n_events: int) -> list[Reaction | None]:
    """Per reward event (index in ``timeline.events()``), its reaction or None."""
    out: list[Reaction | None] = [None] * n_events
    for r in reactions:
        if r.cause == "event" and r.event is not None:
            out[r.event] = r
    return out
