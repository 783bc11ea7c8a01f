"""Offline evaluation of a reaction mapping: from holdout reactions to reward rankings (thesis 5.1).

For each participant, the mapping's predictions for the reward events of their holdout
episode update a uniform belief over the 6 rankings, event by event; the Kendall tau of the
MAP ranking against the truth is the score, after every event (the curve), after 5, 10, 25,
50 and after all events; a MAP tied between hypotheses scores the mean tau of the tied ones,
so that no tie rule can flatter it. Each event is read by the one per-event path
(:class:`reaction.events.EventScorer`) that a live agent uses. A participant none of whose
events has a usable window is reported and left out (a tau of 0 would be a score the mapping
never earned); with none left there is nothing to evaluate. Across participants, a one-sided
Wilcoxon signed-rank test asks whether tau > 0; with n participants (whose tau is not 0) its
p-value cannot go below 1/2^n, which the summary states. The random baseline is a uniformly
random ranking, its tau averaged over many seeded draws per participant.

Every evaluation also judges the per-event probabilities (calibration): balanced accuracy,
cross-entropy and expected calibration error over the holdout events, the reliability table,
and, for a model with a temperature, the same for its raw (T = 1) probabilities, with what
either does to the belief (tau and KL from the soft truth after 5, 10 and 25 events). The
baselines (:func:`compare_baselines`) read exactly the same events through the same belief
update: a pooled logistic regression trained on the mapping's own training parts, the random
ranking, and for simulated datasets the ideal observer that sees every latent reaction. This
module wires reaction (torch) and belief (numpy) together, which is why it lives in app/.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
from scipy.stats import wilcoxon

from belief import (
    DEFAULT_LAMBDA,
    HYPOTHESES,
    TRUE_HYPOTHESIS,
    Belief,
    Hypothesis,
    kendall_tau,
    prior_recovery,
    taus,
)
from reaction.baselines import (
    BaselineError,
    LogisticConfig,
    PooledLogistic,
    ideal_posterior,
    latent_event_reactions,
    reactions_by_event,
)
from reaction.calibration import (
    apply_temperature,
    balanced_accuracy,
    expected_calibration_error,
    negative_log_likelihood,
    reliability_bins,
)
from reaction.dataset import Dataset, reaction_params_problem
from reaction.events import DROP_REASONS, Anchors, EventScorer
from reaction.mapping import MappingModel
from reaction.schema import GESTURES
from reaction.simulator import Reaction, ReactionModel
from reaction.timeline import REWARD_CLASSES
from reaction.training import (
    EpisodeData,
    EpisodeKey,
    Part,
    episodes_by_participant,
    final_split,
    gather,
)

CHECKPOINTS: tuple[int, ...] = (5, 10, 25, 50)
RANDOM_RANKING_TAU = float(np.mean([kendall_tau(h, TRUE_HYPOTHESIS) for h in HYPOTHESES]))
"""The expected tau of a uniformly random ranking (0: the six taus are symmetric)."""
RANDOM_DRAWS = 1000
"""Random rankings drawn per participant for the random baseline (its tau is their mean)."""
BELIEF_CHECKPOINTS: tuple[int, ...] = (5, 10, 25)
"""Events after which the belief's tau and KL are compared across probability versions."""
CALIBRATION_BINS = 10


@contextlib.contextmanager
def inference_threads(n: int = 1) -> Iterator[None]:
    """Run torch on ``n`` threads meanwhile: one event's few windows are far too small to gain
    from more, and on a busy machine extra threads make each forward pass ~30x slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class EvaluationError(ValueError):
    """Nothing that can be evaluated (no usable event); the caller names the dataset."""


@dataclass(frozen=True)
class EventPredictions:
    """One episode's reward events as the mapping reads them (usable events only)."""

    objects: list[str]
    probs: np.ndarray  # (E, 3) class probabilities, class order -5, -1, +6
    labels: np.ndarray  # (E,) true classes
    skipped: int  # events with no usable window (face lost, outside the recording)
    truth: Hypothesis  # read from every reward event of the episode, usable or not
    windows: list[int] = field(default_factory=list)  # (E,) windows pooled per event
    dropped: dict[str, int] = field(default_factory=dict)  # windows left out, by reason
    events: list[int] = field(default_factory=list)  # (E,) index in timeline.events()

    def with_probs(self, probs: np.ndarray) -> EventPredictions:
        """The same events read with other probabilities (a baseline's, a temperature's)."""
        probs = np.asarray(probs, dtype=np.float64).reshape(len(self.objects), 3)
        return replace(self, probs=probs)


def episode_truth(objects: Sequence[str | None], labels: Sequence[int]) -> Hypothesis:
    """The true ranking, read from which object paid which reward in an episode."""
    seen: dict[str, int] = {}
    for obj, label in zip(objects, labels, strict=True):
        if obj is not None:
            seen[obj] = int(REWARD_CLASSES[int(label)])
    if len(seen) == 3:
        try:
            return Hypothesis.from_rewards(seen)
        except ValueError:
            pass  # two objects with one reward: not a ranking
    elif all(TRUE_HYPOTHESIS.reward(o) == r for o, r in seen.items()):
        return TRUE_HYPOTHESIS
    raise EvaluationError(f"cannot tell the true ranking from the rewards seen: {seen}")


def event_predictions(
    model: MappingModel, episode: EpisodeData, anchors: Anchors = "step"
) -> EventPredictions:
    """Class probabilities per reward event, one event at a time through the per-event path
    (see :mod:`reaction.events`: every pooled frame of the event's step anchors a window, by
    default, and their log-probabilities are averaged). ``model`` is a MappingModel or any
    predictor with its ``predict`` and ``check_features`` (e.g.
    :class:`reaction.baselines.PooledLogistic`)."""
    scorer = EventScorer(model, anchors)
    source = episode.features.with_window(model.features.k, model.features.l)
    offset = episode.timeline.clock_offset
    events = episode.timeline.events()
    truth = episode_truth([e.object for e in events], [e.label for e in events])
    objects, probs, labels, windows, index = [], [], [], [], []
    dropped = dict.fromkeys(DROP_REASONS, 0)
    for i, event in enumerate(events):
        score = scorer.score(event, offset, source)
        for reason, count in score.dropped.items():
            dropped[reason] += count
        if score.probs is None:
            continue
        objects.append(event.object)
        probs.append(score.probs)
        labels.append(event.label)
        windows.append(score.windows)
        index.append(i)
    return EventPredictions(
        objects,
        np.array(probs).reshape(len(probs), 3),
        np.array(labels, dtype=np.int64),
        len(events) - len(objects),
        truth,
        windows,
        dropped,
        index,
    )


def tau_trace(
    pred: EventPredictions, checkpoints: Sequence[int] = CHECKPOINTS, weight: float = 1.0
) -> dict[str, Any]:
    """Tau of the MAP ranking after every event (``tau_curve``), after n events for the
    checkpoints the episode reaches, and after all, with the final entropy and MAP."""
    belief = Belief.uniform()
    curve = []
    for obj, p in zip(pred.objects, pred.probs, strict=True):
        belief.update(obj, p, weight)
        curve.append(belief.tau(pred.truth, ties="mean"))
    tied = belief.map_ties()
    return {
        "tau": belief.tau(pred.truth, ties="mean"),
        "tau_after": {str(n): curve[n - 1] for n in checkpoints if n <= len(curve)},
        "tau_curve": curve,
        "entropy": belief.entropy(),
        "map": " | ".join(str(HYPOTHESES[i]) for i in tied),
        "map_tied": len(tied),
        "events": len(pred.objects),
        "skipped": pred.skipped,
        "dropped_windows": dict(pred.dropped),
        "truth": str(pred.truth),
    }


def wilcoxon_greater(values: Sequence[float]) -> float:
    """One-sided Wilcoxon signed-rank p-value for 'the median is above 0'."""
    v = np.asarray(values, dtype=float)
    if np.all(v == 0) or len(v) == 0:
        return 1.0
    return float(wilcoxon(v, alternative="greater").pvalue)


def smallest_p(values: Sequence[float]) -> float:
    """The smallest p-value the one-sided exact Wilcoxon test can give on these values: all
    n non-zero values positive gives 1/2^n (zeros are left out of the test)."""
    n = int(np.count_nonzero(np.asarray(values, dtype=float)))
    return 0.5**n


def summarise(taus: Sequence[float]) -> dict[str, Any]:
    taus = [float(t) for t in taus]
    if not taus:
        raise EvaluationError("no participant to summarise")
    return {
        "mean_tau": float(np.mean(taus)),
        "median_tau": float(np.median(taus)),
        "wilcoxon_p": wilcoxon_greater(taus),
        "smallest_p": smallest_p(taus),
        "n": len(taus),
        "n_nonzero": int(np.count_nonzero(taus)),
        "share_tau_1": float(np.mean(np.isclose(taus, 1.0))),
    }


def p_note(summary: dict[str, Any]) -> str:
    """Why a p-value may not go below a level: '' when enough participants can show p < 0.01."""
    floor, n, nz = summary["smallest_p"], summary["n"], summary["n_nonzero"]
    if floor < 0.01:
        return ""
    who = f"{n} participants" if nz == n else f"{nz} participants whose tau is not 0"
    return f"with {who} p cannot be below {floor:.3g}"


def verdict(summary: dict[str, Any]) -> str:
    """'above 0 (p < 0.01)' etc., with the smallest attainable p when that limits it."""
    p = summary["wilcoxon_p"]
    head = (
        "above 0 (p < 0.01)"
        if p < 0.01
        else "above 0 (p < 0.05)"
        if p < 0.05
        else "not shown above 0"
    )
    note = p_note(summary)
    return f"{head} (one-sided Wilcoxon p = {p:.3g}" + (f"; {note})" if note else ")")


def holdout_predictions(
    model: MappingModel,
    data: dict[EpisodeKey, EpisodeData],
    holdout: dict[str, str],
    anchors: Anchors = "step",
) -> dict[str, EventPredictions]:
    """Each participant's holdout events as ``model`` (a mapping or a baseline) reads them."""
    out = {}
    for pid in sorted(holdout):
        with inference_threads():
            out[pid] = event_predictions(model, data[(pid, holdout[pid])], anchors)
    return out


def random_ranking_tau(truth: Hypothesis, rng: np.random.Generator, draws: int) -> float:
    """The mean tau against ``truth`` of ``draws`` uniformly random rankings."""
    table = taus(truth)
    return float(table[rng.integers(len(HYPOTHESES), size=draws)].mean())


def evaluate_holdout(
    model: MappingModel,
    data: dict[EpisodeKey, EpisodeData],
    holdout: dict[str, str],
    checkpoints: Sequence[int] = CHECKPOINTS,
    seed: int = 0,
    anchors: Anchors = "step",
) -> dict[str, Any]:
    """Per-participant holdout tau, its summary, and the random-ranking baseline.

    ``participants`` holds every participant; ``excluded`` those with no usable event, which
    every summary leaves out. Raises EvaluationError when no participant is left.
    """
    preds = holdout_predictions(model, data, holdout, anchors)
    return evaluate_predictions(preds, holdout, checkpoints, seed)


def evaluate_predictions(
    preds: dict[str, EventPredictions],
    holdout: dict[str, str],
    checkpoints: Sequence[int] = CHECKPOINTS,
    seed: int = 0,
    draws: int = RANDOM_DRAWS,
) -> dict[str, Any]:
    """:func:`evaluate_holdout` on predictions already made (see :func:`holdout_predictions`)."""
    rng = np.random.default_rng([seed, 0xBA5E])
    rows, excluded = {}, {}
    for pid in sorted(preds):
        pred = preds[pid]
        row = tau_trace(pred, checkpoints)
        row["episode"] = holdout[pid]
        # drawn for everyone, so one participant's exclusion never changes another's baseline
        random_tau = random_ranking_tau(pred.truth, rng, draws)
        if row["events"] == 0:
            row.update(tau=None, random_tau=None, accuracy=None, tau_curve=[])
            excluded[pid] = (
                f"no usable event ({row['skipped']} reward events, windows dropped:"
                f" {_dropped_text(row['dropped_windows'])})"
            )
        else:
            row["accuracy"] = float((pred.probs.argmax(1) == pred.labels).mean())
            row["random_tau"] = random_tau
        rows[pid] = row
    scored = {p: r for p, r in rows.items() if p not in excluded}
    if not scored:
        raise EvaluationError(
            f"none of the {len(rows)} participants has a usable event in the holdout episode"
            " (faces lost, or frames that do not cover the events)"
        )
    after = {}
    for n in checkpoints:
        vals = [r["tau_after"][str(n)] for r in scored.values() if str(n) in r["tau_after"]]
        if vals:
            after[str(n)] = summarise(vals)
    return {
        "participants": rows,
        "excluded": excluded,
        "model": summarise([r["tau"] for r in scored.values()]),
        "after_events": after,
        "curves": [r["tau_curve"] for r in scored.values()],
        "random_baseline": summarise([r["random_tau"] for r in scored.values()]),
        "random_draws": draws,
        "random_expected_tau": RANDOM_RANKING_TAU,
    }


# --- calibration -------------------------------------------------------------------------------


def pooled_events(
    preds: dict[str, EventPredictions], participants: Sequence[str] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) probabilities and (N,) labels of every usable event of ``participants``."""
    chosen = sorted(preds) if participants is None else list(participants)
    probs = [preds[p].probs for p in chosen if len(preds[p].objects)]
    labels = [preds[p].labels for p in chosen if len(preds[p].objects)]
    if not probs:
        raise EvaluationError("no usable holdout event to judge the probabilities on")
    return np.concatenate(probs), np.concatenate(labels)


def probability_metrics(
    probs: np.ndarray, labels: np.ndarray, bins: int = CALIBRATION_BINS
) -> dict[str, Any]:
    """Per-event judgement of class probabilities: 3-class balanced accuracy of the argmax,
    cross-entropy (mean NLL), top-label ECE and its reliability table."""
    return {
        "events": len(labels),
        "balanced_accuracy": balanced_accuracy(probs, labels),
        "cross_entropy": negative_log_likelihood(probs, labels),
        "ece": expected_calibration_error(probs, labels, bins),
        "reliability": reliability_bins(probs, labels, bins),
    }


def model_temperature(model: Any) -> float:
    """The temperature a model's ``predict`` applies (1 when it has none)."""
    t = getattr(model, "temperature", None)
    try:
        t = float(t) if t is not None else 1.0
    except (TypeError, ValueError):
        return 1.0
    return t if np.isfinite(t) and t > 0 else 1.0


def rescaled(preds: dict[str, EventPredictions], factor: float) -> dict[str, EventPredictions]:
    """Every event's probabilities as softmax(log p / factor). An event's pooled probabilities
    are the softmax of its windows' mean log-probability, so dividing the windows' logits by T
    divides the pooled log-probabilities by T too (up to a constant per event): ``factor``
    1/T turns a temperature-scaled model's events back into its raw (T = 1) ones."""
    out = {}
    for pid, pred in preds.items():
        if not len(pred.objects):
            out[pid] = pred
            continue
        logp = np.log(np.clip(pred.probs, 1e-300, 1.0))
        out[pid] = pred.with_probs(apply_temperature(logp, factor))
    return out


def belief_after(
    preds: dict[str, EventPredictions],
    participants: Sequence[str],
    checkpoints: Sequence[int] = BELIEF_CHECKPOINTS,
    lam: float = DEFAULT_LAMBDA,
) -> dict[str, dict[str, float]]:
    """Mean over participants of the MAP's tau (ties: mean) and of KL(soft truth || belief)
    after the first n holdout events, in the order they happened (participants whose episode
    reaches n)."""
    sums: dict[int, list] = {n: [] for n in checkpoints}
    for pid in participants:
        pred = preds[pid]
        belief = Belief.uniform()
        for k, (obj, p) in enumerate(zip(pred.objects, pred.probs, strict=True), start=1):
            belief.update(obj, p)
            if k in sums:
                sums[k].append((belief.tau(pred.truth), belief.kl_from_soft_truth(lam, pred.truth)))
    return {
        str(n): {
            "mean_tau": float(np.mean([v[0] for v in vals])),
            "mean_kl": float(np.mean([v[1] for v in vals])),
            "participants": len(vals),
        }
        for n, vals in sums.items()
        if vals
    }


def calibration_report(
    preds: dict[str, EventPredictions],
    participants: Sequence[str],
    temperature: float = 1.0,
    bins: int = CALIBRATION_BINS,
    lam: float = DEFAULT_LAMBDA,
) -> dict[str, Any]:
    """The mapping's per-event calibration over the participants' holdout events and the
    belief it leads to; for a temperature other than 1, both the probabilities as predicted
    (scaled) and the raw ones (T = 1)."""
    versions = {"predicted": preds}
    if temperature != 1.0:
        versions["raw"] = rescaled(preds, 1.0 / temperature)
    out: dict[str, Any] = {"temperature": temperature, "bins": bins, "lambda": lam}
    for name, version in versions.items():
        out[name] = probability_metrics(*pooled_events(version, participants), bins)
        out[name]["belief_after"] = belief_after(version, participants, lam=lam)
    return out


# --- baselines ---------------------------------------------------------------------------------


def per_event_text(metrics: dict[str, Any]) -> str:
    return (
        f"balanced accuracy {metrics['balanced_accuracy']:.3f}, cross-entropy"
        f" {metrics['cross_entropy']:.3f}, ECE {metrics['ece']:.3f}"
    )


def compare_baselines(
    readers: dict[str, dict[str, EventPredictions]],
    random_taus: dict[str, float],
    participants: Sequence[str],
    bins: int = CALIBRATION_BINS,
) -> dict[str, Any]:
    """Side by side, on the same participants and events: each reader's (the mapping's, the
    baselines') holdout tau summary and per-event metrics; the random ranking's tau (the mean
    of its draws per participant; its per-event figures are those of a uniform guess, with
    fair ties); and the mapping's tau against the logistic's, paired per participant."""
    reference = readers["mapping"]
    out: dict[str, Any] = {}
    for name, preds in readers.items():
        for pid in participants:
            if preds[pid].events != reference[pid].events:
                raise RuntimeError(f"{name} did not read the same events as the mapping ({pid})")
        trace = {p: tau_trace(preds[p]) for p in participants}
        metrics = probability_metrics(*pooled_events(preds, participants), bins)
        metrics.pop("reliability")
        out[name] = {
            **summarise([trace[p]["tau"] for p in participants]),
            **metrics,
            "taus": {p: trace[p]["tau"] for p in participants},
            "curves": [trace[p]["tau_curve"] for p in participants],
        }
    n_events = out["mapping"]["events"]
    out["random"] = {
        **summarise([random_taus[p] for p in participants]),
        "events": n_events,
        "balanced_accuracy": 1 / 3,
        "cross_entropy": float(np.log(3)),
        "ece": 0.0,
        "taus": {p: random_taus[p] for p in participants},
        "per_event": "a uniform guess (1/3 each, ties broken fairly)",
    }
    if "logistic" in out:
        diff = [out["mapping"]["taus"][p] - out["logistic"]["taus"][p] for p in participants]
        out["mapping_vs_logistic"] = {
            "mean_difference": float(np.mean(diff)),
            "wilcoxon_p": wilcoxon_greater(diff),
            "smallest_p": smallest_p(diff),
            "n": len(diff),
            "n_nonzero": int(np.count_nonzero(diff)),
            "test": "one-sided Wilcoxon signed-rank of mapping tau - logistic tau > 0,"
            " paired per participant (ties, i.e. equal taus, left out)",
        }
    return out


class BaselineSplitError(ValueError):
    """The logistic baseline cannot train on the model's recorded parts; the command names the
    model."""


def _parse_parts(entries: Any, what: str) -> list[Part]:
    if not isinstance(entries, list):
        raise BaselineSplitError(f"its split record's {what!r} is not a list of parts")
    parts = []
    for e in entries:
        ok = (
            isinstance(e, list | tuple)
            and len(e) == 3
            and all(isinstance(v, str) for v in e[:2])
            and e[2] in (None, "first", "second")
        )
        if not ok:
            raise BaselineSplitError(
                f"its split record's {what!r} holds {e!r}, not [participant, episode, half]"
            )
        parts.append(Part((e[0], e[1]), e[2]))
    return parts


def logistic_parts(
    metadata: dict[str, Any], data: dict[EpisodeKey, EpisodeData], holdout: dict[str, str]
) -> tuple[list[Part], list[Part], str]:
    """(train parts, early-stopping parts, where they come from) for the logistic baseline:
    the parts the model records (``split.train`` and ``split.test``) for the participants of
    ``data``, in the same roles; for a model that records none, the parts ``empathic train``
    would draw for this holdout. Raises BaselineSplitError when a recorded part names an
    episode the dataset lacks or one that is scored here (a holdout episode)."""
    episodes = episodes_by_participant(data)
    split = metadata.get("split") if isinstance(metadata, dict) else None
    if isinstance(split, dict) and "train" in split and "test" in split:
        train = _parse_parts(split["train"], "train")
        test = _parse_parts(split["test"], "test")
        train = [q for q in train if q.key[0] in episodes]
        test = [q for q in test if q.key[0] in episodes]
        for q in train + test:
            if q.key not in data:
                raise BaselineSplitError(
                    f"the model trained on {'/'.join(q.key)}, which the dataset lacks: the"
                    " logistic baseline trains on the model's own parts"
                )
            if holdout.get(q.key[0]) == q.key[1]:
                raise BaselineSplitError(
                    f"the model trained on {'/'.join(q.key)}, an episode scored here: evaluate"
                    " on the model's own holdout (no --split, or the split it was trained with)"
                )
        if train:
            return train, test, "the model's training and early-stopping parts"
    seed = metadata.get("split_seed", 0) if isinstance(metadata, dict) else 0
    seed = seed if isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0 else 0
    train_t, test_t = final_split(episodes, holdout, seed)
    return (
        list(train_t),
        list(test_t),
        f"the parts 'empathic train' draws for this holdout (seed {seed}): the model records"
        " none for these participants",
    )


def fit_logistic(
    model: MappingModel,
    data: dict[EpisodeKey, EpisodeData],
    train_parts: Sequence[Part],
    select_parts: Sequence[Part],
    config: LogisticConfig | None = None,
) -> PooledLogistic:
    """The pooled logistic regression on the windows of ``train_parts`` (the model's feature
    config and anchor rule), its C chosen on ``select_parts``' windows."""
    meta = model.metadata if isinstance(model.metadata, dict) else {}
    train_config = meta.get("train_config")
    # MappingModel.load has type-checked it; a model built in memory may hold anything
    anchors = train_config.get("anchors", "step") if isinstance(train_config, dict) else "step"
    anchors = anchors if anchors in ("step", "onset") else "step"
    if not train_parts:
        raise EvaluationError("the logistic baseline has no training episode")
    train = gather(train_parts, data, model.features, anchors)
    select = gather(select_parts, data, model.features, anchors) if select_parts else None
    try:
        return PooledLogistic(model.features, config or LogisticConfig()).fit(train, select)
    except BaselineError as e:
        raise EvaluationError(f"the logistic baseline cannot be fitted: {e}") from None


def ideal_observer_predictions(
    dataset: Dataset,
    data: dict[EpisodeKey, EpisodeData],
    holdout: dict[str, str],
    preds: dict[str, EventPredictions],
) -> tuple[dict[str, EventPredictions] | None, str]:
    """The ideal observer's probabilities for exactly the events of ``preds``, or None and why
    not. A simulated dataset stores each participant's drawn parameters and seed, and its
    timelines, not the latent reactions; they are redrawn from those (cheap: no frames are
    rendered), and only used when they match the recording: the participant's parameters
    redrawn equal the stored ones, and every redrawn reaction's gestures are on in the stored
    gesture annotations at its midpoint."""
    info = dataset.info
    if info.get("simulated") is not True:
        return None, "not a simulated dataset: no latent reactions to read"
    generator = info.get("generator")
    try:
        reaction_model = ReactionModel.from_dict(generator["reaction_model"])
    except (TypeError, KeyError, ValueError) as e:
        return None, f"the dataset does not record its reaction model ({e})"
    out = {}
    for pid, pred in preds.items():
        episode = data[(pid, holdout[pid])]
        meta = dataset.participant(pid).meta
        params = meta.get("reaction_params") if isinstance(meta, dict) else None
        names = list(dataset.participant(pid).episodes)
        if not isinstance(params, dict):
            return None, f"participant {pid} does not record its simulation parameters"
        bad = reaction_params_problem(meta)
        if bad:
            return None, f"participant {pid}: {bad}"
        if episode.annotations is None:
            return None, f"{pid}/{holdout[pid]} has no gesture annotations to check against"
        person, reactions = latent_event_reactions(
            reaction_model, params["seed"], pid, episode.timeline, names.index(holdout[pid])
        )
        if json.loads(json.dumps(person.to_dict())) != params:
            return None, f"participant {pid}'s parameters cannot be redrawn from its seed"
        if not _reactions_match(reactions, episode):
            return None, f"{pid}/{holdout[pid]}: the redrawn reactions are not the recorded ones"
        by_event = reactions_by_event(reactions, len(episode.timeline.events()))
        probs = [ideal_posterior(reaction_model, person, by_event[i]) for i in pred.events]
        out[pid] = pred.with_probs(np.array(probs))
    return (
        out,
        "latent reactions redrawn from the participants' seeds, checked against the"
        " recorded gesture annotations",
    )


def _reactions_match(reactions: Sequence[Reaction], episode: EpisodeData) -> bool:
    """Every reaction's gestures are annotated at its midpoint (where the recording has it)."""
    stamps = episode.features.timestamp
    offset = episode.timeline.clock_offset
    ann = episode.annotations
    checked = 0
    for r in reactions:
        i = int(np.searchsorted(stamps, r.onset + r.duration / 2 + offset))
        if i >= len(stamps):
            continue
        if not all(ann[i, GESTURES.index(g)] == 1 for g in r.gestures):
            return False
        checked += 1
    return checked > 0


def _dropped_text(dropped: dict[str, int]) -> str:
    parts = [f"{k.replace('_', ' ')} {v}" for k, v in dropped.items() if v]
    return ", ".join(parts) or "none"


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
        with inference_threads():
            pred = event_predictions(model, data[(pid, holdout[pid])])
        objects += pred.objects
        probs.append(pred.probs)
    if not objects:
        raise EvaluationError("no holdout event has a usable window: nothing to recover from")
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
