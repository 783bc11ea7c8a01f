"""Random search over the thesis's hyper-parameter ranges, scored by per-participant folds.

Optuna runs the search (random sampling, as the thesis's random search): trials are stored in
an RDB - a SQLite file by default, any SQLAlchemy URL (e.g. PostgreSQL) so that many workers
on many machines can share one study. A trial's score is the mean validation cross-entropy of
its per-participant folds (reaction.training); the holdout episodes are never read.

- A trial's parameters are drawn from a generator seeded by the search seed and the trial's
  number (which the storage hands out once), so parallel workers never repeat each other and
  a trial can be redrawn from its number alone.
- A study records what its scores depend on (the split, folds, epochs, feature and training
  settings) when it is created; a worker that resumes it with other settings is refused, since
  its scores could not be compared with the others'.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
import optuna

from reaction.configs import ConfigError, check_value
from reaction.features import FeatureConfig
from reaction.mapping import MappingConfig
from reaction.training import (
    EpisodeData,
    EpisodeKey,
    TrainConfig,
    cross_validate,
    episodes_by_participant,
    mapping_for,
    participant_folds,
)

FPS, STRIDE = 30.0, 5
K_MAX = int(2.8 * FPS / STRIDE)  # 16 pooled frames: reactions seen from 2.8 s before
L_MAX = int(3.6 * FPS / STRIDE)  # 21: ... to 3.6 s after

FEATURE_KEYS = {"k", "l"}
MAPPING_KEYS = {"dropout", "hidden", "embed_fau", "embed_head"}
TRAIN_KEYS = {"lr", "lambda1", "lambda2", "batch_size"}


class SearchError(ValueError):
    """A study that cannot be run as asked: ``str`` is ``"<storage or study>: <what>"``."""


class ParamsError(ValueError):
    """Hyper-parameters that cannot be used (unknown key, wrong type, out of range); the
    command puts the parameter file in front of the message."""


class TrialSeededSampler(optuna.samplers.BaseSampler):
    """Random sampling whose every value comes from (seed, trial number, parameter name).

    Optuna's RandomSampler draws from one generator per process, so two workers started with
    the same seed propose the same sequence of trials. Here the trial number - unique within a
    study, whatever worker asks - decides, so workers never duplicate each other."""

    def __init__(self, seed: int = 0) -> None:
        self.seed = int(seed)

    def infer_relative_search_space(self, study, trial):  # no joint sampling
        return {}

    def sample_relative(self, study, trial, search_space):
        return {}

    def sample_independent(self, study, trial, param_name, param_distribution):
        key = [self.seed, trial.number, zlib.crc32(param_name.encode("utf-8"))]
        state = int(np.random.SeedSequence(key).generate_state(1)[0])
        # Optuna's own random sampler does the distribution arithmetic (log scales, steps)
        return optuna.samplers.RandomSampler(seed=state).sample_independent(
            study, trial, param_name, param_distribution
        )


def trial_seed(seed: int, trial: int) -> int:
    """The training seed of trial ``trial`` of a search seeded ``seed``: from
    ``SeedSequence([seed, salt, trial])``, so trials never share a fold's run (as ``seed + trial``
    did: trial t + 1, fold i was trial t, fold i + 1)."""
    return int(np.random.SeedSequence([seed, 0x5EA7C4, trial]).generate_state(1)[0])


def suggest(trial: optuna.Trial, annotated: bool) -> dict[str, Any]:
    """One point of the search space (the thesis's ranges)."""
    depth = trial.suggest_int("depth", 1, 4)
    params: dict[str, Any] = {
        "k": trial.suggest_int("k", 0, K_MAX),
        "l": trial.suggest_int("l", 0, L_MAX),
        "lr": trial.suggest_float("lr", 1e-4, 3e-3, log=True),
        "dropout": trial.suggest_float("dropout", 0.1, 0.8),
        "lambda1": trial.suggest_float("lambda1", 0.0, 4.0),
        "lambda2": trial.suggest_float("lambda2", 0.0, 2.0) if annotated else 0.0,
        "embed_fau": trial.suggest_categorical("embed_fau", [16, 32, 64, 128]),
        "embed_head": trial.suggest_categorical("embed_head", [8, 16, 32, 64]),
        "hidden": [
            trial.suggest_categorical(f"width_{i}", [8, 16, 32, 64, 128, 256]) for i in range(depth)
        ],
    }
    return params


_PARAM_FIELDS: dict[str, tuple[type, str]] = {
    **{k: (FeatureConfig, k) for k in FEATURE_KEYS},
    **{k: (MappingConfig, k) for k in MAPPING_KEYS},
    **{k: (TrainConfig, k) for k in TRAIN_KEYS},
}


def check_params(params: Any) -> dict[str, Any]:
    """Hyper-parameters (a search's best_params.json, or flags) checked key by key: unknown
    keys, wrong types and impossible values are a :class:`ParamsError`."""
    if not isinstance(params, dict):
        raise ParamsError(f"hyper-parameters must be a JSON object, got {type(params).__name__}")
    params = {k: v for k, v in params.items() if not str(k).startswith("_")}
    unknown = set(params) - set(_PARAM_FIELDS) - {"depth"}
    unknown -= {k for k in params if str(k).startswith("width_")}
    if unknown:
        raise ParamsError(f"unknown hyper-parameter(s) {sorted(map(str, unknown))}")
    out: dict[str, Any] = {}
    for k, v in params.items():
        if k in _PARAM_FIELDS:
            cls, name = _PARAM_FIELDS[k]
            try:
                out[k] = check_value(cls, name, v, "hyper-parameter")
            except ConfigError as e:
                raise ParamsError(str(e)) from None
        elif isinstance(v, int) and not isinstance(v, bool) and v >= 1:
            out[k] = v  # depth / width_i: the search's own record of "hidden"
        else:
            raise ParamsError(f"hyper-parameter {k!r} must be a positive integer, got {v!r}")
    if "hidden" in out:
        out["hidden"] = list(out["hidden"])
    try:  # the ranges too, before any data is read: build the configs once
        f = replace(FeatureConfig(), **{k: out[k] for k in FEATURE_KEYS if k in out})
        sizes = {k: out[k] for k in MAPPING_KEYS if k in out}
        if "hidden" in sizes:
            sizes["hidden"] = tuple(sizes["hidden"])
        MappingConfig(window=f.window, n_head=f.n_head, **sizes)
        replace(TrainConfig(), **{k: out[k] for k in TRAIN_KEYS if k in out})
    except ValueError as e:
        raise ParamsError(str(e)) from None
    return out


def apply_params(
    params: dict[str, Any],
    features: FeatureConfig,
    train: TrainConfig,
    data: dict[EpisodeKey, EpisodeData],
) -> tuple[FeatureConfig, MappingConfig, TrainConfig]:
    """Hyper-parameters (as saved by a search) applied to base configs."""
    params = check_params(params)
    try:
        f = replace(features, **{k: params[k] for k in FEATURE_KEYS if k in params})
        sizes = {k: params[k] for k in MAPPING_KEYS if k in params}
        if "hidden" in sizes:
            sizes["hidden"] = tuple(sizes["hidden"])
        t = replace(train, **{k: params[k] for k in TRAIN_KEYS if k in params})
        return f, mapping_for(f, data, **sizes), t
    except (ConfigError, ValueError) as e:
        raise ParamsError(str(e)) from None


def study_settings(
    holdout: dict[str, str],
    folds: int,
    features: FeatureConfig,
    train: TrainConfig,
    seed: int,
    annotated: bool,
) -> dict[str, Any]:
    """What a study's scores depend on; every worker of one study must agree on all of it."""
    t = train.to_dict()
    t.pop("device", None)  # a worker on a GPU may join a CPU study
    return {
        "holdout": dict(sorted(holdout.items())),
        "folds": folds,
        "features": features.to_dict(),
        "train": t,
        "seed": seed,
        "annotated": annotated,
    }


def _differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict) and key != "holdout":
            out += [f"{key}.{d}" for d in _differences(a, b)]
        elif key == "holdout":
            out.append("holdout (another split)")
        else:
            out.append(f"{key} (study: {json.dumps(a)}, now: {json.dumps(b)})")
    return out


def open_study(storage: str, study_name: str, seed: int) -> optuna.Study:
    """Create or load a study; a storage that cannot be opened is a :class:`SearchError`."""
    # Optuna's own handler keeps whatever stderr existed at first use; go through the logging
    # module instead, and only for warnings (progress has its own bar).
    optuna.logging.disable_default_handler()
    optuna.logging.enable_propagation()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        return optuna.create_study(
            study_name=study_name, storage=storage, direction="minimize", load_if_exists=True,
            sampler=TrialSeededSampler(seed),
        )  # fmt: skip
    except Exception as e:  # SQLAlchemy, drivers and Optuna raise many kinds for a bad URL
        text = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
        raise SearchError(f"{storage}: cannot open the study storage ({text})") from None


def run_search(
    data: dict[EpisodeKey, EpisodeData],
    holdout: dict[str, str],
    features: FeatureConfig,
    train: TrainConfig,
    trials: int,
    storage: str,
    study_name: str,
    seed: int = 0,
    max_folds: int | None = None,
    on_best: Callable[[dict[str, Any]], None] | None = None,
    on_fold: Callable[[int, int, float], None] | None = None,
    progress: bool = True,
    split: dict[str, Any] | None = None,
) -> optuna.Study:
    """Run ``trials`` more trials of the study (created or resumed) and return it.

    ``on_best`` receives the best parameters so far (with ``_score``, ``_trial``, ``_study``
    and, when given, ``_split``) after every trial that improved them; the command writes
    them to ``best_params.json``."""
    if trials < 1:
        raise SearchError(f"{study_name}: trials must be >= 1, got {trials}")
    annotated = all(d.annotations is not None for d in data.values())
    folds = participant_folds(episodes_by_participant(data), holdout, train.seed)
    if max_folds is not None:
        folds = folds[:max_folds]
    settings = study_settings(holdout, len(folds), features, train, seed, annotated)
    study = open_study(storage, study_name, seed)
    recorded = study.user_attrs.get("settings")
    if recorded is None and study.trials:
        raise SearchError(
            f"{storage}: study {study_name!r} has {len(study.trials)} trials but no recorded"
            " settings (made by an older version): start a new --study"
        )
    if recorded is None:
        study.set_user_attr("settings", settings)
        if split is not None:
            study.set_user_attr("split", split)
    elif recorded != settings:
        diff = "; ".join(_differences(recorded, settings))
        raise SearchError(
            f"{storage}: study {study_name!r} was run with other settings, its scores could"
            f" not be compared with this worker's: {diff}. Resume it with the same options,"
            " or start a new --study"
        )

    def objective(trial: optuna.Trial) -> float:
        params = suggest(trial, annotated)
        f, m, t = apply_params(
            params, features, replace(train, seed=trial_seed(train.seed, trial.number)), data
        )
        trial.set_user_attr("params", params)

        def fold_done(i: int, loss: float) -> None:
            trial.report(loss, i)
            if on_fold:
                on_fold(trial.number, i, loss)

        result = cross_validate(data, f, m, t, holdout, folds, fold_done)
        trial.set_user_attr("per_participant", result["per_participant"])
        return result["mean_validation_ce"]

    def report_best(study: optuna.Study, trial) -> None:
        if on_best is None:
            return
        try:
            best = study.best_trial
        except ValueError:  # no finished trial yet
            return
        if best.number != trial.number:
            return
        payload = {**best.user_attrs["params"], "_score": best.value, "_trial": best.number}
        payload["_study"] = study_name
        if split is not None:
            payload["_split"] = split
        on_best(payload)

    study.optimize(objective, n_trials=trials, callbacks=[report_best], show_progress_bar=progress)
    return study


def best_params(study: optuna.Study, split: dict[str, Any] | None = None) -> dict[str, Any]:
    """The best trial's parameters as best_params.json holds them."""
    best = study.best_trial
    payload = {**best.user_attrs["params"], "_score": best.value, "_trial": best.number}
    payload["_study"] = study.study_name
    if split is not None:
        payload["_split"] = split
    return payload
