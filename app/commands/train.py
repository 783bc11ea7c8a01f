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
import contextlib
import json
import math
import signal
from pathlib import Path
from typing import Any

from app.argtypes import NON_NEGATIVE_INT, POSITIVE_INT, SEED, device, float_in, int_in
from app.errors import CommandError, warn
from app.offline.holdout import load_split
from app.offline.pinned import build_in_pinned_process, check_pinned
from app.offline.search_storage import check_storage
from app.offline.training import build_default, load_dataset, train_model, training_error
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
    # set by the command for the child process it starts (app.offline.pinned)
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


def _split(args: argparse.Namespace) -> int:
    from reaction.dataset import Dataset
    from reaction.split import Split, dataset_fingerprints

    check_output(args.out, inputs=[args.dataset, args.extend], force=args.force, what="split file")
    old = load_split(args.extend) if args.extend is not None else None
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
        raise training_error(args.dataset, e) from None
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
        split, source = load_split(args.split), str(args.split)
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
    check_storage(
        storage,
        dataset=args.dataset,
        split=args.split,
        out=args.out,
        explicit=args.storage is not None,
    )
    if args.split is None and split_path.exists():
        split, source, write_split = load_split(split_path), str(split_path), False
    elif args.split is not None:
        split, source, write_split = load_split(args.split), str(args.split), False
    else:
        split, source, write_split = None, str(split_path), True
        check_output(split_path, inputs=[args.dataset], what="split file")

    dataset, data = load_dataset(args.dataset, FeatureConfig())
    episodes = episodes_by_participant(data)
    if split is None:
        try:
            split = split_for_dataset(dataset, episodes, args.split_seed)
        except SplitError as e:
            raise training_error(args.dataset, e) from None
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
        raise training_error(args.dataset, e) from None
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


def _build_default(args: argparse.Namespace) -> int:
    _check_device(args.device)
    _check_model_outputs(args.out, [], args.force)  # before the minutes of work
    if not args.pinned_child:
        return build_in_pinned_process(args.out, args.seed, args.device, args.force)
    from app.live.supervisor import die_with_parent

    # stopped by SIGINT, which a shell's background job inherits ignored: a KeyboardInterrupt,
    # so that its temporary dataset goes too
    signal.signal(signal.SIGINT, signal.default_int_handler)
    die_with_parent(signal.SIGINT)
    check_pinned()
    model = build_default(args.out, args.seed, args.device)
    _save_model(model, args.out)
    print(f"wrote {args.out}: {model.metadata['trained_on']}")
    return 0
