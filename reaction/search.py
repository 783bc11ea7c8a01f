"""Random search over the thesis's hyper-parameter ranges, scored by per-participant folds.

Optuna runs the search (RandomSampler, as the thesis's random search): trials are stored in
an RDB - a SQLite file by default, any SQLAlchemy URL (e.g. PostgreSQL) so that many workers
on many machines can share one study. A trial's score is the mean validation cross-entropy of
its per-participant folds (reaction.training); the holdout episodes are never read.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import optuna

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


def apply_params(
    params: dict[str, Any],
    features: FeatureConfig,
    train: TrainConfig,
    data: dict[EpisodeKey, EpisodeData],
) -> tuple[FeatureConfig, MappingConfig, TrainConfig]:
    """Hyper-parameters (as saved by a search) applied to base configs."""
    unknown = set(params) - FEATURE_KEYS - MAPPING_KEYS - TRAIN_KEYS - {"depth"}
    unknown -= {k for k in params if k.startswith("width_")}
    if unknown:
        raise ValueError(f"unknown hyper-parameter(s) {sorted(unknown)}")
    f = replace(features, **{k: int(params[k]) for k in FEATURE_KEYS if k in params})
    sizes = {k: params[k] for k in MAPPING_KEYS if k in params}
    if "hidden" in sizes:
        sizes["hidden"] = tuple(int(h) for h in sizes["hidden"])
    t = replace(train, **{k: params[k] for k in TRAIN_KEYS if k in params})
    return f, mapping_for(f, data, **sizes), t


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
    best_path: Path | None = None,
    on_fold: Callable[[int, int, float], None] | None = None,
    progress: bool = True,
) -> optuna.Study:
    """Run ``trials`` more trials of the study (created or resumed) and return it."""
    # Optuna's own handler keeps whatever stderr existed at first use; go through the logging
    # module instead, and only for warnings (progress has its own bar).
    optuna.logging.disable_default_handler()
    optuna.logging.enable_propagation()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    annotated = all(d.annotations is not None for d in data.values())
    folds = participant_folds(episodes_by_participant(data), holdout, train.seed)
    if max_folds is not None:
        folds = folds[:max_folds]
    study = optuna.create_study(
        study_name=study_name, storage=storage, direction="minimize", load_if_exists=True,
        sampler=optuna.samplers.RandomSampler(seed=seed),
    )  # fmt: skip
    study.set_user_attr("holdout", holdout)
    study.set_user_attr("folds", len(folds))

    def objective(trial: optuna.Trial) -> float:
        params = suggest(trial, annotated)
        f, m, t = apply_params(
            params, features, replace(train, seed=train.seed + trial.number), data
        )
        trial.set_user_attr("params", params)

        def fold_done(i: int, loss: float) -> None:
            trial.report(loss, i)
            if on_fold:
                on_fold(trial.number, i, loss)

        result = cross_validate(data, f, m, t, holdout, folds, fold_done)
        trial.set_user_attr("per_participant", result["per_participant"])
        return result["mean_validation_ce"]

    def save_best(study: optuna.Study, _trial) -> None:
        if best_path is None:
            return
        try:
            best = study.best_trial
        except ValueError:
            return
        best_path.write_text(json.dumps(
            {**best.user_attrs["params"], "_score": best.value, "_trial": best.number,
             "_study": study_name}, indent=2) + "\n")  # fmt: skip

    study.optimize(objective, n_trials=trials, callbacks=[save_best], show_progress_bar=progress)
    return study
