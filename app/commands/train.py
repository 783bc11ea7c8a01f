"""``empathic split | train | search | model ...``: the holdout split, training the reaction
mapping, and its model files.

The holdout split is an artefact (``reaction.split``): ``empathic split`` writes it once,
``search``, ``train`` and ``evaluate`` read it (``--split``), and every model carries the split
it was trained with. Without ``--split``, ``train`` draws a new split (``--split-seed``) and
writes it beside the model (``MODEL.split.json``); ``search`` keeps its own in
``OUT/split.json`` and passes it on to ``train`` through ``best_params.json``.
"""

from __future__ import annotations

import argparse
import codecs
import contextlib
import json
import math
import os
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
from collections.abc import Mapping
from dataclasses import replace
from datetime import UTC, datetime
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, TextIO

from tqdm import tqdm

from app.argtypes import NON_NEGATIVE_INT, POSITIVE_INT, SEED, device, float_in, int_in
from app.errors import CommandError, warn
from app.outputs import check_output, check_output_dir, sidecar, write_text

SPLIT_HELP = (
    "holdout split file (from 'empathic split', a search's OUT/split.json, or a model's"
    " MODEL.split.json); default: a new split drawn with --split-seed and written beside the"
    " model as MODEL.split.json"
)


def register(commands: argparse._SubParsersAction) -> None:
    split = commands.add_parser(
        "split", help="write the holdout split of a dataset (one episode per participant)",
        description="Choose one holdout episode per participant, once, and write it as a split"
                    " file for search, train and evaluate (--split). Each participant's holdout"
                    " depends on the seed and its id alone, and --extend keeps every entry of an"
                    " existing split: adding participants never moves an existing holdout. The"
                    " file records the dataset's content fingerprints.",
    )  # fmt: skip
    split.add_argument("dataset", type=Path, metavar="DATASET")
    split.add_argument("--out", type=Path, required=True, metavar="SPLIT", help="file to write")
    split.add_argument("--seed", type=SEED, default=0, help="seed of a new split (default 0)")
    split.add_argument(
        "--extend",
        type=Path,
        default=None,
        metavar="SPLIT",
        help="keep this split's entries and add the dataset's participants it lacks",
    )
    split.add_argument("--force", action="store_true", help="replace an existing --out")
    split.set_defaults(run=_split)

    train = commands.add_parser(
        "train", help="train a reaction mapping on a stage-1 dataset",
        description="Train the reaction mapping with the thesis's split: the holdout episode of"
                    " each participant (--split) is set aside for the final evaluation only;"
                    " half of one other episode per participant is the early-stopping split;"
                    " the rest trains. Defaults are the thesis's best configuration; --params"
                    " takes the best_params.json of a search (and its split). The model file"
                    " keeps the feature config, the split and the training history; a summary"
                    " is written beside it as MODEL.summary.json. --runs N repeats the training"
                    " with N seeds (--ensemble keeps them all), --calibrate fits a temperature.",
    )  # fmt: skip
    train.add_argument("dataset", type=Path, metavar="DATASET")
    train.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="MODEL",
        help="model file to write (and MODEL.summary.json beside it)",
    )
    _hyper_options(train)
    train.add_argument(
        "--cv",
        action="store_true",
        help="also run the per-participant folds and record the mean validation"
        " loss (the model-selection score)",
    )
    train.add_argument(
        "--folds", type=POSITIVE_INT, default=None, help="with --cv: only the first N folds"
    )
    g = train.add_argument_group("runs, ensembles and calibration")
    g.add_argument(
        "--runs",
        type=int_in(1, 100),
        default=1,
        metavar="N",
        help="train N runs that differ only in their seed (run 0: --seed; run i:"
        " SeedSequence([seed, i])) on the same split and early-stopping halves, and report each"
        " run's best early-stopping cross-entropy and epoch, with mean and sd; the model saved"
        " is run 0 unless --ensemble (default 1, at most 100)",
    )
    g.add_argument(
        "--ensemble",
        action="store_true",
        help="save all --runs networks (at least 2) as one model whose predictions are the"
        " mean of their probabilities",
    )
    g.add_argument(
        "--calibrate",
        action="store_true",
        help="fit a temperature on the early-stopping split's reward events (their pooled"
        " log-probabilities, as the belief sees them; never the holdout) and store it in the"
        " model: every prediction is then softmax(log p / T)",
    )
    train.add_argument("--force", action="store_true", help="replace existing outputs")
    train.set_defaults(run=_train)

    search = commands.add_parser(
        "search", help="random search over the thesis's hyper-parameter ranges (Optuna)",
        description="Random search over k, l, learning rate, dropout, lambda1, lambda2, depth"
                    " and widths. Each trial trains one model per participant fold and scores"
                    " the mean validation cross-entropy; holdout episodes are never read. Trials"
                    " are stored in an RDB: a SQLite file by default, or any SQLAlchemy URL"
                    " (--storage postgresql://...) so workers on many machines can share one"
                    " --study; a trial's parameters derive from the seed and its trial number,"
                    " so workers never repeat each other, and a worker whose folds, epochs,"
                    " split or feature settings differ from the study's is refused. The best"
                    " parameters so far, with the split, are kept in OUT/best_params.json for"
                    " 'empathic train --params'.",
    )  # fmt: skip
    search.add_argument("dataset", type=Path, metavar="DATASET")
    search.add_argument(
        "--trials", type=POSITIVE_INT, required=True, help="trials to run (this worker)"
    )
    search.add_argument(
        "--out",
        type=Path,
        default=Path("search"),
        help="folder for the SQLite storage, split.json and best_params.json",
    )
    search.add_argument(
        "--storage", default=None, help="RDB URL (default: sqlite:///OUT/search.db)"
    )
    search.add_argument("--study", default="empathic", help="study name (default 'empathic')")
    search.add_argument(
        "--folds",
        type=POSITIVE_INT,
        default=None,
        help="score each trial on the first N participant folds only (faster; the thesis used all)",
    )
    search.add_argument("--max-epochs", type=POSITIVE_INT, default=40)
    search.add_argument("--seed", type=SEED, default=0, help="sampler and training seed")
    search.add_argument(
        "--split",
        type=Path,
        default=None,
        metavar="SPLIT",
        help="holdout split file; default: OUT/split.json, made with --split-seed if absent",
    )
    search.add_argument("--split-seed", type=SEED, default=0, help="seed of a new split")
    search.add_argument("--device", type=device, default="auto")
    search.add_argument(
        "--force", action="store_true", help="replace a best_params.json of another study"
    )
    search.set_defaults(run=_search)

    model = commands.add_parser("model", help="model files: import, inspect, rebuild the default")
    msub = model.add_subparsers(dest="model_command", metavar="COMMAND", required=True)
    imp = msub.add_parser(
        "import-original", help="convert the original EMPATHIC weights into our model format",
        description="Read a state dict saved by the original EMPATHIC code (torch's zip format"
                    " or its legacy one of torch < 1.6, loaded with weights_only) and write it"
                    " as a model file. Sizes come from the state dict; the window's split into"
                    " k frames before and l after the event is not stored there (13 frames:"
                    " k=0, l=12; 23 frames: k=4, l=18; otherwise give --k and --l).",
    )  # fmt: skip
    imp.add_argument("file", type=Path, metavar="FILE")
    imp.add_argument("out", type=Path, metavar="OUT")
    imp.add_argument("--k", type=NON_NEGATIVE_INT, default=None)
    imp.add_argument("--l", type=NON_NEGATIVE_INT, default=None)
    imp.add_argument("--force", action="store_true", help="replace existing outputs")
    imp.set_defaults(run=_import)
    info = msub.add_parser(
        "info",
        help="print a model's feature config, window, sizes, training",
        description="MODEL is a model file, or 'default' for the mapping shipped with the package.",
    )
    info.add_argument("model", type=Path, metavar="MODEL")
    info.set_defaults(run=_info)
    build = msub.add_parser(
        "build-default", help="rebuild the default mapping shipped with the package",
        description="Simulate a 17 x 3 stage-1 dataset (seed 7) and train the default mapping on"
                    " it with the thesis's configuration but dropout 0.3, 4 seeds kept as an"
                    " ensemble (a few minutes). The build runs in a child process whose"
                    " numerical kernels are pinned - one thread, ATen's baseline kernels, MKL's"
                    " compatible branch, NumPy's baseline - whatever this environment asks for,"
                    " so that the result is the same on every x86-64 machine (the test suite"
                    " checks that it reproduces the shipped file). The result is labelled as"
                    " trained on SIMULATED participants. From a checkout:"
                    " empathic model build-default --out reaction/models/default.pt --force",
    )  # fmt: skip
    build.add_argument("--out", type=Path, required=True)
    build.add_argument("--seed", type=SEED, default=7)
    build.add_argument(
        "--device",
        type=device,
        default="cpu",
        help="cpu (default: reproducible); another device gives other weights",
    )
    build.add_argument("--force", action="store_true", help="replace existing outputs")
    # set by the command for the child process it starts (see _build_in_pinned_process)
    build.add_argument("--pinned-child", action="store_true", help=argparse.SUPPRESS)
    build.set_defaults(run=_build_default)


def _hyper_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("hyper-parameters (defaults: the thesis's best)")
    g.add_argument(
        "--params",
        type=Path,
        default=None,
        metavar="JSON",
        help="hyper-parameters from a search (best_params.json, which also names the search's"
        " split); flags override it",
    )
    g.add_argument(
        "--k", type=int_in(0, 200), default=None, help="pooled frames before the event (0)"
    )
    g.add_argument(
        "--l", type=int_in(0, 200), default=None, help="pooled frames after the event (12)"
    )
    g.add_argument(
        "--lr", type=float_in(0.0, 1.0, lo_open=True), default=None, help="Adam lr (1e-3)"
    )
    g.add_argument("--dropout", type=float_in(0.0, 0.99), default=None, help="in [0, 1) (0.63)")
    g.add_argument(
        "--lambda1", type=float_in(0.0), default=None, help="weight of the sign loss (2)"
    )
    g.add_argument("--lambda2", type=float_in(0.0), default=None, help="weight of the aux loss (1)")
    g.add_argument("--hidden", default=None, help="widths, e.g. 128,128,64,8")
    g.add_argument("--batch-size", type=int_in(2), default=None, help="at least 2 (8)")
    g.add_argument("--max-epochs", type=POSITIVE_INT, default=40)
    g.add_argument("--patience", type=POSITIVE_INT, default=6)
    g.add_argument(
        "--epoch-windows",
        type=POSITIVE_INT,
        default=None,
        help="windows drawn per epoch (default: the training set size)",
    )
    g.add_argument(
        "--anchors",
        choices=("step", "onset"),
        default="step",
        help="training windows per event: every pooled frame of its step (the"
        " original) or its onset only",
    )
    g.add_argument("--no-aux", action="store_true", help="train without the auxiliary head")
    g.add_argument("--seed", type=SEED, default=0, help="training seed")
    g.add_argument("--split", type=Path, default=None, metavar="SPLIT", help=SPLIT_HELP)
    g.add_argument(
        "--split-seed", type=SEED, default=0, help="seed of a new split (without --split)"
    )
    g.add_argument(
        "--device", type=device, default="auto", help="auto (CUDA if present, else CPU), cpu, cuda"
    )


def _check_device(name: str) -> None:
    from reaction.mapping import pick_device

    pick_device(name)  # DeviceError ("--device X: ...") before any work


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


def _read_params(path: Path) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """(hyper-parameters, the search's split or None) of a best_params.json."""
    from reaction.jsonfile import read_json
    from reaction.search import ParamsError, check_params

    raw = read_json(path, "parameter file")
    try:
        params = check_params(raw)
    except ParamsError as e:
        raise CommandError(path, str(e)) from None
    split = raw.get("_split") if isinstance(raw, dict) else None
    if split is not None and not isinstance(split, dict):
        raise CommandError(path, "'_split' must be a split object")
    return params, split


def _params_from_args(args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any] | None]:
    from reaction.search import ParamsError, check_params

    params: dict[str, Any] = {}
    split = None
    if args.params is not None:
        params, split = _read_params(args.params)
    for key in ("k", "l", "lr", "dropout", "lambda1", "lambda2", "batch_size"):
        value = getattr(args, key)
        if value is not None:
            params[key] = value
    if args.hidden:
        try:
            params["hidden"] = [int(h) for h in args.hidden.split(",")]
        except ValueError:
            raise CommandError(
                "--hidden", f"{args.hidden!r} is not a comma-separated list of integers"
            ) from None
    try:
        return check_params(params), split
    except ParamsError as e:
        raise CommandError(args.params or "options", str(e)) from None


def _training_error(root: Path, e: Exception) -> CommandError:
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
            raise _training_error(root, e) from None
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
        raise _training_error(root, e) from None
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
            raise _training_error(root, e) from None
    return model, data


def _summary(model) -> str:
    summary = {
        "feature_config": model.features.to_dict(),
        "mapping_config": model.config.to_dict(),
        "members": len(model.members),
        "temperature": model.temperature,
        "metadata": model.metadata,
    }
    return json.dumps(summary, indent=2, default=str) + "\n"


def _save_model(model, out: Path) -> None:
    """The model, then its summary sidecar (``MODEL.summary.json``: never the model itself)."""
    model.save(out)
    write_text(sidecar(out, "summary.json"), _summary(model))


def _check_model_outputs(out: Path, inputs: list, force: bool, split_too: bool = False) -> None:
    check_output(out, inputs=inputs, force=force, what="model file")
    check_output(sidecar(out, "summary.json"), inputs=inputs, force=force, what="model summary")
    if split_too:
        check_output(sidecar(out, "split.json"), inputs=inputs, force=force, what="split file")


def _load_split(path: Path):
    from reaction.split import Split

    return Split.load(path)  # SplitError / JSONFileError name the file


def _split(args: argparse.Namespace) -> int:
    from reaction.dataset import Dataset
    from reaction.split import Split, dataset_fingerprints

    check_output(args.out, inputs=[args.dataset, args.extend], force=args.force, what="split file")
    old = _load_split(args.extend) if args.extend is not None else None
    dataset = Dataset.open(args.dataset)
    if not dataset.complete:
        warn(f"{args.dataset}: the dataset is marked incomplete")
    episodes = {p.id: list(p.episodes) for p in dataset.participants}
    fingerprint, prints = dataset_fingerprints(dataset)
    try:
        if old is None:
            split, added = Split.create(episodes, args.seed, fingerprint, prints), sorted(episodes)
        else:
            split, added = old.extend(episodes, fingerprint, prints)
    except ValueError as e:  # "participant P01: 1 episode(s) ..."
        raise _training_error(args.dataset, e) from None
    if old is not None:
        split.holdout_for(episodes, args.extend)  # every kept holdout must still exist
    write_text(args.out, split.to_json())
    kept = len(split.holdout) - len(added)
    print(
        f"wrote {args.out}: {len(split.holdout)} participants (seed {split.seed}),"
        f" {len(added)} new" + (f", {kept} kept as they were" if old is not None else "")
    )
    print(f"  next: empathic train {args.dataset} --split {args.out} --out MODEL.pt")
    return 0


def _train(args: argparse.Namespace) -> int:
    from reaction.split import Split

    _check_device(args.device)
    params, params_split = _params_from_args(args)
    split, source = None, None
    if args.split is not None:
        split, source = _load_split(args.split), str(args.split)
        if params_split is not None and Split.from_dict(params_split, args.params) != split:
            raise CommandError(
                args.split, f"not the split of the search in {args.params}; give one of them"
            )
    elif params_split is not None:
        split, source = Split.from_dict(params_split, args.params), f"{args.params} (_split)"
    if args.ensemble and args.runs < 2:
        raise CommandError("--ensemble", f"needs --runs 2 or more (got --runs {args.runs})")
    new_split = split is None
    _check_model_outputs(args.out, [args.dataset, args.params, args.split], args.force, new_split)
    overrides = {
        "max_epochs": args.max_epochs,
        "patience": args.patience,
        "epoch_windows": args.epoch_windows,
        "anchors": args.anchors,
        "seed": args.seed,
        "device": args.device,
    }
    model, _ = train_model(
        args.dataset,
        params,
        overrides,
        args.split_seed,
        args.no_aux,
        args.cv,
        args.folds,
        split=split,
        split_source=source,
        runs=args.runs,
        ensemble=args.ensemble,
        calibrate=args.calibrate,
    )
    _save_model(model, args.out)
    m = model.metadata
    if new_split:
        path = sidecar(args.out, "split.json")
        write_text(path, json.dumps(m["split_file"], indent=2) + "\n")
        m["split_source"] = str(path)
    print(
        f"wrote {args.out} (trained on {m['trained_on']}): best epoch {m['best_epoch']}"
        f" of {len(m['history'])}, early-stopping cross-entropy"
        f" {min(h['test_ce'] for h in m['history']):.4f} (not the holdout),"
        f" {m['split']['windows']['train']} training windows, {m['seconds']} s"
    )
    print(
        f"  split: {m['split_source']}"
        + (" (new: pass it as --split to later runs)" if new_split else "")
    )
    runs = m["runs"]
    if runs["n"] > 1:
        print(f"  {runs['n']} runs (saved: {runs['saved']}):")
        for i, r in enumerate(runs["per_run"]):
            print(
                f"    run {i} (seed {r['seed']}): best early-stopping cross-entropy"
                f" {r['best_test_ce']:.4f} at epoch {r['best_epoch']} of {r['epochs']},"
                f" {r['seconds']} s"
            )
        print(
            f"    mean +- sd: {runs['best_test_ce_mean']:.4f} +- {runs['best_test_ce_sd']:.4f},"
            f" best epoch {runs['best_epoch_mean']:.1f} +- {runs['best_epoch_sd']:.1f}"
        )
        if "ensemble_test_ce" in runs:
            ce = runs["ensemble_test_ce"]
            print(f"    the ensemble's early-stopping cross-entropy: {ce:.4f}")
    if "calibration" in m:
        c = m["calibration"]
        print(
            f"  temperature {c['temperature']:.3f} (fitted on {c['events']} early-stopping"
            f" events): NLL {c['nll_before']:.4f} -> {c['nll_after']:.4f},"
            f" ECE {c['ece_before']:.4f} -> {c['ece_after']:.4f}"
        )
    if "cv" in m:
        print(
            f"  mean validation cross-entropy over {len(m['cv']['per_participant'])} folds:"
            f" {m['cv']['mean_validation_ce']:.4f}"
        )
    print(f"  next: empathic evaluate {args.out} {args.dataset}")
    return 0


def _search(args: argparse.Namespace) -> int:
    from reaction.features import FeatureConfig
    from reaction.jsonfile import JSONFileError, read_json
    from reaction.search import best_params, run_search
    from reaction.split import SplitError, split_for_dataset
    from reaction.training import TrainConfig, TrainingError, episodes_by_participant

    _check_device(args.device)
    out = args.out
    best_path, split_path = out / "best_params.json", out / "split.json"
    # best_params.json belongs to one study: a later worker of that study updates it, another
    # study's needs --force
    same_study = False
    if best_path.is_file() and not best_path.is_symlink():
        try:
            old = read_json(best_path, "parameter file")
            same_study = isinstance(old, dict) and old.get("_study") == args.study
        except JSONFileError:
            same_study = False
    # a search folder is resumed by design; only best_params.json and split.json are written
    resuming = same_study or (out / "search.db").is_file() or split_path.is_file()
    check_output_dir(out, [], inputs=[args.dataset, args.split], force=args.force or resuming)
    check_output(best_path, inputs=[args.dataset, args.split], force=args.force or same_study)
    storage = args.storage or f"sqlite:///{(out / 'search.db').as_posix()}"
    _check_storage(storage, args, explicit=args.storage is not None)
    if args.split is None and split_path.exists():
        split, source, write_split = _load_split(split_path), str(split_path), False
    elif args.split is not None:
        split, source, write_split = _load_split(args.split), str(args.split), False
    else:
        split, source, write_split = None, str(split_path), True
        check_output(split_path, inputs=[args.dataset], what="split file")

    dataset, data = load_dataset(args.dataset, FeatureConfig())
    episodes = episodes_by_participant(data)
    if split is None:
        try:
            split = split_for_dataset(dataset, episodes, args.split_seed)
        except SplitError as e:
            raise _training_error(args.dataset, e) from None
    holdout = split.holdout_for(episodes, source)
    try:
        train = TrainConfig(max_epochs=args.max_epochs, seed=args.seed, device=args.device)
    except ValueError as e:
        raise CommandError("options", str(e)) from None
    split_dict = split.to_dict()

    def on_best(payload: dict[str, Any]) -> None:
        write_text(best_path, json.dumps(payload, indent=2) + "\n")

    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        study = run_search(
            data,
            holdout,
            FeatureConfig(),
            train,
            args.trials,
            storage,
            args.study,
            seed=args.seed,
            max_folds=args.folds,
            on_best=on_best,
            split=split_dict,
        )
    except TrainingError as e:
        raise _training_error(args.dataset, e) from None
    finally:
        # a storage that could not be opened (or a search stopped before its first trial)
        # leaves no empty --out folder behind (rmdir fails on a folder with anything in it)
        if created:
            with contextlib.suppress(OSError):
                out.rmdir()
    if write_split:
        write_text(split_path, split.to_json())
    try:
        best = study.best_trial
    except ValueError:
        raise CommandError(storage, f"study {args.study!r} has no finished trial") from None
    write_text(best_path, json.dumps(best_params(study, split_dict), indent=2) + "\n")
    print(
        f"study {args.study!r} in {storage}: {len(study.trials)} trials;"
        f" best #{best.number}, mean validation cross-entropy {best.value:.4f}"
    )
    print(f"  parameters: {json.dumps(best.user_attrs['params'])}")
    print(f"  split: {source}")
    print(f"  next: empathic train {args.dataset} --params {best_path} --out model.pt")
    return 0


def _record_error(what: str, source: Any = None) -> ValueError:
    """A model whose recorded split cannot be read: scoring it would risk the episodes it
    trained on, so it is refused. The error names ``source`` (the model file) when known; else
    it is the error ``evaluate`` reports under the model file's name."""
    from app.bridges.evaluation import BaselineSplitError
    from reaction.split import SplitError

    what = f"the model's recorded split cannot be read: {what}"
    return SplitError(f"{source}: {what}") if source is not None else BaselineSplitError(what)


SQLITE_MAGIC = b"SQLite format 3\x00"
OPTUNA_TABLES = {"studies", "version_info"}  # an Optuna storage has these


def sqlite_file(url: str) -> Path | None:
    """The database file of a SQLite URL (SQLAlchemy's ``sqlite:///relative`` or
    ``sqlite:////absolute``); None for another database or an in-memory one."""
    scheme, sep, rest = url.partition("://")
    if not sep or scheme.split("+")[0].lower() != "sqlite" or not rest.startswith("/"):
        return None
    name = rest[1:].split("?")[0]
    return None if name in ("", ":memory:") else Path(name)


def _check_storage(storage: str, args: argparse.Namespace, explicit: bool) -> None:
    """A SQLite storage is an output like any other (it is written): not an input, nor inside
    one, not a link, FIFO or device, not a file of the search folder. An existing one is
    resumed, so it may exist - when it is a search storage (Optuna's), or an empty file."""
    path = sqlite_file(storage)
    if path is None:  # a server's database (postgresql://...): nothing on this disk to check
        return
    what = "search storage"
    check_output(path, inputs=[args.dataset, args.split], force=True, what=what)
    out = args.out
    for other in (out / "best_params.json", out / "split.json"):
        if path.resolve() == other.resolve():
            raise CommandError(path, f"the {what} would be overwritten by {other}; choose another")
    if explicit and not path.parent.is_dir():  # SQLite creates the file, never its folder
        raise CommandError(
            path, f"cannot open the study storage: folder {path.parent} does not exist"
        )
    if not path.exists() or path.stat().st_size == 0:
        return
    with open(path, "rb") as f:  # a regular file (checked above): reading cannot block
        magic = f.read(len(SQLITE_MAGIC))
    if magic != SQLITE_MAGIC:
        raise CommandError(path, f"the {what} exists and is not a SQLite database; not touching it")
    try:
        con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
        try:
            tables = {
                r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")
            }
        finally:
            con.close()
    except sqlite3.Error as e:
        raise CommandError(path, f"the {what} cannot be read ({e})") from None
    if tables and not tables >= OPTUNA_TABLES:
        raise CommandError(
            path,
            f"the {what} is another program's SQLite database, not a search's; not touching it",
        )


def _trained_episodes(meta: dict[str, Any]) -> dict[str, set[str]]:
    """participant -> the episodes the model's final training read (trained or early-stopped).
    The record's shape was checked when the model was loaded (``metadata_problem``)."""
    out: dict[str, set[str]] = {}
    parts = meta.get("split", {})
    for key in ("train", "test"):
        for row in parts.get(key, []):
            out.setdefault(row[0], set()).add(row[1])
    return out


def model_split(meta: dict[str, Any], source: Any = None):
    """The split a model was trained with (its ``split_file``, or for models made before split
    files existed, its recorded holdout and seed); None when it records none. A split file
    that is there but cannot be read is an error (see :func:`_record_error`), never None."""
    from reaction.split import Split, SplitError

    if meta.get("split_file") is not None:
        try:
            return Split.from_dict(meta["split_file"], "'split_file'")
        except SplitError as e:
            raise _record_error(str(e), source) from None
    holdout = meta.get("split", {}).get("holdout")
    if holdout is None:
        return None
    seed = meta.get("split_seed", 0)  # the seed of the first models' splits
    return Split(seed, dict(holdout), meta.get("dataset", {}).get("fingerprint"))


def _same_participants(meta: dict[str, Any], dataset: Any, participants: Any) -> set[str]:
    """The participants of ``dataset`` whose data is the model's own training data: the same
    participant fingerprint, or (for models that record only one) the same dataset's."""
    from reaction.split import dataset_fingerprints

    ds = meta.get("dataset", {})
    fingerprint, prints = dataset_fingerprints(dataset)
    trained_prints = ds.get("participant_fingerprints")
    if trained_prints is not None:
        return {p for p in participants if p in prints and trained_prints.get(p) == prints[p]}
    if ds.get("fingerprint") == fingerprint:
        return set(participants)
    return set()


def trained_episodes(model: Any, dataset: Any) -> set[tuple[str, str]]:
    """(participant, episode) of ``dataset`` that the model trained or early-stopped on:
    scoring them would flatter it."""
    meta = model.metadata if isinstance(model.metadata, dict) else {}
    pids = [p.id for p in dataset.participants]
    same = _same_participants(meta, dataset, pids)
    trained = _trained_episodes(meta)
    return {(p, e) for p, eps in trained.items() if p in same for e in eps}


def evaluation_holdout(model, dataset, data, split=None) -> tuple[dict[str, str], str]:
    """The episode to score for every participant of ``data``, and a phrase saying which.

    The holdout comes from ``split`` when given (a Split, or a split file's path), else from
    the split the model carries: a recorded entry is never recomputed. A participant the
    model's split lacks (one the model never saw) gets the split rule's episode. Refused
    (SplitError naming the dataset): any episode to score that the model trained on or
    early-stopped on - which is known for participants whose data is the model's own
    training data (same participant fingerprint, or the same dataset fingerprint)."""
    from reaction.split import Split, SplitError, holdout_episode
    from reaction.training import episodes_by_participant

    meta = model.metadata if isinstance(model.metadata, dict) else {}
    episodes = episodes_by_participant(data)
    recorded = model_split(meta)
    source = "the given split"
    if split is not None and not isinstance(split, Split):
        split, source = _load_split(Path(split)), str(split)
    if split is not None:
        holdout = split.holdout_for(episodes, source)
        which = "holdout episodes of the given split"
    else:
        seed = recorded.seed if recorded else 0
        holdout, new = {}, []
        for pid in sorted(episodes):
            if recorded and pid in recorded.holdout and recorded.holdout[pid] in episodes[pid]:
                holdout[pid] = recorded.holdout[pid]
            else:
                holdout[pid] = holdout_episode(pid, episodes[pid], seed)
                new.append(pid)
        if recorded is None:
            which = f"one episode per participant by the split rule (seed {seed})"
        elif not new:
            which = "holdout episodes of the model's training split"
        else:
            which = (
                f"holdout episodes of the model's training split; {len(new)} participant(s)"
                f" it does not record by the split rule (seed {seed})"
            )
    same = _same_participants(meta, dataset, episodes)
    if same != set(episodes) and split is None and recorded is not None:
        which += "; participants whose data differs from the model's training data are new to it"
    trained = _trained_episodes(meta)
    leaks = sorted(f"{p}/{e}" for p, e in holdout.items() if p in same and e in trained.get(p, ()))
    if leaks:
        shown = ", ".join(leaks[:5]) + (" ..." if len(leaks) > 5 else "")
        raise SplitError(
            f"{dataset.root}: refusing to score {len(leaks)} episode(s) the model trained or"
            f" early-stopped on ({shown}): evaluate with the split the model was trained with"
        )
    return holdout, which


def _import(args: argparse.Namespace) -> int:
    from reaction.mapping import ModelFileError, import_original, read_torch_file

    _check_model_outputs(args.out, [args.file], args.force)
    state = read_torch_file(args.file, "weights file")  # errors name the file
    if not isinstance(state, dict):
        raise CommandError(args.file, "not a state dict")
    try:
        model = import_original(state, args.k, args.l)
    except ModelFileError as e:
        raise CommandError(args.file, str(e)) from None
    model.metadata["source_file"] = args.file.name
    _save_model(model, args.out)
    c = model.config
    print(
        f"wrote {args.out}: window {c.window} (k={model.features.k}, l={model.features.l}),"
        f" hidden {list(c.hidden)}, aux {'yes' if c.aux_per_frame else 'no'}"
    )
    return 0


def _num(x: Any, fmt: str = ".4f") -> str:
    ok = isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
    return format(x, fmt) if ok else "?"


def _info(args: argparse.Namespace) -> int:
    from reaction.mapping import count_parameters, default_model_path, is_default_name, load_model

    model = load_model(args.model)
    c, f = model.config, model.features
    m = model.metadata if isinstance(model.metadata, dict) else {}
    print(f"{default_model_path() if is_default_name(args.model) else args.model}")
    print(f"  trained on: {m.get('trained_on', 'unknown')}")
    print(
        f"  window: {f.window} pooled frames, k={f.k} before and l={f.l} after the event"
        f" ({f.pool_size}-frame max pool, stride {f.pool_stride})"
    )
    print(f"  features: {json.dumps(f.to_dict())}")
    print(
        f"  network: FAU {c.n_fau}x{c.window} -> {c.embed_fau}, head {c.n_head}x{c.window} ->"
        f" {c.embed_head}, hidden {list(c.hidden)}, dropout {c.dropout},"
        f" aux {c.aux_per_frame}/frame; {count_parameters(model.network):,} parameters"
    )
    if len(model.members) > 1:
        print(
            f"  ensemble: {len(model.members)} networks, the mean of their probabilities;"
            f" {model.n_parameters():,} parameters in all"
        )
    calibration = m.get("calibration") if isinstance(m.get("calibration"), dict) else {}
    on = calibration.get("fitted_on")
    fitted = f" (fitted on the {on})" if isinstance(on, str) else ""
    print(
        f"  temperature: {model.temperature:g}"
        + (fitted if model.temperature != 1.0 else " (none: plain softmax)")
    )
    for key in (
        "origin",
        "source_file",
        "dataset",
        "split_seed",
        "split_source",
        "params",
        "train_config",
        "best_epoch",
        "seconds",
        "runs",
        "calibration",
        "created",
        "versions",
    ):
        if key in m:
            print(f"  {key}: {json.dumps(m[key], default=str)}")
    split = m.get("split")
    if isinstance(split, dict) and "holdout" in split:
        print(f"  holdout: {json.dumps(split['holdout'], default=str)}")
    history = m.get("history")
    if isinstance(history, list) and history and all(isinstance(h, dict) for h in history):
        ces = [h.get("test_ce") for h in history]
        ces = [x for x in ces if isinstance(x, int | float) and not isinstance(x, bool)]
        if ces:
            print(f"  best early-stopping cross-entropy (not the holdout): {_num(min(ces))}")
    cv = m.get("cv")
    if isinstance(cv, dict):
        print(f"  cross-validation: mean validation CE {_num(cv.get('mean_validation_ce'))}")
    return 0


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
    ``model build-default`` runs it in (:func:`pinned_environment`): elsewhere they depend on
    the CPU."""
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


# --- the pinned build process ------------------------------------------------------------------

# What torch's CPU build picks by the CPU it runs on, pinned for the default's build so that its
# file is the same on every x86-64 machine (the measurements: docs/mapping.md, "The default
# mapping"). ATen reads ATEN_CPU_CAPABILITY when torch is imported, hence a process of its own.
PINNED_ENV: dict[str, str] = {
    # ATen's baseline kernels, which every x86-64 runs: the AVX2 build (also what an AVX-512
    # CPU runs for this network) fuses multiply-adds and sums in other lanes
    "ATEN_CPU_CAPABILITY": "default",
    # MKL (every Linear's matrix products) in its reproducible branch; COMPATIBLE is the one
    # MKL honours on every x86-64 (asked for AVX2 on an AMD CPU, it falls back to AUTO)
    "MKL_CBWR": "COMPATIBLE",
    # one thread: a multi-threaded kernel sums in another order
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
}

# The caller's choices of instruction sets, dropped from the build's environment: the pins
# above replace the rest (and oneDNN is switched off in the build, see _check_pinned).
CAPABILITY_VARS = frozenset(
    {
        "MKL_ENABLE_INSTRUCTIONS",
        "MKL_DEBUG_CPU_TYPE",
        "ONEDNN_MAX_CPU_ISA",
        "DNNL_MAX_CPU_ISA",
        "ONEDNN_CPU_ISA_HINTS",
        "DNNL_CPU_ISA_HINTS",
        "NPY_ENABLE_CPU_FEATURES",
        "OPENBLAS_CORETYPE",
    }
)

STOP_GRACE_S = 10.0  # for the build process to remove its temporary dataset after a Ctrl-C


def pinned_environment(environ: Mapping[str, str]) -> dict[str, str]:
    """The environment of the build process: ``environ`` without its choices of instruction
    sets, with :data:`PINNED_ENV`, and NumPy (the simulation, the features) held to its
    baseline: none of the code paths it dispatches to by the CPU."""
    import numpy as np

    env = {k: v for k, v in environ.items() if k not in CAPABILITY_VARS}
    env.update(PINNED_ENV)
    simd = np.show_config(mode="dicts").get("SIMD Extensions", {})
    env["NPY_DISABLE_CPU_FEATURES"] = " ".join(simd.get("found", []) + simd.get("not found", []))
    return env


def _check_pinned() -> None:
    """In the build process: refuse to build unless the pins took effect (a torch that ignores
    ATEN_CPU_CAPABILITY, or --pinned-child given by hand), and keep oneDNN out: none of this
    network's kernels reaches it today, and it would pick its kernels by the CPU."""
    import torch

    wrong = [f"{k}={os.environ.get(k)}" for k, v in PINNED_ENV.items() if os.environ.get(k) != v]
    capability = torch.backends.cpu.get_cpu_capability()
    if capability != "DEFAULT":
        wrong.append(f"torch's CPU capability {capability}")
    if wrong:
        raise CommandError(
            "model build-default",
            f"the build process is not pinned ({', '.join(wrong)}): run it without --pinned-child",
        )
    torch.backends.mkldnn.enabled = False


def _relay(fd: int, stream: TextIO) -> None:
    """Copy what the build process writes to ``fd`` onto ``stream`` as it comes (progress bars
    redraw with carriage returns, so chunks, not lines)."""
    decoder = codecs.getincrementaldecoder("utf-8")(errors="replace")
    with open(fd, "rb", buffering=0) as pipe:
        while chunk := pipe.read(65536):
            # a closed or broken stream (piped into head): drain on, or the child would block
            with contextlib.suppress(OSError, ValueError):
                stream.write(decoder.decode(chunk))
                stream.flush()


def _stop(process: subprocess.Popen, grace: float) -> int:
    """Stop the build process and reap it; returns its exit status. SIGINT first, to its
    process group (its KeyboardInterrupt removes its temporary dataset), SIGKILL after
    ``grace`` seconds."""
    if process.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGINT)
        try:
            process.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGKILL)
    return process.wait()


def _build_in_pinned_process(args: argparse.Namespace) -> int:
    """Run this build again in a child process with :func:`pinned_environment`, and return
    its exit status (it prints its own errors, the project's way)."""
    from app.live.supervisor import PARENT_ENV

    argv = [sys.executable, "-m", "app.cli", "model", "build-default", "--out", str(args.out)]
    argv += ["--seed", str(args.seed), "--device", args.device, "--pinned-child"]
    argv += ["--force"] if args.force else []
    env = pinned_environment(os.environ)
    env[PARENT_ENV] = str(os.getpid())  # it dies with this process (die_with_parent)
    env["PYTHONUNBUFFERED"] = "1"  # its lines reach the terminal as they are written
    with tempfile.TemporaryDirectory(prefix="empathic-build-") as scratch:
        env["TMPDIR"] = scratch  # its simulated dataset: removed here, even if it was killed
        return _run_child(argv, env)


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _run_child(argv: list[str], env: dict[str, str]) -> int:
    """Run ``argv`` with its output relayed to this process's streams; returns its exit
    status. The child is stopped and reaped on every way out of here: after a Ctrl-C (or a
    SIGTERM, taken as one) it is interrupted in turn, and SIGKILLed after
    :data:`STOP_GRACE_S`."""
    from app.errors import EXIT_INTERRUPTED

    out_r, out_w = os.pipe()
    err_r, err_w = os.pipe()
    try:
        process = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=out_w,
            stderr=err_w,
            env=env,
            process_group=0,  # its own group: a Ctrl-C reaches this process, which stops it
        )
    except OSError as e:
        os.close(out_r)
        os.close(err_r)
        raise CommandError(argv[0], f"cannot start the build process ({e})") from None
    finally:
        os.close(out_w)
        os.close(err_w)
    relays = [
        threading.Thread(target=_relay, args=(fd, stream), daemon=True)
        for fd, stream in ((out_r, sys.stdout), (err_r, sys.stderr))
    ]
    # a SIGTERM would end this process at once, leaving the child to the kernel: take it as a
    # Ctrl-C (unless someone handles it already; handlers are set in the main thread only)
    term = threading.current_thread() is threading.main_thread()
    term = term and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    interrupted = False
    try:
        if term:
            signal.signal(signal.SIGTERM, _interrupt)
        for relay in relays:
            relay.start()
        code = process.wait()
    except KeyboardInterrupt:
        interrupted = True
        code = _stop(process, STOP_GRACE_S)
    finally:
        _stop(process, 0.0)  # any other way out (a second Ctrl-C among them)
        for relay in relays:
            if relay.ident is not None:  # started
                relay.join()
        if term:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if interrupted and code != EXIT_INTERRUPTED:
        raise KeyboardInterrupt  # it was killed before it could say so: main reports it
    if code < 0:
        raise CommandError(
            "model build-default",
            f"the build process (pid {process.pid}) was killed by"
            f" {signal.Signals(-code).name} before it finished",
        )
    return code


def _build_default(args: argparse.Namespace) -> int:
    _check_device(args.device)
    _check_model_outputs(args.out, [], args.force)  # before the minutes of work
    if not args.pinned_child:
        return _build_in_pinned_process(args)
    from app.live.supervisor import die_with_parent

    # stopped by SIGINT, which a shell's background job inherits ignored: a KeyboardInterrupt,
    # so that its temporary dataset goes too
    signal.signal(signal.SIGINT, signal.default_int_handler)
    die_with_parent(signal.SIGINT)
    _check_pinned()
    model = build_default(args.out, args.seed, args.device)
    _save_model(model, args.out)
    print(f"wrote {args.out}: {model.metadata['trained_on']}")
    return 0
