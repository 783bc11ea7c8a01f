"""Training, selection and evaluation end to end on a small simulated dataset."""

from __future__ import annotations

import json

import numpy as np
import pytest

from reaction.dataset import Dataset
from reaction.features import FeatureConfig
from reaction.mapping import load_model
from reaction.training import (
    TrainConfig,
    episodes_by_participant,
    final_split,
    fit,
    gather,
    holdout_split,
    load_episodes,
    mapping_for,
    participant_folds,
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
    sidecar = json.loads(model_path.with_suffix(".json").read_text())
    assert sidecar["feature_config"] == FeatureConfig().to_dict()

    report_dir = tmp_path / "eval"
    code, out, _ = cli("evaluate", model_path, tiny_dataset, "--out", report_dir)
    assert code == 0 and "holdout episodes of the model's training split" in out
    report = json.loads((report_dir / "report.json").read_text())
    assert set(report["participants"]) == {"P01", "P02", "P03", "P04"}
    for pid, row in report["participants"].items():
        assert min(abs(row["tau"] - v) for v in (1, 1 / 3, -1 / 3, -1)) < 1e-9
        assert row["episode"] == holdout[pid]
        assert row["events"] > 20 and set(row["tau_after"]) >= {"5", "10", "25"}
    assert 0 <= report["summary"]["wilcoxon_p"] <= 1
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


def test_search_stores_trials_and_its_best_parameters_train(tiny_dataset, tmp_path, cli):
    out = tmp_path / "search"
    code, text, _ = cli(
        "search",
        tiny_dataset,
        "--trials",
        "2",
        "--folds",
        "1",
        "--max-epochs",
        "1",
        "--out",
        out,
    )
    assert code == 0 and "2 trials" in text
    assert (out / "search.db").is_file()
    best = json.loads((out / "best_params.json").read_text())
    assert {"k", "l", "lr", "dropout", "lambda1", "hidden"} <= set(best)
    # a second worker on the same storage continues the same study
    code, text, _ = cli(
        "search",
        tiny_dataset,
        "--trials",
        "1",
        "--folds",
        "1",
        "--max-epochs",
        "1",
        "--out",
        out,
    )
    assert "3 trials" in text
    code, text, _ = cli(
        "train",
        tiny_dataset,
        "--params",
        out / "best_params.json",
        "--out",
        tmp_path / "m.pt",
        "--max-epochs",
        "1",
        "--epoch-windows",
        "200",
    )
    assert code == 0
    model = load_model(tmp_path / "m.pt")
    assert (model.features.k, model.features.l) == (best["k"], best["l"])
    assert list(model.config.hidden) == best["hidden"]


def test_evaluate_refuses_a_dataset_that_is_not_one(tmp_path, cli):
    code, _, err = cli("evaluate", tmp_path / "nothing.pt", tmp_path)
    assert code == 2 and "no such file" in err
