"""Offline evaluation: who is scored, what the p-value can say, the plots, the commands."""

from __future__ import annotations

import copy
import json
import math
import shutil

import numpy as np
import pytest

from app.bridges.evaluation import (
    RANDOM_RANKING_TAU,
    BaselineSplitError,
    EvaluationError,
    calibration_report,
    evaluate_holdout,
    event_predictions,
    holdout_predictions,
    ideal_observer_predictions,
    inference_threads,
    logistic_parts,
    pooled_events,
    probability_metrics,
    rescaled,
    summarise,
    verdict,
)
from app.plots import loss_profile_figure, mean_curve, reliability_figure, tau_vs_events_figure
from reaction.dataset import Dataset
from reaction.features import Features
from reaction.mapping import load_model
from reaction.training import EpisodeData, load_episodes


@pytest.fixture(scope="module")
def model():
    with inference_threads():
        yield load_model()


@pytest.fixture(scope="module")
def loaded(tiny_dataset, model):
    data = load_episodes(Dataset.open(tiny_dataset), model.features)
    holdout = {pid: name for pid, name in sorted(data)[::-1]}  # one episode each
    return data, holdout


@pytest.fixture(scope="module")
def full_report(model, loaded):
    data, holdout = loaded
    return evaluate_holdout(model, data, holdout)


def face_lost_everywhere(episode: EpisodeData) -> EpisodeData:
    f = episode.features
    lost = Features(f.timestamp, f.fau, f.head, np.zeros_like(f.face), f.config)
    return EpisodeData(episode.key, lost, episode.timeline, episode.annotations)


def test_a_participant_without_usable_events_is_reported_and_left_out(model, loaded, full_report):
    data, holdout = loaded
    full = full_report
    assert full["excluded"] == {} and full["model"]["n"] == 4
    gone = sorted(holdout)[1]
    data = dict(data)
    data[(gone, holdout[gone])] = face_lost_everywhere(data[(gone, holdout[gone])])
    report = evaluate_holdout(model, data, holdout)
    assert list(report["excluded"]) == [gone]
    assert "no usable event" in report["excluded"][gone] and "face lost" in report["excluded"][gone]
    row = report["participants"][gone]
    assert row["events"] == 0 and row["tau"] is None and row["skipped"] > 20
    # the summaries are over the others only, not a tau of 0 for the one left out
    others = [full["participants"][p]["tau"] for p in sorted(holdout) if p != gone]
    assert report["model"]["n"] == 3
    assert report["model"]["mean_tau"] == pytest.approx(np.mean(others))
    assert report["random_baseline"]["n"] == 3 and len(report["curves"]) == 3
    # the others' random baseline does not move because one was left out
    for p in holdout:
        if p != gone:
            assert report["participants"][p]["random_tau"] == full["participants"][p]["random_tau"]


def test_no_participant_left_is_an_error(model, loaded):
    data, holdout = loaded
    data = {k: face_lost_everywhere(v) for k, v in data.items()}
    with pytest.raises(EvaluationError, match="none of the 4 participants"):
        evaluate_holdout(model, data, holdout)


def test_the_tau_curve_covers_every_event(model, loaded, full_report):
    data, holdout = loaded
    for pid, row in full_report["participants"].items():
        pred = event_predictions(model, data[(pid, holdout[pid])])
        assert len(row["tau_curve"]) == row["events"] == len(pred.objects)
        for n, tau in row["tau_after"].items():
            assert row["tau_curve"][int(n) - 1] == tau
        assert row["tau_curve"][-1] == row["tau"]


@pytest.mark.parametrize(
    ("taus", "floor", "note"),
    [
        ([1.0] * 4, 0.0625, "with 4 participants p cannot be below 0.0625"),
        ([1.0, 1 / 3, 0.0], 0.25, "with 2 participants whose tau is not 0 p cannot be below 0.25"),
        ([1.0] * 12, 0.5**12, None),
    ],
)
def test_few_participants_say_the_smallest_attainable_p(taus, floor, note):
    s = summarise(taus)
    assert s["smallest_p"] == pytest.approx(floor)
    assert s["wilcoxon_p"] >= s["smallest_p"] - 1e-12
    text = verdict(s)
    if note:
        assert note in text and "not shown above 0" in text
    else:
        assert "cannot be below" not in text and "above 0 (p < 0.01)" in text


def test_mean_curve_counts_each_participant_up_to_their_last_event():
    ns, mean, counts = mean_curve([[1.0, 0.5, 1 / 3], [0.0]])
    assert ns.tolist() == [0, 1, 2, 3]
    np.testing.assert_allclose(mean, [0.0, 0.5, 0.5, 1 / 3])
    assert counts.tolist() == [2, 2, 1, 1]


def test_plots_show_every_event_the_baseline_and_the_chance_line():
    import matplotlib.pyplot as plt

    fig = tau_vs_events_figure({"mapping": [[0.3] * 40, [1.0] * 25]}, random_tau=0.0)
    ax = fig.axes[0]
    mapping_line, random_line = ax.lines[:2]
    assert list(mapping_line.get_xdata()) == list(range(41))  # every event, not checkpoints
    assert set(random_line.get_ydata()) == {0.0}
    assert "random ranking" in ax.get_legend().get_texts()[1].get_text()
    plt.close(fig)

    history = [{"epoch": e, "train_loss": 2.0, "test_ce": 1.0} for e in range(1, 6)]
    fig = loss_profile_figure(history, best_epoch=3)
    ax = fig.axes[0]
    assert any(set(line.get_ydata()) == {math.log(3)} for line in ax.lines)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("early-stopping cross-entropy" in t for t in labels)
    assert not any("test" in t for t in labels)  # never readable as the holdout
    plt.close(fig)


# --- the commands ----------------------------------------------------------------------------


def test_evaluate_default_writes_a_report_and_refuses_to_overwrite_it(cli, tiny_dataset, tmp_path):
    out = tmp_path / "ev"
    code, stdout, err = cli("evaluate", "default", tiny_dataset, "--out", out)
    assert code == 0, err
    report = json.loads((out / "report.json").read_text())
    assert report["excluded"] == {} and report["summary"]["n"] == 4
    assert "p cannot be below 0.0625" in report["verdict"] or report["summary"]["n_nonzero"] < 4
    assert "cannot be below" in stdout
    assert all(len(r["tau_curve"]) == r["events"] for r in report["participants"].values())
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == [
        "loss_profile.png",
        "reliability.png",
        "tau_per_participant.png",
        "tau_vs_events.png",
    ]
    assert "baselines" not in report and "calibration" in report
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    code, _, err = cli("evaluate", "default", tiny_dataset, "--out", out)
    assert code == 2 and "use --force" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    code, _, err = cli("evaluate", "default", tiny_dataset, "--out", tiny_dataset / "ev")
    assert code == 2 and "input" in err and not (tiny_dataset / "ev").exists()


def test_evaluate_priors_default(cli, tiny_dataset, tmp_path):
    out = tmp_path / "pri"
    args = ("evaluate-priors", "default", tiny_dataset, "--out", out, "--repetitions", "3")
    code, stdout, err = cli(*args)
    assert code == 0, err and "prior recovery" in stdout
    result = json.loads((out / "priors.json").read_text())
    assert result["repetitions"] == 3 and (out / "prior_recovery.png").is_file()
    code, _, err = cli(*args)
    assert code == 2 and "use --force" in err


@pytest.mark.parametrize(
    "options",
    [
        ("evaluate-priors", "--repetitions", "0"),
        ("evaluate-priors", "--lambda", "inf"),
        ("evaluate-priors", "--lambda", "nan"),
        ("evaluate-priors", "--seed", "-1"),
        ("evaluate", "--seed", "-1"),
        ("evaluate", "--seed", "x"),
    ],
)
def test_evaluation_options_are_range_checked(cli, tiny_dataset, tmp_path, options):
    command, *rest = options
    try:
        code, _, err = cli(command, "default", tiny_dataset, "--out", tmp_path / "o", *rest)
    except SystemExit as e:  # argparse's usage error, where the fixture lets it through
        code, err = e.code, rest[0]
    assert code == 2 and rest[0] in err
    assert not (tmp_path / "o").exists()


def test_evaluate_refuses_bad_models_and_unusable_datasets(cli, tiny_dataset, tmp_path):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"PK\x03\x04 not a zip at all")
    for model in (garbage, tmp_path / "missing.pt", tmp_path):
        code, _, err = cli("evaluate", model, tiny_dataset, "--out", tmp_path / "o")
        assert code == 2 and err.startswith("empathic: error: "), err
    # every event long after its camera stopped: no participant has a usable event
    late = tmp_path / "late"
    shutil.copytree(tiny_dataset, late)
    for timeline in late.glob("*/*/timeline.json"):
        data = json.loads(timeline.read_text())
        data["clock_offset"] = 1e4
        timeline.write_text(json.dumps(data))
    code, _, err = cli("evaluate", "default", late, "--out", tmp_path / "o2")
    assert code == 2 and "none of the 4 participants" in err and f"{late}:" in err
    assert not (tmp_path / "o2" / "report.json").exists()


# --- calibration and baselines -------------------------------------------------------------

RANDOM_TAU_SD = math.sqrt(np.mean([1.0, 1 / 9, 1 / 9, 1 / 9, 1 / 9, 1.0]))
"""The sd of one random ranking's tau (the six taus are 1, 1/3, 1/3, -1/3, -1/3, -1)."""


@pytest.fixture(scope="module")
def preds(model, loaded):
    data, holdout = loaded
    return holdout_predictions(model, data, holdout)


def test_a_temperature_is_reported_with_the_raw_probabilities_it_scaled(model, loaded, preds):
    data, holdout = loaded
    hot = copy.deepcopy(model)
    hot.temperature = 2.0
    scaled = holdout_predictions(hot, data, holdout)
    pids = sorted(holdout)
    for pid in pids:  # softer, the same ranking of the classes
        assert scaled[pid].events == preds[pid].events
        assert (scaled[pid].probs.max(1) < preds[pid].probs.max(1)).all()
        # the raw probabilities recovered from the scaled ones are the model's at T = 1
        np.testing.assert_allclose(rescaled(scaled, 0.5)[pid].probs, preds[pid].probs, atol=1e-9)
    report = calibration_report(scaled, pids, temperature=2.0)
    raw = probability_metrics(*pooled_events(preds, pids))
    assert report["raw"]["ece"] == pytest.approx(raw["ece"])
    assert report["raw"]["cross_entropy"] == pytest.approx(raw["cross_entropy"])
    assert report["predicted"]["cross_entropy"] != pytest.approx(raw["cross_entropy"])
    for version in ("raw", "predicted"):
        after = report[version]["belief_after"]
        assert list(after) == ["5", "10", "25"]
        assert all(v["participants"] == 4 and v["mean_kl"] >= 0 for v in after.values())
    # a softer likelihood moves the belief less: it stays nearer the uniform start
    assert report["predicted"]["belief_after"]["5"] != report["raw"]["belief_after"]["5"]
    assert "raw" not in calibration_report(preds, pids)

    import matplotlib.pyplot as plt

    fig = reliability_figure(report)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert any(t.startswith("raw (T = 1)") for t in labels)
    assert any(t.startswith("scaled (T = 2)") for t in labels)
    plt.close(fig)


def test_the_ideal_observer_reads_the_mappings_events_or_says_why_not(tiny_dataset, loaded, preds):
    data, holdout = loaded
    dataset = Dataset.open(tiny_dataset)
    ideal, note = ideal_observer_predictions(dataset, data, holdout, preds)
    assert ideal is not None, note
    for pid, pred in preds.items():
        assert ideal[pid].events == pred.events and ideal[pid].objects == pred.objects
        assert np.allclose(ideal[pid].probs.sum(1), 1.0)
    probs, labels = pooled_events(ideal, sorted(ideal))
    assert probability_metrics(probs, labels)["balanced_accuracy"] > 0.5  # the ceiling
    # parameters that cannot be redrawn from the seed: not the recorded reactions
    dataset.participant("P02").meta["reaction_params"]["expressiveness"] += 0.01
    ideal, note = ideal_observer_predictions(dataset, data, holdout, preds)
    assert ideal is None and "P02" in note and "cannot be redrawn" in note
    dataset.info["simulated"] = False
    ideal, note = ideal_observer_predictions(dataset, data, holdout, preds)
    assert ideal is None and "not a simulated dataset" in note


def test_the_logistic_trains_on_the_models_parts_or_the_split_rule(model, loaded):
    data, holdout = loaded
    meta = copy.deepcopy(model.metadata)
    meta["split"]["holdout"] = {p: e for p, e in holdout.items()}
    ours = {p for p, _ in data}
    recorded = [q for q in meta["split"]["train"] if q[0] in ours]
    recorded = [q for q in recorded if holdout[q[0]] != q[1]]
    meta["split"]["train"] = recorded
    meta["split"]["test"] = [q for q in meta["split"]["test"] if q[0] in ours and q in recorded]
    train, select, source = logistic_parts(meta, data, holdout)
    assert [[*q.key, q.half] for q in train] == recorded and "model's" in source
    # a model that records no parts: the split rule 'empathic train' applies to this holdout
    train, select, source = logistic_parts({}, data, holdout)
    assert "'empathic train' draws" in source and train and select
    assert all(q.key[1] != holdout[q.key[0]] for q in train + select)
    # a recorded part that is scored here is refused
    meta["split"]["train"] = [[p, e, None] for p, e in holdout.items()]
    with pytest.raises(BaselineSplitError, match="an episode scored here"):
        logistic_parts(meta, data, holdout)


def test_evaluate_baselines_scores_every_baseline_on_the_same_events(
    cli, model, tiny_dataset, tmp_path
):
    out = tmp_path / "ev"
    code, stdout, err = cli("evaluate", "default", tiny_dataset, "--out", out, "--baselines")
    assert code == 0, err
    report = json.loads((out / "report.json").read_text())
    b = report["baselines"]
    assert set(b) == {"mapping", "logistic", "random", "ideal observer", "mapping_vs_logistic"}
    events = b["mapping"]["events"]
    for name in ("mapping", "logistic", "ideal observer"):
        assert b[name]["n"] == 4 and b[name]["events"] == events
        assert 0 <= b[name]["ece"] <= 1 and b[name]["cross_entropy"] > 0
        assert set(b[name]["taus"]) == set(report["participants"])
    assert b["mapping"]["mean_tau"] == report["summary"]["mean_tau"]
    assert b["ideal observer"]["balanced_accuracy"] > b["random"]["balanced_accuracy"]
    diff = [b["mapping"]["taus"][p] - b["logistic"]["taus"][p] for p in b["mapping"]["taus"]]
    assert b["mapping_vs_logistic"]["mean_difference"] == pytest.approx(np.mean(diff))
    # the random baseline: 1000 draws per participant; 5 sd of their mean
    draws = report["random_draws"]
    assert draws == 1000
    for pid, tau in b["random"]["taus"].items():
        assert abs(tau - RANDOM_RANKING_TAU) < 5 * RANDOM_TAU_SD / math.sqrt(draws), pid
    assert abs(b["random"]["mean_tau"] - RANDOM_RANKING_TAU) < 5 * RANDOM_TAU_SD / math.sqrt(
        4 * draws
    )
    # the logistic saw exactly the model's recorded parts of these participants, no holdout
    training = b["logistic"]["training"]
    split = model.metadata["split"]
    assert training["train"] == [q for q in split["train"] if q[0] in report["participants"]]
    assert training["select"] == [q for q in split["test"] if q[0] in report["participants"]]
    assert training["same_data_as_mapping"] is False
    for pid, episode, _ in training["train"] + training["select"]:
        assert episode != report["participants"][pid]["episode"]
    assert b["logistic"]["model"]["chosen_c"] in b["logistic"]["model"]["config"]["c_grid"]
    assert (out / "reliability.png").is_file()
    assert "ideal observer" in stdout and "mapping - logistic" in stdout


def _model_with_split(tmp_path, change) -> str:
    m = load_model()
    meta = copy.deepcopy(m.metadata)
    change(meta["split"], m.metadata["split_file"]["holdout"])
    m.metadata = meta
    path = tmp_path / "changed.pt"
    m.save(path)
    return path


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("missing episode", "which the dataset lacks"),
        ("holdout episode", "an episode scored here"),
        ("garbage split", "is not a list of parts"),
        ("output exists", "use --force"),
        ("output is input", "input"),
    ],
)
def test_evaluate_baselines_refuses_bad_inputs(cli, tiny_dataset, tmp_path, case, message):
    model, out = "default", tmp_path / "out"
    if case == "missing episode":
        model = _model_with_split(tmp_path, lambda s, h: s["train"].append(["P01", "ep9", None]))
    elif case == "holdout episode":
        model = _model_with_split(tmp_path, lambda s, h: s["train"].append(["P02", h["P02"], None]))
    elif case == "garbage split":
        model = _model_with_split(tmp_path, lambda s, h: s.update(train="garbage"))
    elif case == "output exists":
        out.mkdir()
        (out / "report.json").write_text("{}")
    elif case == "output is input":
        out = tiny_dataset / "ev"
    before = sorted(p.name for p in out.iterdir()) if out.exists() else None
    code, _, err = cli("evaluate", model, tiny_dataset, "--out", out, "--baselines")
    line = err.rstrip().split("\n")[-1].split("\r")[-1]  # after the progress bar, if any
    assert code == 2 and line.startswith("empathic: error: ") and message in line, err
    if model != "default":
        assert line.startswith(f"empathic: error: {model}: ")
    assert (sorted(p.name for p in out.iterdir()) if out.exists() else None) == before
