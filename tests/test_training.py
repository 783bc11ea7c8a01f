"""Training, selection and evaluation end to end on a small simulated dataset."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import optuna
import pytest
import torch
from scipy.stats import wilcoxon

from reaction.calibration import apply_temperature, fit_temperature, negative_log_likelihood
from reaction.dataset import Dataset
from reaction.features import FeatureConfig, extract
from reaction.mapping import MappingModel, ModelFileError, ReactionMapping, load_model
from reaction.search import open_study, suggest
from reaction.training import (
    Part,
    TrainConfig,
    TrainingError,
    cross_validate,
    episodes_by_participant,
    event_log_probs,
    final_split,
    fit,
    gather,
    holdout_split,
    load_episodes,
    mapping_for,
    participant_folds,
    run_seeds,
    train_final,
    train_runs,
)

EPISODES = {f"P{i}": ["episode_1", "episode_2", "episode_3"] for i in range(1, 6)}


def test_the_holdout_is_one_episode_per_participant_and_is_never_trained_on():
    holdout = holdout_split(EPISODES, seed=3)
    assert set(holdout) == set(EPISODES) and holdout == holdout_split(EPISODES, seed=3)
    assert holdout != holdout_split(EPISODES, seed=4)
    train, test = final_split(EPISODES, holdout, seed=0)
    for part in (*train, *test):
        assert part.key[1] != holdout[part.key[0]]
    assert len(test) == len(EPISODES) and all(p.half in ("first", "second") for p in test)
    # each test half's other half trains; nothing appears twice
    for t in test:
        other = [p for p in train if p.key == t.key]
        assert len(other) == 1 and other[0].half not in (None, t.half)


def test_participant_folds_follow_the_thesis_split():
    holdout = holdout_split(EPISODES, seed=0)
    folds = participant_folds(EPISODES, holdout, seed=0)
    assert [f.target for f in folds] == sorted(EPISODES)
    for fold in folds:
        assert fold.validation.key[0] == fold.target
        assert fold.validation.key[1] != holdout[fold.target]
        assert sorted(p.key[0] for p in fold.test) == sorted(EPISODES)  # one half from everyone
        used = {(p.key, p.half) for p in (*fold.test, *fold.train)}
        assert len(used) == len(fold.test) + len(fold.train)
        for part in (*fold.test, *fold.train):
            assert part.key[1] != holdout[part.key[0]]
            assert part.key != fold.validation.key
        assert {p.key for p in fold.test}.isdisjoint({p.key for p in fold.train if p.half is None})


@pytest.fixture(scope="module")
def data(tiny_dataset):
    return load_episodes(Dataset.open(tiny_dataset), FeatureConfig())


def test_training_is_seeded_and_halves_split_events(data):
    features = FeatureConfig()
    holdout = holdout_split(episodes_by_participant(data), 0)
    train_parts, test_parts = final_split(episodes_by_participant(data), holdout, 0)
    train, test = gather(train_parts, data, features), gather(test_parts, data, features)
    config = TrainConfig(max_epochs=2, epoch_windows=300, seed=5, device="cpu")
    a = fit(train, test, mapping_for(features, data), config)
    b = fit(train, test, mapping_for(features, data), config)
    for (ka, va), (_, vb) in zip(
        a.network.state_dict().items(), b.network.state_dict().items(), strict=True
    ):
        assert np.array_equal(va.numpy(), vb.numpy()), ka
    assert len(a.history) == 2 and {"train_loss", "test_ce"} <= set(a.history[0])
    key = test_parts[0].key
    n_events = len(data[key].timeline.events())
    halves = [gather([p], data, features) for p in (test_parts[0],)]
    first = test_parts[0].half == "first"
    ev = halves[0].event
    assert (ev < (n_events + 1) // 2).all() if first else (ev >= (n_events + 1) // 2).all()


def test_tiny_end_to_end_train_then_evaluate(tiny_dataset, tmp_path, cli):
    model_path = tmp_path / "model.pt"
    code, out, _ = cli(
        "train",
        tiny_dataset,
        "--out",
        model_path,
        "--max-epochs",
        "3",
        "--epoch-windows",
        "600",
        "--cv",
        "--folds",
        "2",
    )
    assert code == 0 and "trained on SIMULATED participants" in out
    assert "mean validation cross-entropy over 2 folds" in out
    model = load_model(model_path)
    meta = model.metadata
    assert meta["dataset"]["simulated"] and len(meta["history"]) >= 1
    holdout = meta["split"]["holdout"]
    for pid, name, _half in meta["split"]["train"] + meta["split"]["test"]:
        assert name != holdout[pid]  # honest: the holdout never trains nor stops training
    summary = json.loads((tmp_path / "model.pt.summary.json").read_text())
    assert summary["feature_config"] == FeatureConfig().to_dict()
    assert "early-stopping" in summary["metadata"]["history_columns"]["test_ce"]
    assert "early-stopping cross-entropy" in out and "test cross-entropy" not in out
    split = json.loads((tmp_path / "model.pt.split.json").read_text())
    assert split["holdout"] == meta["split"]["holdout"]  # the new split, written beside it

    report_dir = tmp_path / "eval"
    code, out, _ = cli("evaluate", model_path, tiny_dataset, "--out", report_dir)
    assert code == 0 and "holdout episodes of the model's training split" in out
    report = json.loads((report_dir / "report.json").read_text())
    assert set(report["participants"]) == {"P01", "P02", "P03", "P04"}
    for pid, row in report["participants"].items():
        assert min(abs(row["tau"] - v) for v in (1, 1 / 3, -1 / 3, -1)) < 1e-9
        assert row["episode"] == holdout[pid]
        assert row["events"] > 20 and set(row["tau_after"]) >= {"5", "10", "25"}
    # the reported p is the one-sided signed-rank test of exactly the reported taus
    taus = [row["tau"] for row in report["participants"].values()]
    if any(taus):
        expected = wilcoxon(taus, alternative="greater").pvalue
        assert report["summary"]["wilcoxon_p"] == pytest.approx(expected)
        assert report["summary"]["wilcoxon_p"] >= 1 / 2 ** len(taus)  # 4 people: 1/16 at best
    assert "random_baseline" in report and "verdict" in report
    for png in ("tau_per_participant.png", "tau_vs_events.png", "loss_profile.png"):
        assert (report_dir / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    code, out, _ = cli(
        "evaluate-priors",
        model_path,
        tiny_dataset,
        "--out",
        tmp_path / "pri",
        "--repetitions",
        "5",
    )
    assert code == 0 and "second_best 0.9" in out
    priors = json.loads((tmp_path / "pri" / "priors.json").read_text())
    assert len(priors["priors"]) == 7 and priors["n_events"][0] == 0
    assert (tmp_path / "pri" / "prior_recovery.png").is_file()


def _search(cli, dataset, out, trials, *more):
    return cli(
        "search", dataset, "--trials", trials, "--folds", "1", "--max-epochs", "1", "--out", out,
        *more,
    )  # fmt: skip


def test_search_stores_trials_and_its_best_parameters_train(tiny_dataset, tmp_path, cli):
    out = tmp_path / "search"
    code, text, _ = _search(cli, tiny_dataset, out, 2)
    assert code == 0 and "2 trials" in text
    assert (out / "search.db").is_file()
    best = json.loads((out / "best_params.json").read_text())
    assert {"k", "l", "lr", "dropout", "lambda1", "hidden"} <= set(best)
    split = json.loads((out / "split.json").read_text())
    assert best["_split"] == split  # the search's holdout travels with its parameters
    # a second worker with the same (default) seed continues the same study without
    # repeating a trial: parameters derive from the trial number, not a per-process stream
    code, text, _ = _search(cli, tiny_dataset, out, 1)
    assert code == 0 and "3 trials" in text
    best = json.loads((out / "best_params.json").read_text())  # the third trial may be best
    study = optuna.load_study(study_name="empathic", storage=f"sqlite:///{out / 'search.db'}")
    params = [json.dumps(t.params, sort_keys=True) for t in study.trials]
    assert len(set(params)) == len(params) == 3
    code, text, _ = cli(
        "train", tiny_dataset, "--params", out / "best_params.json", "--out", tmp_path / "m.pt",
        "--max-epochs", "1", "--epoch-windows", "200",
    )  # fmt: skip
    assert code == 0 and "best_params.json (_split)" in text
    model = load_model(tmp_path / "m.pt")
    assert (model.features.k, model.features.l) == (best["k"], best["l"])
    assert list(model.config.hidden) == best["hidden"]
    assert model.metadata["split"]["holdout"] == split["holdout"]


def test_parallel_workers_with_one_seed_never_propose_the_same_trial(tmp_path):
    storage = f"sqlite:///{tmp_path / 's.db'}"
    workers = [open_study(storage, "w", seed=0) for _ in range(2)]  # two processes' view
    seen = []
    for _ in range(4):
        for study in workers:
            trial = study.ask()
            seen.append(json.dumps(suggest(trial, annotated=True), sort_keys=True))
            study.tell(trial, 1.0)
    assert len(set(seen)) == len(seen) == 8
    # and a trial's parameters are a function of the seed and its number alone
    again = open_study(f"sqlite:///{tmp_path / 't.db'}", "w", seed=0)
    assert json.dumps(suggest(again.ask(), annotated=True), sort_keys=True) == seen[0]


def test_resuming_a_study_with_other_settings_is_refused(tiny_dataset, tmp_path, cli):
    out = tmp_path / "search"
    assert _search(cli, tiny_dataset, out, 1)[0] == 0
    before = (out / "best_params.json").read_bytes()
    for option, value, what in (("--folds", "2", "folds"), ("--max-epochs", "2", "max_epochs")):
        settings = {"--folds": "1", "--max-epochs": "1", option: value}
        flat = [x for kv in settings.items() for x in kv]
        code, _, err = cli("search", tiny_dataset, "--trials", "1", "--out", out, *flat)
        assert code == 2 and "other settings" in err and what in err, err
    assert (out / "best_params.json").read_bytes() == before


def test_an_empty_validation_set_is_an_error_not_a_perfect_score(data, tiny_dataset):
    features = FeatureConfig()
    episodes = episodes_by_participant(data)
    holdout = holdout_split(episodes, 0)
    fold = participant_folds(episodes, holdout, 0)[0]
    key = fold.validation.key
    # the validation episode's camera stopped at once: none of its events has a window
    short = dict(data)
    ep = data[key]
    (ref,) = [r for r in Dataset.open(tiny_dataset).episodes(key[0]) if r.name == key[1]]
    frames = ref.frames().slice(0, 20)
    short[key] = dataclasses.replace(
        ep,
        features=extract(frames, features),
        annotations=None if ep.annotations is None else ep.annotations[:20],
    )
    config = TrainConfig(max_epochs=1, epoch_windows=100, device="cpu")
    mapping = mapping_for(features, data)
    assert len(gather([fold.validation], short, features)) == 0
    with pytest.raises(TrainingError, match="validation episode has no usable windows"):
        cross_validate(short, features, mapping, config, holdout, [fold])


def test_a_diverging_loss_fails_and_nothing_non_finite_is_saved(data, tmp_path):
    features = FeatureConfig()
    episodes = episodes_by_participant(data)
    holdout = holdout_split(episodes, 0)
    train_parts, test_parts = final_split(episodes, holdout, 0)
    train, test = gather(train_parts, data, features), gather(test_parts, data, features)
    config = TrainConfig(lr=1e30, max_epochs=3, epoch_windows=200, device="cpu")
    with pytest.raises(TrainingError, match="non-finite"):
        fit(train, test, mapping_for(features, data), config)
    net = ReactionMapping(mapping_for(features, data))
    with torch.no_grad():
        net.out.weight[0, 0] = float("nan")
    path = tmp_path / "nan.pt"
    with pytest.raises(ModelFileError, match="non-finite weights"):
        MappingModel(net, features).save(path)
    assert not path.exists() and list(tmp_path.iterdir()) == []


def _event_accuracy(model, data, holdout, features):
    """Share of holdout reward events whose pooled log-probabilities pick the right class."""
    hits = []
    for pid, name in holdout.items():
        w = gather([Part((pid, name))], data, features)
        logp = np.log(model.predict(w.fau, w.head, features))
        for event in np.unique(w.event):
            sel = w.event == event
            hits.append(logp[sel].mean(0).argmax() == w.label[sel][0])
    return float(np.mean(hits))


def test_the_mapping_learns_what_shuffled_labels_cannot(data):
    # the end-to-end tests only show that training runs; this one shows it learns: the same
    # recipe on labels shuffled across windows (faces no longer say anything) does clearly worse
    features = FeatureConfig()
    episodes = episodes_by_participant(data)
    holdout = holdout_split(episodes, 0)
    train_parts, test_parts = final_split(episodes, holdout, 0)
    train, test = gather(train_parts, data, features), gather(test_parts, data, features)
    shuffled = dataclasses.replace(train, label=np.random.default_rng(0).permutation(train.label))
    config = TrainConfig(max_epochs=10, patience=10, epoch_windows=1500, device="cpu")
    mapping = mapping_for(features, data)
    acc = {}
    for name, windows in (("real", train), ("shuffled", shuffled)):
        result = fit(windows, test, mapping, config)
        acc[name] = _event_accuracy(MappingModel(result.network, features), data, holdout, features)
    assert acc["real"] > acc["shuffled"] + 0.1, acc
    assert acc["real"] > 0.45, acc


def test_evaluate_refuses_a_model_that_is_not_there(tiny_dataset, tmp_path, cli):
    code, _, err = cli("evaluate", tmp_path / "nothing.pt", tiny_dataset, "--out", tmp_path / "e")
    assert code == 2 and "no such" in err


def _copy_dataset(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def _nan_annotations(root):
    path = next(root.glob("P01/*/annotations.csv"))
    lines = path.read_text().splitlines()
    head, *rest = lines
    cells = rest[5].split(",")
    cells[1] = " nan"
    rest[5] = ",".join(cells)
    path.write_text("\n".join([head, *rest]) + "\n")


def _write(path, text):
    path.write_text(text)
    return path


TRAIN_CASES = {
    # name: (extra arguments, the file the error must name: "params"/"dataset"/"out"/None)
    "lr inf": (["--lr", "inf"], None),
    "lr 0": (["--lr", "0"], None),
    "dropout 1": (["--dropout", "1"], None),
    "batch size 1": (["--batch-size", "1"], None),
    "max epochs 0": (["--max-epochs", "0"], None),
    "folds -1": (["--cv", "--folds", "-1"], None),
    "hidden of words": (["--hidden", "a,b"], None),
    "hidden of 10**6": (["--hidden", "1000000,1000000"], None),
    "device foo": (["--device", "foo"], None),
    "device cuda on a CPU build": (["--device", "cuda"], None),
    "params not JSON": (["--params", "{nope"], "params"),
    "params nested deeply": (["--params", "[" * 100000], "params"),
    "params a list": (["--params", "[1, 2]"], "params"),
    "params lr a string": (["--params", '{"lr": "fast"}'], "params"),
    "params hidden strings": (["--params", '{"hidden": ["a", "b"]}'], "params"),
    "params hidden huge": (["--params", '{"hidden": [1000000, 1000000]}'], "params"),
    "params unknown key": (["--params", '{"learning_rate": 0.1}'], "params"),
    "params k negative": (["--params", '{"k": -2}'], "params"),
}


@pytest.mark.parametrize("case", sorted(TRAIN_CASES))
def test_train_refuses_bad_options_and_parameters_before_any_work(
    case, tiny_dataset, tmp_path, cli
):
    if case == "device cuda on a CPU build" and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    extra, names = TRAIN_CASES[case]
    extra = list(extra)
    if names == "params":
        extra[1] = str(_write(tmp_path / "params.json", extra[1]))
    out = tmp_path / "m.pt"
    code, _, err = cli("train", tiny_dataset, "--out", out, *extra)
    assert code == 2 and "empathic: error:" in err, err
    if names == "params":
        assert f"empathic: error: {extra[1]}:" in err
    assert not out.exists() and not list(tmp_path.glob("m.pt*"))


def test_train_never_replaces_or_writes_into_its_inputs(tiny_dataset, tmp_path, cli):
    out = tmp_path / "m.pt"
    out.write_bytes(b"keep")
    code, _, err = cli("train", tiny_dataset, "--out", out, "--max-epochs", "1")
    assert code == 2 and f"empathic: error: {out}:" in err and "--force" in err
    assert out.read_bytes() == b"keep"
    inside = tiny_dataset / "m.pt"
    code, _, err = cli("train", tiny_dataset, "--out", inside, "--max-epochs", "1")
    assert code == 2 and "inside the input folder" in err and not inside.exists()
    params = _write(tmp_path / "p.json", "{}")
    code, _, err = cli("train", tiny_dataset, "--params", params, "--out", params)
    assert code == 2 and "also an input" in err and params.read_text() == "{}"
    # a model path ending in .json is not overwritten by its own summary
    model = tmp_path / "model.json"
    args = ["--max-epochs", "1", "--epoch-windows", "200"]
    assert cli("train", tiny_dataset, "--out", model, *args)[0] == 0
    load_model(model)
    assert (tmp_path / "model.json.summary.json").is_file()


def test_nan_in_the_annotations_fails_training_and_saves_nothing(tiny_dataset, tmp_path, cli):
    root = _copy_dataset(tiny_dataset, tmp_path / "ds")
    _nan_annotations(root)
    out = tmp_path / "m.pt"
    code, _, err = cli("train", root, "--out", out, "--max-epochs", "1", "--epoch-windows", "200")
    assert code == 2 and "annotations.csv" in err and "empathic: error:" in err, err
    assert not out.exists() and not list(tmp_path.glob("m.pt*"))


def test_train_warns_on_an_incomplete_dataset(tiny_dataset, tmp_path, cli):
    root = _copy_dataset(tiny_dataset, tmp_path / "ds")
    index = json.loads((root / "dataset.json").read_text())
    (root / "dataset.json").write_text(json.dumps({**index, "complete": False}))
    args = ["--max-epochs", "1", "--epoch-windows", "200"]
    code, _, err = cli("train", root, "--out", tmp_path / "m.pt", *args)
    assert code == 0 and "empathic: warning:" in err and "incomplete" in err


@pytest.mark.parametrize(
    "case",
    ["bad storage URL", "unreachable sqlite", "out is a file", "trials 0", "folds -1", "device"],
)
def test_search_error_paths_are_clean(case, tiny_dataset, tmp_path, cli):
    out = tmp_path / "search"
    args = ["search", tiny_dataset, "--trials", "1", "--max-epochs", "1", "--out", out]
    if case == "bad storage URL":
        args += ["--storage", "nosuchdb://x/y"]
    elif case == "unreachable sqlite":
        args += ["--storage", f"sqlite:///{tmp_path}/no/such/dir/s.db"]
    elif case == "out is a file":
        out.write_text("keep")
    elif case == "trials 0":
        args[3] = "0"
    elif case == "folds -1":
        args += ["--folds", "-1"]
    else:
        args += ["--device", "cuda:7"]
    code, _, err = cli(*args)
    assert code == 2 and "empathic: error:" in err, err
    if case in ("bad storage URL", "unreachable sqlite"):
        assert "cannot open the study storage" in err
    if case == "out is a file":
        assert out.read_text() == "keep"


# --- runs, ensembles and temperature -------------------------------------------------------------


def test_runs_share_one_split_and_run_0_is_the_single_run(data):
    features = FeatureConfig()
    episodes = episodes_by_participant(data)
    holdout = holdout_split(episodes, 0)
    mapping = mapping_for(features, data)
    config = TrainConfig(max_epochs=2, epoch_windows=300, seed=5, device="cpu")
    single, result, split = train_final(data, features, mapping, config, holdout)
    out = train_runs(data, features, mapping, config, holdout, runs=2)
    assert out.split == split  # the same early-stopping halves: drawn from the seed, not a run
    assert out.runs["seeds"] == run_seeds(5, 2) and run_seeds(5, 2)[0] == 5
    assert len(set(run_seeds(0, 4)) | set(run_seeds(1, 4))) == 8  # neighbours share no run
    a, b = single.network.state_dict(), out.results[0].network.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)  # run 0 is the run of before, exactly
    c = out.results[1].network.state_dict()
    assert not all(torch.equal(a[k], c[k]) for k in a)
    assert out.model.network is out.results[0].network and len(out.model.members) == 1
    per_run = out.runs["per_run"]
    assert [r["best_epoch"] for r in per_run] == [r.best_epoch for r in out.results]
    ces = [r["best_test_ce"] for r in per_run]
    assert out.runs["best_test_ce_mean"] == pytest.approx(np.mean(ces))
    assert out.runs["best_test_ce_sd"] == pytest.approx(np.std(ces, ddof=1))
    assert ces[0] == min(h["test_ce"] for h in result.history)
    with pytest.raises(ValueError, match="at least 2 runs"):
        train_runs(data, features, mapping, config, holdout, runs=1, ensemble=True)


def test_the_temperature_is_fitted_on_what_the_belief_sees(data):
    # events pool their windows' log-probabilities; the temperature fitted on the pooled
    # early-stopping events must be the one that makes predict's pooled events calibrated
    features = FeatureConfig()
    episodes = episodes_by_participant(data)
    holdout = holdout_split(episodes, 0)
    config = TrainConfig(max_epochs=2, epoch_windows=300, device="cpu")
    out = train_runs(
        data, features, mapping_for(features, data), config, holdout, runs=2, ensemble=True,
        calibrate_temperature=True,
    )  # fmt: skip
    model, cal = out.model, out.calibration
    assert len(model.members) == 2 and model.temperature == cal["temperature"] != 1.0
    _, test_parts = final_split(episodes, holdout, config.seed)
    scaled, labels, windows = event_log_probs(model, test_parts, data, features)
    assert windows == out.split["windows"]["test"] and cal["events"] == len(labels)
    model.temperature = 1.0
    plain, _, _ = event_log_probs(model, test_parts, data, features)
    assert fit_temperature(plain, labels) == pytest.approx(cal["temperature"])
    np.testing.assert_allclose(
        np.exp(scaled), apply_temperature(plain, cal["temperature"]), atol=1e-6
    )
    assert cal["nll_after"] <= cal["nll_before"]
    assert cal["nll_after"] == pytest.approx(
        negative_log_likelihood(np.exp(scaled), labels), rel=1e-5
    )
    # the holdout is never read: no holdout episode is among the parts calibration saw
    assert all(p.key[1] != holdout[p.key[0]] for p in test_parts)


def test_train_runs_an_ensemble_calibrates_it_and_evaluate_uses_it(tiny_dataset, tmp_path, cli):
    out = tmp_path / "ens.pt"
    args = ["--max-epochs", "2", "--epoch-windows", "400"]
    code, text, _ = cli(
        "train", tiny_dataset, "--out", out, "--runs", "2", "--ensemble", "--calibrate", *args
    )
    assert code == 0, text
    assert "2 runs (saved: all runs" in text and "run 1 (seed " in text and "mean +- sd" in text
    assert "temperature " in text and "early-stopping events" in text
    model = load_model(out)
    meta = model.metadata
    assert len(model.members) == 2 and model.temperature == meta["calibration"]["temperature"]
    assert meta["runs"]["n"] == 2 and meta["runs"]["ensemble"] is True
    assert len(meta["runs"]["per_run"]) == 2 and "ensemble_test_ce" in meta["runs"]
    assert {"fitted_on", "nll_before", "nll_after", "ece_before", "ece_after"} <= set(
        meta["calibration"]
    )
    summary = json.loads((tmp_path / "ens.pt.summary.json").read_text())
    assert summary["members"] == 2 and summary["temperature"] == model.temperature
    assert summary["metadata"]["runs"]["per_run"] == meta["runs"]["per_run"]
    code, text, _ = cli("model", "info", out)
    assert code == 0 and "ensemble: 2 networks" in text
    assert f"temperature: {model.temperature:g} (fitted on the early-stopping split" in text
    code, text, _ = cli("evaluate", out, tiny_dataset, "--out", tmp_path / "eval")
    assert code == 0 and (tmp_path / "eval" / "report.json").is_file()


RUNS_CASES = {
    # name: (extra arguments, what the message says)
    "runs 0": (["--runs", "0"], "--runs: 0 is out of range"),
    "runs -1": (["--runs", "-1"], "--runs: -1 is out of range"),
    "runs x": (["--runs", "x"], "--runs: 'x' is not an integer"),
    "runs 1.5": (["--runs", "1.5"], "'1.5' is not an integer"),
    "runs 10**6": (["--runs", "1000000"], "out of range"),
    "ensemble of one run": (["--ensemble"], "--ensemble: needs --runs 2 or more"),
    "ensemble with runs 1": (["--ensemble", "--runs", "1"], "needs --runs 2 or more"),
    "ensemble too large": (
        ["--ensemble", "--runs", "9", "--hidden", "1000,1000"],
        "at most 10,000,000 are allowed",
    ),
}


@pytest.mark.parametrize("case", sorted(RUNS_CASES))
def test_train_refuses_bad_runs_and_ensembles_and_writes_nothing(case, tiny_dataset, tmp_path, cli):
    extra, message = RUNS_CASES[case]
    out = tmp_path / "m.pt"
    code, _, err = cli("train", tiny_dataset, "--out", out, "--max-epochs", "1", *extra)
    assert code == 2 and "empathic: error:" in err and message in err, err
    assert list(tmp_path.iterdir()) == []


def test_runs_without_ensemble_keep_run_0_and_calibrate_alone_works(tiny_dataset, tmp_path, cli):
    args = ["--max-epochs", "2", "--epoch-windows", "300", "--split-seed", "0"]
    assert cli("train", tiny_dataset, "--out", tmp_path / "one.pt", *args)[0] == 0
    code, text, _ = cli("train", tiny_dataset, "--out", tmp_path / "two.pt", "--runs", "2", *args)
    assert code == 0 and "saved: run 0" in text
    one, two = load_model(tmp_path / "one.pt"), load_model(tmp_path / "two.pt")
    assert len(two.members) == 1 and two.temperature == 1.0 and "calibration" not in two.metadata
    a, b = one.network.state_dict(), two.network.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    code, text, _ = cli("train", tiny_dataset, "--out", tmp_path / "cal.pt", "--calibrate", *args)
    assert code == 0 and "temperature " in text
    cal = load_model(tmp_path / "cal.pt")
    assert len(cal.members) == 1 and cal.temperature == cal.metadata["calibration"]["temperature"]
    assert "ensemble" not in cal.metadata["calibration"]["fitted_on"]
    b = cal.network.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)  # calibration changes no weight
