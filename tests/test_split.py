"""The holdout split as an artefact: written once, extended without moving anyone, carried by
every model, and never scored on what the model trained on."""

from __future__ import annotations

import json

import pytest

from app.bridges.stage1 import SimulationConfig, simulate_dataset
from app.offline.holdout import evaluation_holdout
from app.offline.training import load_dataset
from reaction.dataset import Dataset
from reaction.features import FeatureConfig
from reaction.mapping import load_model
from reaction.split import Split, SplitError
from reaction.training import holdout_split

THREE = ["episode_1", "episode_2", "episode_3"]


def test_adding_a_participant_never_moves_an_existing_holdout():
    # 17 participants, then one whose id sorts first: before, one generator drew for everyone
    # in id order, and 11 of the 17 holdouts moved
    old = {f"P{i:02d}": THREE for i in range(1, 18)}
    new = {"A00": THREE, **old}
    for seed in (0, 1, 7):
        before, after = holdout_split(old, seed), holdout_split(new, seed)
        assert {p: after[p] for p in old} == before
    extended, added = Split.create(old, seed=3).extend(new)
    assert (
        added == ["A00"] and {p: extended.holdout[p] for p in old} == Split.create(old, 3).holdout
    )
    # the rule depends on the seed, not only on the participant
    assert len({tuple(holdout_split(old, s).values()) for s in range(5)}) > 1


def test_an_existing_entry_is_kept_even_when_the_rule_would_choose_another():
    split = Split(0, {"P01": "episode_3"})
    extended, added = split.extend({"P01": THREE, "P02": THREE})
    assert extended.holdout["P01"] == "episode_3" and added == ["P02"]


def test_a_split_file_round_trips_and_records_no_creation_time(tmp_path):
    split = Split.create({"A": THREE, "B": THREE}, 5, "abc", {"A": "fa", "B": "fb"})
    path = tmp_path / "s.json"
    path.write_text(split.to_json())
    assert Split.load(path) == split
    assert "created" not in path.read_text()


def _five_participants(tmp_path_factory):
    """The tiny dataset's recipe with one more participant (the first four are identical),
    renamed A05 so that it sorts before the others."""
    root = tmp_path_factory.mktemp("five") / "dataset"
    simulate_dataset(root, SimulationConfig(participants=5, episodes=3, pool=3, seed=99))
    (root / "P05").rename(root / "A05")
    meta = json.loads((root / "A05" / "participant.json").read_text())
    (root / "A05" / "participant.json").write_text(json.dumps({**meta, "id": "A05"}))
    index = json.loads((root / "dataset.json").read_text())
    index["participants"] = ["A05", *[p for p in index["participants"] if p != "P05"]]
    (root / "dataset.json").write_text(json.dumps(index))
    return root


@pytest.fixture(scope="module")
def trained(tiny_dataset, tmp_path_factory):
    """A quickly trained model on the tiny dataset, with its split written by `empathic split`."""
    from app.cli import main

    folder = tmp_path_factory.mktemp("split_model")
    split_path, model_path = folder / "split.json", folder / "model.pt"
    assert main(["split", str(tiny_dataset), "--out", str(split_path), "--seed", "4"]) == 0
    args = ["train", str(tiny_dataset), "--split", str(split_path), "--out", str(model_path)]
    assert main([*args, "--max-epochs", "1", "--epoch-windows", "200"]) == 0
    return split_path, model_path


def test_train_uses_the_split_file_and_the_model_carries_it(trained, tiny_dataset):
    split_path, model_path = trained
    split = Split.load(split_path)
    meta = load_model(model_path).metadata
    assert meta["split"]["holdout"] == split.holdout and meta["split_seed"] == 4
    assert Split.from_dict(meta["split_file"]) == split
    ds = Dataset.open(tiny_dataset)
    assert split.fingerprint == ds.fingerprint()
    for pid, name, _half in meta["split"]["train"] + meta["split"]["test"]:
        assert name != split.holdout[pid]


def test_a_dataset_with_participants_the_split_lacks_is_refused_until_extended(
    trained, tmp_path_factory, tmp_path, cli
):
    split_path, _ = trained
    five = _five_participants(tmp_path_factory)
    code, _, err = cli("train", five, "--split", split_path, "--out", tmp_path / "m.pt")
    assert code == 2 and f"empathic: error: {split_path}:" in err
    assert "A05" in err and "--extend" in err and not (tmp_path / "m.pt").exists()
    extended = tmp_path / "extended.json"
    code, out, _ = cli("split", five, "--extend", split_path, "--out", extended)
    assert code == 0 and "1 new, 4 kept" in out
    old, new = Split.load(split_path), Split.load(extended)
    assert {p: new.holdout[p] for p in old.holdout} == old.holdout and "A05" in new.holdout


def test_evaluate_keeps_the_models_holdout_on_a_grown_dataset(trained, tmp_path_factory):
    # before: the dataset's fingerprint changed, the split was recomputed for five people,
    # and old participants were scored on episodes the model trained on
    _, model_path = trained
    model = load_model(model_path)
    five = _five_participants(tmp_path_factory)
    dataset, data = load_dataset(five, model.features)
    holdout, which = evaluation_holdout(model, dataset, data)
    recorded = model.metadata["split"]["holdout"]
    assert {p: holdout[p] for p in recorded} == recorded and "A05" in holdout
    trained_parts = {(p, e) for p, e, _ in model.metadata["split"]["train"]}
    assert not any((p, holdout[p]) in trained_parts for p in recorded)
    assert "1 participant(s) it does not record" in which


def test_evaluate_refuses_to_score_an_episode_the_model_trained_on(trained, tiny_dataset):
    split_path, model_path = trained
    model = load_model(model_path)
    dataset, data = load_dataset(tiny_dataset, FeatureConfig())
    own = Split.load(split_path)
    holdout, _ = evaluation_holdout(model, dataset, data, split=own)
    assert holdout == own.holdout
    # another seed's split puts some holdouts on trained episodes
    other = next(
        s
        for s in (Split.create({p: THREE for p in own.holdout}, seed) for seed in range(50))
        if s.holdout != own.holdout
    )
    with pytest.raises(
        SplitError, match=r"refusing to score .* the model trained or early-stopped"
    ):
        evaluation_holdout(model, dataset, data, split=other)


BAD_SPLITS = {
    "not json": b"{nope",
    "not utf-8": b"\xff\xfe\x00",
    "a list": b"[]",
    "another format": json.dumps({"format": "x", "seed": 0, "holdout": {}}).encode(),
    "seed is a string": json.dumps(
        {"format": "empathic-split/1", "seed": "0", "holdout": {}}
    ).encode(),
    "holdout of numbers": json.dumps(
        {"format": "empathic-split/1", "seed": 0, "holdout": {"P01": 3}}
    ).encode(),
    "a missing episode": json.dumps(
        {
            "format": "empathic-split/1",
            "seed": 0,
            "holdout": dict.fromkeys(("P01", "P02", "P03", "P04"), "episode_9"),
        }
    ).encode(),
    "deep nesting": b"[" * 100000,
}


@pytest.mark.parametrize("case", sorted(BAD_SPLITS))
def test_bad_split_files_are_clear_errors_and_nothing_is_written(case, tiny_dataset, tmp_path, cli):
    bad = tmp_path / "split.json"
    bad.write_bytes(BAD_SPLITS[case])
    model = tmp_path / "m.pt"
    code, _, err = cli("train", tiny_dataset, "--split", bad, "--out", model, "--max-epochs", "1")
    assert code == 2 and f"empathic: error: {bad}:" in err, err
    assert not model.exists()
    out = tmp_path / "new.json"
    code, _, err = cli("split", tiny_dataset, "--extend", bad, "--out", out)
    assert code == 2 and f"empathic: error: {bad}:" in err and not out.exists()


def test_split_output_follows_the_output_contract(tiny_dataset, tmp_path, cli):
    out = tmp_path / "s.json"
    out.write_text("keep")
    code, _, err = cli("split", tiny_dataset, "--out", out)
    assert code == 2 and "--force" in err and out.read_text() == "keep"
    code, _, err = cli("split", tiny_dataset, "--out", tiny_dataset / "s.json")
    assert code == 2 and not (tiny_dataset / "s.json").exists()
    assert cli("split", tiny_dataset, "--out", out, "--force")[0] == 0
    assert Split.load(out).holdout
