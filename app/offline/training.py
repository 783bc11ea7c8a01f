"""Training the reaction mapping on a stage-1 dataset: the dataset with its features, the
final model (its metadata carries the split it was trained with), and the shipped default's
recipe."""

from __future__ import annotations

import tempfile
from dataclasses import replace
from datetime import UTC, datetime
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from tqdm import tqdm

from app.errors import CommandError, warn


def load_dataset(root: Path, features):
    """(Dataset, episode data) of a dataset folder; warns when it is marked incomplete."""
    from reaction.dataset import Dataset
    from reaction.training import load_episodes

    dataset = Dataset.open(root)
    if not dataset.complete:
        warn(
            f"{root}: the dataset is marked incomplete (an interrupted recording or"
            " simulation?); run 'empathic dataset check' on it"
        )
    data = load_episodes(
        dataset,
        features,
        progress=lambda it: tqdm(it, desc="features", unit="episode", leave=False),
    )
    return dataset, data


def _version() -> str:
    try:
        return importlib_metadata.version("empathic")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def training_error(root: Path, e: Exception) -> CommandError:
    """A training-side error (which names no file) as a known error about the dataset."""
    text = str(e)
    return CommandError(root, text[len(f"{root}: ") :] if text.startswith(f"{root}: ") else text)


def train_model(
    root: Path,
    params: dict[str, Any],
    train_overrides: dict[str, Any],
    split_seed: int = 0,
    no_aux: bool = False,
    cv: bool = False,
    folds: int | None = None,
    label: str | None = None,
    split=None,
    split_source: str | None = None,
    runs: int = 1,
    ensemble: bool = False,
    calibrate: bool = False,
):
    """Train the final model on a dataset; returns (model, episode data).

    ``split`` (a :class:`reaction.split.Split`) decides the holdout; without it a new split
    of the dataset is drawn with ``split_seed``. The model's metadata carries the split.
    ``runs``, ``ensemble`` and ``calibrate``: see :func:`reaction.training.train_runs`."""
    import torch

    from reaction.features import FeatureConfig
    from reaction.mapping import MAX_PARAMETERS
    from reaction.search import ParamsError, apply_params
    from reaction.split import SplitError, dataset_fingerprints, split_for_dataset
    from reaction.training import (
        TrainConfig,
        TrainingError,
        cross_validate,
        episodes_by_participant,
        participant_folds,
        train_runs,
    )

    try:
        base_train = TrainConfig(**train_overrides)
    except ValueError as e:
        raise CommandError("options", str(e)) from None
    dataset, data = load_dataset(root, FeatureConfig())
    try:
        features, mapping, config = apply_params(params, FeatureConfig(), base_train, data)
    except ParamsError as e:
        raise CommandError("hyper-parameters", str(e)) from None
    if no_aux:
        mapping = replace(mapping, aux_per_frame=0)
        config = replace(config, lambda2=0.0)
    episodes = episodes_by_participant(data)
    if split is None:
        try:
            split = split_for_dataset(dataset, episodes, split_seed)
        except SplitError as e:  # "participant P01: 1 episode(s) ..."
            raise training_error(root, e) from None
        split_source = split_source or f"new (seed {split_seed})"
    holdout = split.holdout_for(episodes, split_source or root)  # SplitError names its source
    fingerprint, participant_prints = dataset_fingerprints(dataset)
    if ensemble and mapping.n_parameters * runs > MAX_PARAMETERS:
        raise CommandError(
            "--runs",
            f"an ensemble of {runs} networks of {mapping.n_parameters:,} parameters has"
            f" {mapping.n_parameters * runs:,}; at most {MAX_PARAMETERS:,} are allowed",
        )
    # one bar over every run's epochs: a run that stops early jumps to the next run's start
    bar = tqdm(total=runs * config.max_epochs, desc="training", unit="epoch", leave=False)
    if runs > 1:
        bar.set_postfix_str(f"run 1/{runs}")

    def tick(run: int, epoch: int) -> None:
        if runs > 1 and epoch == 1:
            bar.set_postfix_str(f"run {run + 1}/{runs}", refresh=False)
        bar.update(run * config.max_epochs + epoch - bar.n)

    try:
        trained = train_runs(
            data, features, mapping, config, holdout, runs, ensemble, calibrate, tick
        )
    except TrainingError as e:
        raise training_error(root, e) from None
    finally:
        bar.close()
    model, result, parts = trained.model, trained.results[0], trained.split
    simulated = bool(dataset.info.get("simulated"))
    model.metadata = {
        "trained_on": label or ("SIMULATED participants" if simulated else "recorded participants"),
        "dataset": {
            "path": str(root),
            "name": dataset.info.get("name"),
            "fingerprint": fingerprint,
            "participant_fingerprints": participant_prints,
            "simulated": simulated,
            "participants": len(dataset.participants),
        },
        "split_seed": split.seed,
        "split_source": split_source,
        "split_file": split.to_dict(),
        "split": parts,
        "history_columns": {
            "train_loss": "the three-part training loss, mean over the epoch's batches",
            "test_ce": "cross-entropy on the early-stopping split (the test halves), which"
            " chose the epoch kept; not the holdout",
        },
        "params": params,
        "train_config": config.to_dict(),
        "history": result.history,  # run 0's
        "best_epoch": result.best_epoch,
        "seconds": round(sum(r.seconds for r in trained.results), 1),
        "runs": trained.runs,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "versions": {"empathic": _version(), "torch": str(torch.__version__)},
    }
    if trained.calibration is not None:
        model.metadata["calibration"] = trained.calibration
    if cv:
        try:
            fold_list = participant_folds(episodes, holdout, config.seed)
            fold_list = fold_list[:folds] if folds else fold_list
            fbar = tqdm(total=len(fold_list), desc="folds", unit="fold", leave=False)
            model.metadata["cv"] = cross_validate(
                data, features, mapping, config, holdout, fold_list, lambda i, loss: fbar.update()
            )
            fbar.close()
        except TrainingError as e:
            raise training_error(root, e) from None
    return model, data


def default_build_overrides(device_name: str = "cpu") -> dict[str, Any]:
    """The training settings of ``model build-default``: the thesis's configuration, pinned
    to what makes it reproducible (one CPU thread: the sum order of a multi-threaded kernel
    changes the weights, and so does another device)."""
    return {"device": device_name, "threads": 1}


# The shipped recipe, chosen on the early-stopping cross-entropy (never the holdout) among the
# recipes of bench/mapping_table.py (docs/mapping.md, "Does the mapping earn its place"): the
# thesis's network with dropout 0.3 instead of 0.63, 4 training seeds kept as an ensemble. No
# temperature: it calibrates single events but over-sharpens the belief, which multiplies one
# person's correlated events (KL to the soft truth after 25 events 0.56 -> 1.75).
DEFAULT_PARAMS: dict[str, Any] = {"dropout": 0.3}


DEFAULT_RUNS = 4


def build_default(out: Path, seed: int = 7, device_name: str = "cpu", progress: bool = True):
    """Simulate the default's dataset and train the default mapping; returns the model (the
    caller saves it). Its weights are the shipped file's only in the pinned process that
    ``model build-default`` runs it in (:func:`app.offline.pinned.pinned_environment`):
    elsewhere they depend on the CPU."""
    from app.bridges.stage1 import SimulationConfig, simulate_dataset

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "simulated"
        config = SimulationConfig(seed=seed)
        summary = simulate_dataset(root, config, progress=progress)
        if progress:
            print(f"simulating a stage-1 dataset: {summary}")
        label = (
            f"SIMULATED participants (empathic simulate-dataset --participants"
            f" {config.participants} --episodes {config.episodes} --seed {seed})"
        )
        model, _ = train_model(
            root,
            dict(DEFAULT_PARAMS),
            default_build_overrides(device_name),
            0,
            label=label,
            split_source="new",
            runs=DEFAULT_RUNS,
            ensemble=True,
        )
    model.metadata["dataset"]["path"] = "(temporary)"
    model.metadata["split_source"] = "drawn with seed 0 (carried in this model)"
    model.metadata["rebuild"] = f"empathic model build-default --out PATH --seed {seed}"
    return model
