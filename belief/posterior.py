"""The belief: a posterior over the six reward-ranking hypotheses, kept in log space.

Bayes' rule over hypotheses m (thesis 5.1.1): after an event with object o whose reaction the
mapping network scores with class probabilities p (length 3, class order -5, -1, +6),

    log b(m) <- log b(m) + w * log max(p[m(o)], floor),   then renormalise (log-sum-exp),

where w is a likelihood weight (a temperature; w = 1 is plain Bayes, heavier weights converge
faster). The original online agent multiplied exp(p) instead, capping each event's effect on a
log-odds at 1; we use log-probabilities.

Semantics: ``update`` and ``update_many`` change the belief IN PLACE and return ``self`` (so
calls chain); everything else reads. Use ``copy()`` to keep a snapshot. Invalid input raises
``ValueError`` before anything changes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .rankings import (
    CLASS_TABLE,
    HYPOTHESES,
    N_CLASSES,
    N_HYPOTHESES,
    TRUE_HYPOTHESIS,
    Hypothesis,
    ObjectLike,
    object_index,
    taus,
)

# Why a floor: the network's softmax can be (numerically) 0 for a class, and one such
# overconfident prediction would send log b(m) to -inf for every hypothesis giving that
# class to the object - a hypothesis no later evidence could ever revive. Flooring at 1e-6
# caps one event's damage at log(1e-6) ~ -13.8 nats.
DEFAULT_FLOOR = 1e-6

# Tolerance on sum(probs) == 1: softmax outputs in float32 drift by ~1e-7; 1e-4 still catches
# logits or unnormalised scores passed by mistake.
SUM_TOLERANCE = 1e-4

# Hypotheses within this many nats of the best log-probability count as tied for the MAP.
TIE_TOLERANCE = 1e-12


def _check_floor(floor: float) -> float:
    floor = float(floor)
    if not (math.isfinite(floor) and 0.0 < floor < 1.0):
        raise ValueError(f"floor must be a finite number in (0, 1); got {floor!r}")
    return floor


def _check_weight(weight: float, what: str = "weight") -> float:
    try:
        weight = float(weight)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a finite number >= 0; got {weight!r}") from None
    if not math.isfinite(weight) or weight < 0.0:
        raise ValueError(f"{what} must be a finite number >= 0; got {weight!r}")
    return weight


def check_distribution(values: Any, length: int, what: str) -> np.ndarray:
    """``values`` as a float array of ``length`` probabilities, or a ValueError saying why not.

    Refuses a wrong length, NaN/inf, negative values and a sum off 1 by more than 1e-4.
    """
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be {length} numbers; got {values!r}") from None
    if arr.shape != (length,):
        raise ValueError(f"{what} must have length {length}; got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite (no NaN or inf); got {arr.tolist()}")
    if np.any(arr < 0):
        raise ValueError(f"{what} must be non-negative; got {arr.tolist()}")
    total = float(arr.sum())
    if abs(total - 1.0) > SUM_TOLERANCE:
        raise ValueError(
            f"{what} must sum to 1 (within {SUM_TOLERANCE:g}); got sum {total:.6g} "
            f"for {arr.tolist()}"
        )
    return arr


def normalise_log(log_values: np.ndarray) -> np.ndarray:
    """Subtract log-sum-exp along the last axis, so exp() of each row sums to 1."""
    top = np.max(log_values, axis=-1, keepdims=True)
    lse = top + np.log(np.sum(np.exp(log_values - top), axis=-1, keepdims=True))
    return log_values - lse


def _check_rng(rng: Any) -> np.random.Generator:
    # A seed would do too, but a fresh default_rng(seed) per call breaks every tie the same
    # way each time; one Generator threaded through the run does not.
    if not isinstance(rng, np.random.Generator):
        raise TypeError(
            "breaking MAP ties needs a numpy.random.Generator (e.g. np.random.default_rng(seed)); "
            f"got {rng!r}"
        )
    return rng


def map_ties(log_probs: np.ndarray) -> np.ndarray:
    """Boolean mask of the hypotheses tied for the MAP: within 1e-12 nats of the row's max."""
    log_probs = np.asarray(log_probs, dtype=float)
    top = np.max(log_probs, axis=-1, keepdims=True)
    return log_probs >= top - TIE_TOLERANCE


def map_indices(log_probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """MAP index of each row, ties broken uniformly at random with ``rng``.

    There is no deterministic tie rule on purpose: ``HYPOTHESES`` starts with the truth, so
    "lowest index wins" would hand every tie to the truth (a uniform belief, or passenger-only
    evidence that leaves the true and second-best rankings exactly tied, would "find" it).
    Draws one uniform per hypothesis and row, tied or not, so the stream ``rng`` leaves behind
    does not depend on the data.
    """
    gen = _check_rng(rng)
    tied = map_ties(log_probs)
    keys = gen.random(tied.shape)
    # The largest key among the tied: each tied hypothesis equally likely.
    return np.argmax(np.where(tied, keys, -1.0), axis=-1)


TIE_RULES: tuple[str, ...] = ("mean", "random")


def map_taus(
    log_probs: np.ndarray,
    tau_table: np.ndarray,
    ties: str = "mean",
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Tau of the MAP hypothesis of each row, given the tau of every hypothesis.

    ``ties="mean"`` (default; use it for evaluation) averages the tau of all tied hypotheses:
    an uninformed belief scores 0, and a belief tied between the truth and the second best
    scores (1 + 1/3) / 2 - the expected tau of a fair pick, with no sampling noise.
    ``ties="random"`` scores one fair pick per row, drawn with ``rng`` (what an acting agent
    that took the MAP would have scored). There is no "lowest index" rule: index 0 is the
    truth, so it would score every tie as a success.
    """
    tau_table = np.asarray(tau_table, dtype=float)
    if ties == "mean":
        tied = map_ties(log_probs)
        return (tied * tau_table).sum(axis=-1) / tied.sum(axis=-1)
    if ties == "random":
        if rng is None:
            raise ValueError("ties='random' needs an rng (a numpy.random.Generator)")
        return tau_table[map_indices(log_probs, rng)]
    raise ValueError(f"ties must be one of {TIE_RULES}; got {ties!r}")


def soft_truth(lam: float, truth: Hypothesis = TRUE_HYPOTHESIS) -> np.ndarray:
    """The soft true belief t(m) = exp(lam * tau_m) / Z, tau_m = Kendall tau of m vs ``truth``.

    lam = 0 is uniform; large lam concentrates on ``truth``.
    """
    lam = float(lam)
    if not math.isfinite(lam):
        raise ValueError(f"lam must be finite; got {lam!r}")
    with np.errstate(over="ignore"):  # |lam| near the float limit: the others' weights are 0
        return np.exp(normalise_log(lam * taus(truth)))


def kl_divergence(t: np.ndarray, log_b: np.ndarray) -> np.ndarray:
    """KL(t || b) = sum_m t(m) (log t(m) - log b(m)) along the last axis (inf where b = 0 < t).

    A hypothesis with t(m) = 0 adds nothing (0 log 0 = 0): a sharp soft truth (large lambda)
    underflows to exact zeros, which must not turn the sum into NaN. Clipped at 0 against
    rounding.
    """
    t = np.asarray(t, dtype=float)
    log_b = np.asarray(log_b, dtype=float)
    t, log_b = np.broadcast_arrays(t, log_b)
    terms = np.zeros(t.shape)
    mass = t > 0
    with np.errstate(divide="ignore"):
        terms[mass] = t[mass] * (np.log(t[mass]) - log_b[mass])
    return np.maximum(np.sum(terms, axis=-1), 0.0)


class Belief:
    """A posterior over ``HYPOTHESES``, stored as normalised log-probabilities.

    Build one with ``Belief.uniform()``, ``Belief.from_prior(probs)`` or ``belief.prior(kind,
    p)``. A hypothesis with prior 0 has log-probability -inf and stays impossible.
    """

    __slots__ = ("_log", "floor")

    def __init__(self, log_probs: Any = None, *, floor: float = DEFAULT_FLOOR) -> None:
        """From (possibly unnormalised) log-probabilities; ``None`` means uniform."""
        self.floor = _check_floor(floor)
        if log_probs is None:
            log = np.full(N_HYPOTHESES, -math.log(N_HYPOTHESES))
        else:
            log = np.asarray(log_probs, dtype=float)
            if log.shape != (N_HYPOTHESES,):
                raise ValueError(f"log_probs must have length {N_HYPOTHESES}; got {log.shape}")
            if np.any(np.isnan(log)) or np.any(log == np.inf) or np.all(log == -np.inf):
                raise ValueError(
                    "log_probs must be finite or -inf, with at least one finite; "
                    f"got {log.tolist()}"
                )
            log = normalise_log(log)
        self._log = log

    @classmethod
    def uniform(cls, *, floor: float = DEFAULT_FLOOR) -> Belief:
        """Every hypothesis 1/6."""
        return cls(None, floor=floor)

    @classmethod
    def from_prior(cls, probs: Any, *, floor: float = DEFAULT_FLOOR) -> Belief:
        """From prior probabilities over ``HYPOTHESES`` (length 6, >= 0, summing to 1)."""
        arr = check_distribution(probs, N_HYPOTHESES, "prior probs")
        with np.errstate(divide="ignore"):  # a zero prior is allowed: log 0 = -inf
            return cls(np.log(arr), floor=floor)

    # --- reading -------------------------------------------------------------------------

    @property
    def log_probs(self) -> np.ndarray:
        """Normalised log-probabilities, in ``HYPOTHESES`` order (a copy)."""
        return self._log.copy()

    @property
    def probs(self) -> np.ndarray:
        """Probabilities, in ``HYPOTHESES`` order."""
        return np.exp(self._log)

    def map_ties(self) -> tuple[int, ...]:
        """Indices of the hypotheses tied for the MAP (within 1e-12 nats), ascending.

        Deterministic, for reporting: a uniform belief gives all six.
        """
        return tuple(int(i) for i in np.flatnonzero(map_ties(self._log)))

    def map_index(self, rng: np.random.Generator) -> int:
        """Index of the MAP hypothesis, ties broken uniformly at random with ``rng``.

        ``rng`` is required, even when the MAP is clear: whether a belief is tied depends on
        the data (passenger-only evidence leaves the true and the second-best ranking exactly
        tied), so a caller that could omit it would meet the tie case untested. There is no
        deterministic fallback, since the lowest index is the truth. Use ``map_ties()`` to
        report every tied hypothesis, ``tau(ties="mean")`` to score them, and
        ``belief.choose_ranking`` for an agent that should keep its ranking while still tied.
        """
        return int(map_indices(self._log, rng))

    def map(self, rng: np.random.Generator) -> Hypothesis:
        """The MAP hypothesis, ties broken uniformly at random with ``rng`` (see ``map_index``)."""
        return HYPOTHESES[self.map_index(rng)]

    def entropy(self) -> float:
        """Shannon entropy in nats: 0 (certain) .. log 6 = 1.792 (uniform)."""
        p = self.probs
        nz = p > 0  # 0 log 0 = 0
        value = float(-np.sum(p[nz] * self._log[nz]))
        return min(max(value, 0.0), math.log(N_HYPOTHESES))

    def tau(
        self,
        truth: Hypothesis = TRUE_HYPOTHESIS,
        ties: str = "mean",
        rng: np.random.Generator | None = None,
    ) -> float:
        """Kendall's tau of the MAP hypothesis against ``truth`` (the headline metric).

        A tied MAP is scored by the mean tau of the tied hypotheses (``ties="mean"``, the
        default), or by one fair pick with ``ties="random"`` and an ``rng`` (see ``map_taus``).
        """
        return float(map_taus(self._log, taus(truth), ties, rng))

    def kl_from_soft_truth(self, lam: float, truth: Hypothesis = TRUE_HYPOTHESIS) -> float:
        """KL(t || b) with the soft true belief t(m) = exp(lam * tau_m) / Z (see soft_truth).

        0 iff the belief equals t; +inf if the belief rules out a hypothesis entirely. Note
        that it also grows when the belief is SHARPER than t (even on the truth): -t(m) log b(m)
        for the wrong rankings. So it falls as evidence arrives, then rises again once the
        belief is more confident than t; tau of the MAP is the monotone metric.
        """
        return float(kl_divergence(soft_truth(lam, truth), self._log))

    def sample(self, rng: np.random.Generator | int | None = None) -> Hypothesis:
        """Draw a hypothesis with probability b(m) (for Thompson sampling)."""
        rng = np.random.default_rng(rng)
        p = self.probs
        return HYPOTHESES[int(rng.choice(N_HYPOTHESES, p=p / p.sum()))]

    def copy(self) -> Belief:
        """An independent copy."""
        new = Belief.__new__(Belief)
        new._log = self._log.copy()
        new.floor = self.floor
        return new

    # --- updating (in place) -----------------------------------------------------------------

    def log_likelihoods(self, objs: Sequence[ObjectLike], probs_matrix: Any) -> np.ndarray:
        """Per-event log-likelihoods, shape (n events, 6): log max(P[i, m(o_i)], floor).

        Validates every row first (a ValueError names the bad row).
        """
        objs = list(objs)
        try:
            mat = np.asarray(probs_matrix, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"probs_matrix must be numbers; got {probs_matrix!r}") from None
        if mat.ndim != 2 or mat.shape[1] != N_CLASSES or mat.shape[0] != len(objs):
            raise ValueError(
                f"probs_matrix must have shape ({len(objs)}, {N_CLASSES}) for {len(objs)} "
                f"objects; got {mat.shape}"
            )
        idx = np.empty(len(objs), dtype=np.intp)
        for i, (obj, row) in enumerate(zip(objs, mat, strict=True)):
            try:
                idx[i] = object_index(obj)
                check_distribution(row, N_CLASSES, "probs")
            except ValueError as err:
                raise ValueError(f"event {i}: {err}") from None
        logp = np.log(np.maximum(mat, self.floor))
        # CLASS_TABLE[:, o].T[i, m] = class hypothesis m gives event i's object.
        return np.take_along_axis(logp, CLASS_TABLE[:, idx].T, axis=1)

    def update(self, obj: ObjectLike, probs: Any, weight: float = 1.0) -> Belief:
        """One event: log b(m) += weight * log max(probs[m(obj)], floor); renormalise.

        ``probs``: the mapping's class probabilities (length 3: -5, -1, +6). Returns self.
        """
        o = object_index(obj)
        p = check_distribution(probs, N_CLASSES, "probs")
        w = _check_weight(weight)
        logp = np.log(np.maximum(p, self.floor))
        self._log = normalise_log(self._log + w * logp[CLASS_TABLE[:, o]])
        return self

    def update_many(
        self, objs: Sequence[ObjectLike], probs_matrix: Any, weight: float | Any = 1.0
    ) -> Belief:
        """Many events at once; equal (up to rounding) to ``update`` on each in turn.

        ``weight``: one number, or one per event. All input is checked before the belief
        changes. Returns self.
        """
        objs = list(objs)
        ll = self.log_likelihoods(objs, probs_matrix)
        if np.ndim(weight) == 0:
            w = np.full(len(objs), _check_weight(weight))
        else:
            w = np.asarray(weight, dtype=float)
            if w.shape != (len(objs),):
                raise ValueError(
                    f"weight must be one number or {len(objs)} (one per event); got {w.shape}"
                )
            for i, wi in enumerate(w):
                _check_weight(wi, f"weight[{i}]")
        if len(objs):
            self._log = normalise_log(self._log + w @ ll)
        return self

    def __repr__(self) -> str:
        probs = ", ".join(f"{p:.3f}" for p in self.probs)
        tied = self.map_ties()
        top = str(HYPOTHESES[tied[0]]) if len(tied) == 1 else f"tied {list(tied)}"
        return f"Belief([{probs}], map={top}, entropy={self.entropy():.3f})"
