"""Training the reaction mapping, with the thesis's data splits (appendix A.3.2), done honestly.

- **Holdout**: one random episode per participant, never used for training, early stopping or
  selection; only the final evaluation reads it.
- **Per-participant folds** (model selection): for target participant *s*, one of its other
  episodes is the validation set; half (first or second, by event order) of one non-holdout,
  non-validation episode of *every* participant is the test set, which decides early stopping;
  everything else trains. A hyper-parameter set is scored by its mean validation loss.
- **Final model**: the same without a validation set: test halves for early stopping, the rest
  trains. The figure reported for it comes from the holdout, which no step above has seen.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np
import torch

from reaction.align import Anchors, LabelledWindows, event_windows
from reaction.configs import ConfigError, check_fields, config_from_dict
from reaction.dataset import Dataset, DatasetError
from reaction.events import pool_log_probs
from reaction.features import FeatureConfig, Features, extract
from reaction.mapping import (
    MAX_PARAMETERS,
    MappingConfig,
    MappingModel,
    ReactionMapping,
    mapping_loss,
    pick_device,
)
from reaction.split import holdout_episode
from reaction.timeline import Timeline

EpisodeKey = tuple[str, str]  # (participant, episode)
Half = Literal["first", "second"]


class TrainingError(ValueError):
    """Training cannot go on (too little data, an empty validation set, a loss that became
    NaN); the command puts the dataset in front of the message."""


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (thesis best: Adam, lr 1e-3, batch 8, lambda1 2, lambda2 1)."""

    lr: float = 1e-3
    batch_size: int = 8
    lambda1: float = 2.0
    lambda2: float = 1.0
    max_epochs: int = 40
    patience: int = 6  # epochs without a better test loss before stopping
    epoch_windows: int | None = None  # windows drawn per epoch; default: the training set size
    weight_decay: float = 0.0
    anchors: str = "step"  # windows per event: every pooled frame of its step, or its onset
    seed: int = 0
    device: str = "auto"  # a CUDA device when present, else the CPU
    threads: int | None = 1  # CPU threads while training: batches of 8 gain nothing from more

    def __post_init__(self) -> None:
        check_fields(self, "training config")
        if self.lr <= 0 or self.batch_size < 2 or self.max_epochs < 1 or self.patience < 1:
            raise ConfigError("lr > 0, batch_size >= 2, max_epochs >= 1 and patience >= 1")
        if self.weight_decay < 0 or (self.epoch_windows is not None and self.epoch_windows < 1):
            raise ConfigError("weight_decay >= 0 and epoch_windows >= 1 (or null)")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"threads must be >= 1 (or null), got {self.threads}")
        if self.anchors not in ("step", "onset"):
            raise ConfigError(f"anchors must be 'step' or 'onset', got {self.anchors!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        return config_from_dict(cls, data, "training config")


# --- data ----------------------------------------------------------------------------------------


@dataclass
class EpisodeData:
    """One episode's per-frame features, timeline and annotations, loaded once."""

    key: EpisodeKey
    features: Features
    timeline: Timeline
    annotations: np.ndarray | None
    path: str | None = None  # the episode folder, for messages

    def windows(self, config: FeatureConfig, anchors: Anchors = "step") -> LabelledWindows:
        return event_windows(
            self.features.with_window(config.k, config.l),
            self.timeline,
            self.timeline.clock_offset,
            anchors,
            self.annotations,
        )

    def objects(self) -> list[str | None]:
        return [e.object for e in self.timeline.events()]


def load_episodes(
    dataset: Dataset, config: FeatureConfig, progress: Callable[[Iterable], Iterable] | None = None
) -> dict[EpisodeKey, EpisodeData]:
    """Features of every episode (window sizes can change later without recomputing)."""
    out = {}
    refs = dataset.episodes()
    if not refs:
        raise DatasetError(f"{dataset.root}: no episodes (the dataset lists no participant)")
    for ref in progress(refs) if progress else refs:
        ann = ref.annotations()
        values = None if ann is None else np.asarray(ann[1], dtype=np.float64)
        if values is not None and not np.isfinite(values).all():
            # a NaN target makes the auxiliary loss NaN and the whole model with it
            raise DatasetError(f"{ref.annotations_path}: non-finite values (NaN or infinity)")
        frames = ref.frames()
        if values is not None and len(values) != len(frames):
            raise DatasetError(
                f"{ref.annotations_path}: {len(values)} rows, but frames.csv has {len(frames)}"
                " frames (one annotation row per frame)"
            )
        out[(ref.participant, ref.name)] = EpisodeData(
            (ref.participant, ref.name), extract(frames, config), ref.timeline(),
            values, str(ref.path),
        )  # fmt: skip
    return out


# --- splits --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Part:
    """An episode, or one half of its events, in a split."""

    key: EpisodeKey
    half: Half | None = None


@dataclass(frozen=True)
class Fold:
    target: str
    validation: Part
    test: tuple[Part, ...]
    train: tuple[Part, ...]


def holdout_split(episodes: dict[str, list[str]], seed: int) -> dict[str, str]:
    """One random episode per participant, for the final evaluation only: each drawn from the
    seed and the participant alone (see :mod:`reaction.split`, where the split is kept as a
    file so that it is never recomputed)."""
    return {pid: holdout_episode(pid, episodes[pid], seed) for pid in sorted(episodes)}


def _test_halves(episodes, holdout, rng, exclude: dict[str, str]) -> dict[str, Part]:
    out = {}
    for pid in sorted(episodes):
        free = [e for e in episodes[pid] if e != holdout[pid] and e != exclude.get(pid)]
        if not free:
            continue
        name = free[int(rng.integers(len(free)))]
        out[pid] = Part((pid, name), "first" if rng.random() < 0.5 else "second")
    return out


def _train_parts(episodes, holdout, used: dict[str, list[Part]]) -> tuple[Part, ...]:
    parts = []
    for pid in sorted(episodes):
        for name in episodes[pid]:
            if name == holdout[pid]:
                continue
            taken = [p for p in used.get(pid, []) if p.key[1] == name]
            if not taken:
                parts.append(Part((pid, name)))
            elif all(p.half is not None for p in taken) and len(taken) == 1:
                other: Half = "second" if taken[0].half == "first" else "first"
                parts.append(Part((pid, name), other))
    return tuple(parts)


def participant_folds(
    episodes: dict[str, list[str]], holdout: dict[str, str], seed: int
) -> list[Fold]:
    """The per-participant folds used for model selection (see the module docstring)."""
    rng = np.random.default_rng([seed, 0xF01D])
    folds = []
    for target in sorted(episodes):
        rest = [e for e in episodes[target] if e != holdout[target]]
        if len(rest) < 2:
            raise TrainingError(
                f"participant {target}: folds need 3 episodes (holdout, validation,"
                f" test half), found {len(episodes[target])}"
            )
        validation = Part((target, rest[int(rng.integers(len(rest)))]))
        tests = _test_halves(episodes, holdout, rng, {target: validation.key[1]})
        used: dict[str, list[Part]] = {p: [t] for p, t in tests.items()}
        used.setdefault(target, []).append(validation)
        train = _train_parts(episodes, holdout, used)
        folds.append(Fold(target, validation, tuple(tests.values()), train))
    return folds


def final_split(
    episodes: dict[str, list[str]], holdout: dict[str, str], seed: int
) -> tuple[tuple[Part, ...], tuple[Part, ...]]:
    """(train, test) for the final model: test halves decide early stopping."""
    rng = np.random.default_rng([seed, 0xF1A1])
    tests = _test_halves(episodes, holdout, rng, {})
    train = _train_parts(episodes, holdout, {p: [t] for p, t in tests.items()})
    return train, tuple(tests.values())


def gather(
    parts: Iterable[Part],
    data: dict[EpisodeKey, EpisodeData],
    config: FeatureConfig,
    anchors: Anchors = "step",
) -> LabelledWindows:
    chunks = []
    for part in parts:
        w = data[part.key].windows(config, anchors)
        if part.half is not None:
            n = len(data[part.key].timeline.events())
            first = w.event < (n + 1) // 2
            w = w.subset(first if part.half == "first" else ~first)
        chunks.append(w)
    return LabelledWindows.concatenate(chunks)


# --- fitting -------------------------------------------------------------------------------------


@dataclass
class FitResult:
    network: ReactionMapping
    history: list[dict[str, float]] = field(default_factory=list)  # one row per epoch
    best_epoch: int = 0
    seconds: float = 0.0


def _tensors(w: LabelledWindows, device):
    aux = None if w.aux is None else torch.as_tensor(w.aux.reshape(len(w), -1), device=device)
    return (
        torch.as_tensor(w.fau, device=device),
        torch.as_tensor(w.head, device=device),
        torch.as_tensor(w.label, device=device),
        aux,
    )


def fit(
    train: LabelledWindows,
    test: LabelledWindows,
    mapping: MappingConfig,
    config: TrainConfig,
    progress: Callable[[int], Any] | None = None,
) -> FitResult:
    """Train with class-balanced sampling and Adam; keep the epoch with the lowest test loss
    (3-class cross-entropy on ``test``, which must not be the set the result is judged on)."""
    if len(train) < config.batch_size or len(test) == 0:
        raise TrainingError(
            f"too little data: {len(train)} training and {len(test)} early-stopping windows"
        )
    for name, w in (("training", train), ("early-stopping", test)):
        arrays = [w.fau, w.head] + ([] if w.aux is None else [w.aux])
        if not all(np.isfinite(a).all() for a in arrays):
            raise TrainingError(f"the {name} windows hold non-finite feature values")
    threads = torch.get_num_threads()
    if config.threads:
        torch.set_num_threads(config.threads)
    try:
        return _fit(train, test, mapping, config, progress)
    finally:
        torch.set_num_threads(threads)


def torch_seeds(seed: int) -> tuple[int, int]:
    """(weight-init and dropout seed, batch-sampling seed) of one training seed: two
    independent streams from ``SeedSequence(seed).spawn(2)``. Seeding both torch generators
    with ``seed`` itself would make the sampler replay the initialiser's draws."""
    init, sample = np.random.SeedSequence(seed).spawn(2)
    return int(init.generate_state(1, np.uint64)[0]), int(sample.generate_state(1, np.uint64)[0])


def _fit(train, test, mapping, config, progress) -> FitResult:
    init_seed, sample_seed = torch_seeds(config.seed)
    torch.manual_seed(init_seed)
    generator = torch.Generator().manual_seed(sample_seed)
    device = pick_device(config.device)
    net = ReactionMapping(mapping).to(device)
    # fused: one kernel for all parameters; the per-tensor loop dominated small-batch steps
    opt = torch.optim.Adam(
        net.parameters(), lr=config.lr, weight_decay=config.weight_decay, fused=True
    )
    fau, head, labels, aux = _tensors(train, device)
    t_fau, t_head, t_labels, _ = _tensors(test, device)
    use_aux = mapping.aux_per_frame > 0 and aux is not None
    counts = np.bincount(train.label, minlength=3).astype(np.float64)
    weights = torch.as_tensor(1.0 / np.maximum(counts, 1)[train.label])  # balanced classes
    per_epoch = config.epoch_windows or len(train)
    result = FitResult(net)
    best, best_state, waited = np.inf, None, 0
    start = time.perf_counter()
    for epoch in range(config.max_epochs):
        net.train()
        order = torch.multinomial(weights, per_epoch, replacement=True, generator=generator)
        losses = []
        for batch in order.split(config.batch_size):
            if len(batch) < 2:  # BatchNorm needs two samples
                continue
            batch = batch.to(device)
            logits, aux_out = net(fau[batch], head[batch])
            loss, _ = mapping_loss(
                logits,
                labels[batch],
                aux_out if use_aux else None,
                aux[batch] if use_aux else None,
                config.lambda1,
                config.lambda2,
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.detach())
        test_ce = cross_entropy(net, t_fau, t_head, t_labels)
        train_loss = float(torch.stack(losses).mean()) if losses else float("nan")
        if not (np.isfinite(train_loss) and np.isfinite(test_ce)):
            # checked once per epoch: a per-batch check would cost a device sync per step
            raise TrainingError(
                f"the loss became non-finite in epoch {epoch + 1} (training {train_loss},"
                f" early-stopping {test_ce}): the learning rate is too high or the data hold"
                " extreme values; nothing was saved"
            )
        result.history.append({"epoch": epoch + 1, "train_loss": train_loss, "test_ce": test_ce})
        if progress:
            progress(epoch + 1)
        if test_ce < best - 1e-4:
            best, best_state, waited = test_ce, copy.deepcopy(net.state_dict()), 0
            result.best_epoch = epoch + 1
        else:
            waited += 1
            if waited >= config.patience:
                break
    if best_state is not None:
        net.load_state_dict(best_state)
    net.eval()
    result.seconds = time.perf_counter() - start
    return result


@torch.inference_mode()
def cross_entropy(net: ReactionMapping, fau, head, labels) -> float:
    """Mean 3-class cross-entropy; an empty set has none (it is not a loss of 0)."""
    net.eval()
    total, n = 0.0, len(labels)
    if n == 0:
        raise TrainingError("no windows to compute a cross-entropy on")
    for s in range(0, n, 4096):
        logits, _ = net(fau[s : s + 4096], head[s : s + 4096])
        total += float(
            torch.nn.functional.cross_entropy(logits, labels[s : s + 4096], reduction="sum")
        )
    return total / n


def validation_loss(model: MappingModel, windows: LabelledWindows) -> float:
    device = next(model.network.parameters()).device
    f, h, y, _ = _tensors(windows, device)
    return cross_entropy(model.network, f, h, y)


# --- putting it together -------------------------------------------------------------------------


def episodes_by_participant(data: dict[EpisodeKey, EpisodeData]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for pid, name in data:
        out.setdefault(pid, []).append(name)
    return out


def mapping_for(
    features: FeatureConfig, data: dict[EpisodeKey, EpisodeData], **sizes: Any
) -> MappingConfig:
    """A MappingConfig that fits the features (window, aux only where annotated)."""
    annotated = all(d.annotations is not None for d in data.values())
    base = MappingConfig(window=features.window, n_head=features.n_head)
    if not annotated:
        base = replace(base, aux_per_frame=0)
    return replace(base, **sizes)


def _fit_parts(train_parts, test_parts, data, features, mapping, config, progress=None):
    train = gather(train_parts, data, features, config.anchors)
    test = gather(test_parts, data, features, config.anchors)
    return fit(train, test, mapping, config, progress), train, test


def cross_validate(
    data: dict[EpisodeKey, EpisodeData],
    features: FeatureConfig,
    mapping: MappingConfig,
    config: TrainConfig,
    holdout: dict[str, str],
    folds: Iterable[Fold] | None = None,
    on_fold: Callable[[int, float], None] | None = None,
) -> dict[str, Any]:
    """Mean validation loss over per-participant folds (the model-selection score)."""
    episodes = episodes_by_participant(data)
    folds = list(folds) if folds is not None else participant_folds(episodes, holdout, config.seed)
    scores = {}
    epochs = []
    # one independent stream per fold: 'seed + i' would give fold i of seed s the run of
    # fold i - 1 of seed s + 1 (and a search's trial t + 1 the folds of trial t)
    fold_seeds = fold_training_seeds(config.seed, len(folds))
    for i, fold in enumerate(folds):
        fold_config = replace(config, seed=fold_seeds[i])
        result, _, _ = _fit_parts(fold.train, fold.test, data, features, mapping, fold_config)
        val = gather([fold.validation], data, features, config.anchors)
        if len(val) == 0:
            # an empty set would score 0 and win the search; no fold may be scored on nothing
            where = data[fold.validation.key].path or "/".join(fold.validation.key)
            raise TrainingError(
                f"{where}: participant {fold.target}'s validation episode has no usable windows"
                f" with k={features.k}, l={features.l} (dropped: {val.dropped})"
            )
        model = MappingModel(result.network, features)
        scores[fold.target] = validation_loss(model, val)
        epochs.append(result.best_epoch)
        if on_fold:
            on_fold(i, scores[fold.target])
    return {
        "mean_validation_ce": float(np.mean(list(scores.values()))),
        "per_participant": scores,
        "best_epochs": epochs,
    }


def train_final(
    data: dict[EpisodeKey, EpisodeData],
    features: FeatureConfig,
    mapping: MappingConfig,
    config: TrainConfig,
    holdout: dict[str, str],
    progress: Callable[[int], Any] | None = None,
) -> tuple[MappingModel, FitResult, dict[str, Any]]:
    """The final model: every non-holdout episode trains, except the test halves."""
    out = train_runs(
        data, features, mapping, config, holdout,
        progress=None if progress is None else (lambda run, epoch: progress(epoch)),
    )  # fmt: skip
    return out.model, out.results[0], out.split


def run_seeds(seed: int, runs: int) -> list[int]:
    """Training seeds of ``runs`` runs: run 0 is ``seed`` itself (one run is the run of
    before), run i > 0 is drawn from ``SeedSequence([seed, i])``, so the runs of neighbouring
    seeds (``--seed 0`` and ``--seed 1``) never share a run, as ``seed + i`` would make them."""
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    return [seed] + [
        int(np.random.SeedSequence([seed, i]).generate_state(1)[0]) for i in range(1, runs)
    ]


def fold_training_seeds(seed: int, folds: int) -> list[int]:
    """Training seeds of the cross-validation folds of ``seed``: the children of a
    ``SeedSequence`` of ``seed`` (salted apart from :func:`run_seeds`), so no two folds of any
    two seeds share a run."""
    return [
        int(c.generate_state(1)[0]) for c in np.random.SeedSequence([seed, 0xF0D5]).spawn(folds)
    ]


@dataclass
class RunsResult:
    """What :func:`train_runs` made: the model to save, every run's fit, the split, and the
    report for the metadata (``runs``, and ``calibration`` when fitted)."""

    model: MappingModel
    results: list[FitResult]
    split: dict[str, Any]
    runs: dict[str, Any]
    calibration: dict[str, Any] | None = None


def _mean_sd(values: list[float]) -> tuple[float, float | None]:
    return float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else None


def event_log_probs(
    model: MappingModel,
    parts: Iterable[Part],
    data: dict[EpisodeKey, EpisodeData],
    features: FeatureConfig,
    anchors: Anchors = "step",
) -> tuple[np.ndarray, np.ndarray, int]:
    """Per reward event of ``parts``: the log of the model's pooled class probabilities (the
    rule the belief sees, :func:`reaction.events.pool_log_probs`), its label, and the window
    count: ((E, 3), (E,), windows)."""
    rows, labels, n = [], [], 0
    for part in parts:
        w = gather([part], data, features, anchors)
        if len(w) == 0:
            continue
        probs = model.predict(w.fau, w.head, features)
        n += len(w)
        for event in np.unique(w.event):
            sel = w.event == event
            rows.append(np.log(np.clip(pool_log_probs(probs[sel]), 1e-12, 1.0)))
            labels.append(int(w.label[sel][0]))
    return np.array(rows).reshape(-1, 3), np.array(labels, dtype=np.int64), n


def calibrate(
    model: MappingModel,
    parts: Iterable[Part],
    data: dict[EpisodeKey, EpisodeData],
    features: FeatureConfig,
    anchors: Anchors = "step",
) -> dict[str, Any]:
    """Fit the model's temperature on the pooled events of ``parts`` (the early-stopping
    split: never the holdout) and set it; returns the report for the metadata.

    Fitted per event, not per window: pooling averages window log-probabilities, and a
    temperature on every window's log-probabilities is the same temperature on their mean,
    so the T fitted here is exactly the one that calibrates what the belief multiplies."""
    from reaction.calibration import (
        apply_temperature,
        expected_calibration_error,
        fit_temperature,
        negative_log_likelihood,
    )

    saved, model.temperature = model.temperature, 1.0
    try:
        logp, labels, windows = event_log_probs(model, parts, data, features, anchors)
    finally:
        model.temperature = saved
    if len(labels) < 2:
        raise TrainingError(
            f"too little data to fit a temperature: {len(labels)} early-stopping event(s)"
        )
    t = fit_temperature(logp, labels)
    before, after = apply_temperature(logp, 1.0), apply_temperature(logp, t)
    model.temperature = t
    return {
        "temperature": t,
        "fitted_on": "early-stopping split, per-event pooled log-probabilities"
        + (" of the ensemble's mean probabilities" if len(model.members) > 1 else ""),
        "events": len(labels),
        "windows": int(windows),
        "nll_before": negative_log_likelihood(before, labels),
        "nll_after": negative_log_likelihood(after, labels),
        "ece_before": expected_calibration_error(before, labels),
        "ece_after": expected_calibration_error(after, labels),
    }


def train_runs(
    data: dict[EpisodeKey, EpisodeData],
    features: FeatureConfig,
    mapping: MappingConfig,
    config: TrainConfig,
    holdout: dict[str, str],
    runs: int = 1,
    ensemble: bool = False,
    calibrate_temperature: bool = False,
    progress: Callable[[int, int], Any] | None = None,
) -> RunsResult:
    """``runs`` final models that differ only in their training seed (:func:`run_seeds`):
    one split, drawn from ``config.seed``, so every run trains and early-stops on the same
    windows. The model is run 0, or with ``ensemble`` all runs together; with
    ``calibrate_temperature`` its temperature is fitted on the early-stopping split's events
    (:func:`calibrate`). ``progress(run, epoch)`` after every epoch.

    ``runs=1`` without calibration is exactly :func:`train_final`'s model of before."""
    if ensemble and runs < 2:
        raise ValueError("an ensemble needs at least 2 runs")
    if ensemble and mapping.n_parameters * runs > MAX_PARAMETERS:
        raise ConfigError(
            f"an ensemble of {runs} networks of {mapping.n_parameters:,} parameters has"
            f" {mapping.n_parameters * runs:,}; at most {MAX_PARAMETERS:,} are allowed"
        )
    train_parts, test_parts = final_split(episodes_by_participant(data), holdout, config.seed)
    train = gather(train_parts, data, features, config.anchors)
    test = gather(test_parts, data, features, config.anchors)
    seeds = run_seeds(config.seed, runs)
    results = []
    for i, seed in enumerate(seeds):
        tick = None if progress is None else (lambda epoch, i=i: progress(i, epoch))
        results.append(fit(train, test, mapping, replace(config, seed=seed), tick))
    split = {
        "holdout": dict(holdout),
        "train": [[*p.key, p.half] for p in train_parts],
        "test": [[*p.key, p.half] for p in test_parts],
        "windows": {"train": len(train), "test": len(test)},
        "dropped_windows": train.dropped,
    }
    per_run = [
        {
            "seed": seed,
            "best_epoch": r.best_epoch,
            "epochs": len(r.history),
            "best_test_ce": min(h["test_ce"] for h in r.history),
            "seconds": round(r.seconds, 1),
        }
        for seed, r in zip(seeds, results, strict=True)
    ]
    ce_mean, ce_sd = _mean_sd([r["best_test_ce"] for r in per_run])
    epoch_mean, epoch_sd = _mean_sd([float(r["best_epoch"]) for r in per_run])
    report: dict[str, Any] = {
        "n": runs,
        "seeds": seeds,
        "seed_rule": "run 0: the training seed; run i > 0: SeedSequence([seed, i])",
        "ensemble": bool(ensemble),
        "saved": "all runs (the mean of their probabilities)" if ensemble else "run 0",
        "per_run": per_run,
        "best_test_ce_mean": ce_mean,
        "best_test_ce_sd": ce_sd,
        "best_epoch_mean": epoch_mean,
        "best_epoch_sd": epoch_sd,
    }
    if ensemble:
        model = MappingModel.ensemble([r.network for r in results], features)
        probs = model.predict(test.fau, test.head, features)
        picked = np.clip(probs[np.arange(len(test)), test.label], 1e-12, None)
        report["ensemble_test_ce"] = float(-np.log(picked).mean())
    else:
        model = MappingModel(results[0].network, features)
    out = RunsResult(model, results, split, report)
    if calibrate_temperature:
        out.calibration = calibrate(model, test_parts, data, features, config.anchors)
    return out
