"""Inputs found by a hostile-input campaign: FIFOs and devices as input files, a model whose
recorded split has the wrong types, and ``search --storage`` paths that would bypass the output
rules. Each is a known error (exit 2, naming the file) that writes nothing."""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
from pathlib import Path

import pytest

CSV = Path(__file__).parent / "data" / "pyfeat_OpenFace_Test.csv"


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    """2 participants x 3 short episodes (step limit 50): these cases need a dataset, not data."""
    import json
    from importlib import resources

    from app.bridges.stage1 import SimulationConfig, simulate_dataset

    root = tmp_path_factory.mktemp("hostile")
    level = json.loads((resources.files("robotaxi") / "levels" / "8x8-blank.json").read_text())
    level.update(name="8x8-blank-short", step_limit=50)
    (root / "level.json").write_text(json.dumps(level))
    config = SimulationConfig(
        participants=2, episodes=3, pool=3, seed=5, level=str(root / "level.json")
    )
    simulate_dataset(root / "dataset", config)
    return root / "dataset"


def snapshot(root: Path) -> dict[str, object]:
    """Every entry under ``root``: a link's target, a file's bytes, or its kind."""
    out: dict[str, object] = {}
    for p in sorted(root.rglob("*")):
        key = str(p.relative_to(root))
        if p.is_symlink():
            out[key] = ("link", os.readlink(p))
        elif p.is_file():
            out[key] = p.read_bytes()
        else:
            out[key] = "folder" if p.is_dir() else "special"
    return out


# --- FIFOs and devices as inputs of `features` -------------------------------------------------


@pytest.mark.timeout(30)  # a regression blocks on the FIFO: fail fast instead
@pytest.mark.parametrize(
    ("args", "bad", "what"),
    [
        (["features", "{fifo}", "--out", "{tmp}/o.csv"], "{fifo}", "OpenFace CSV"),
        (["features", "{fifo}"], "{fifo}", "OpenFace CSV"),
        (["features", "/dev/null", "--out", "{tmp}/o.csv"], "/dev/null", "OpenFace CSV"),
        (["features", "{csv}", "--config", "{fifo}", "--out", "{tmp}/o.csv"], "{fifo}", "config"),
        (["features", "{csv}", "--config", "{fifo}"], "{fifo}", "feature config"),
        (["features", "{csv}", "--config", "/dev/null"], "/dev/null", "feature config"),
    ],
    ids=["IN fifo", "IN fifo, no --out", "IN device", "--config fifo", "--config fifo, no --out",
         "--config device"],
)  # fmt: skip
def test_features_refuses_a_fifo_or_device_without_blocking(cli, tmp_path, args, bad, what):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    names = {"fifo": fifo, "tmp": tmp_path, "csv": CSV}
    before = snapshot(tmp_path)
    code, _, err = cli(*[a.format(**names) for a in args])
    assert code == 2, err
    assert f"{bad.format(**names)}: the " in err and "not a regular file" in err
    assert what in err
    assert snapshot(tmp_path) == before  # no output, no sidecar, no temporary


# --- a model whose recorded split has the wrong types ------------------------------------------


def _without(key):
    return lambda m: m.pop(key, None)


def _set(path: str, value):
    def change(meta: dict) -> None:
        *parents, last = path.split(".")
        d = meta
        for k in parents:
            d = d[k]
        d[last] = value

    return change


def _old_style(change):
    """A model made before split files: only ``split.holdout`` and ``split_seed`` record it."""

    def both(meta: dict) -> None:
        meta.pop("split_file", None)
        change(meta)

    return both


BAD_SPLITS = {
    "split of wrong-typed parts": (
        _set("split", {"train": "x", "test": 5, "holdout": {}}),
        "train",
    ),
    "split not an object": (_set("split", "x"), "split"),
    "split.test an int": (_set("split.test", 5), "test"),
    "split.train row of ints": (_set("split.train", [[1, 2, None]]), "train"),
    "split.train row too short": (_set("split.train", [["P01"]]), "train"),
    "split_file an int": (_set("split_file", 5), "split_file"),
    "split_file negative seed": (_set("split_file.seed", -1), "split_file"),
    "split_file holdout a list": (_set("split_file.holdout", ["P01"]), "split_file"),
    "holdout of ints (old model)": (_old_style(_set("split.holdout", {"P01": 3})), "holdout"),
    "split_seed a string (old model)": (_old_style(_set("split_seed", "x")), "split_seed"),
    "dataset a string": (_set("dataset", "x"), "dataset"),
    "dataset.fingerprint an int": (_set("dataset.fingerprint", 5), "fingerprint"),
    "participant_fingerprints a list": (
        _set("dataset.participant_fingerprints", ["a"]),
        "participant_fingerprints",
    ),
    "participant_fingerprints of ints": (
        _set("dataset.participant_fingerprints", {"P01": 1}),
        "participant_fingerprints",
    ),
}


@pytest.fixture(scope="module")
def default_model():
    from reaction.mapping import load_model

    return load_model("default")


@pytest.mark.parametrize("case", list(BAD_SPLITS), ids=list(BAD_SPLITS))
def test_evaluate_refuses_a_model_whose_split_cannot_be_read(
    cli, tmp_path, small_dataset, default_model, case
):
    import copy

    change, field = BAD_SPLITS[case]
    model = copy.copy(default_model)
    model.metadata = copy.deepcopy(default_model.metadata)
    change(model.metadata)
    path = tmp_path / "model.pt"
    model.save(path)
    before = snapshot(tmp_path)
    code, _, err = cli("evaluate", path, small_dataset, "--out", tmp_path / "ev")
    assert code == 2, err
    # refused at load (the model file's checks) or when the split is read: either names the file
    assert f"empathic: error: {path}: " in err, err
    assert field in err
    assert snapshot(tmp_path) == before


# --- search --storage: the storage is an output ------------------------------------------------


def _optuna_study_without_settings(path: Path) -> None:
    """A storage whose study 'empathic' has a trial but no recorded settings: it opens, and the
    search refuses it after the storage was opened."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(storage=f"sqlite:///{path}", study_name="empathic")
    study.optimize(lambda t: 0.0, n_trials=1)
    study._storage.remove_session()  # close its SQLite connection (it holds the file)


def _other_program_db(path: Path) -> None:
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE notes (text TEXT)")
    con.commit()
    con.close()


def _setup_storage(tmp: Path, kind: str) -> str:
    if kind == "link to a file":
        (tmp / "empty.txt").touch()
        (tmp / "link.db").symlink_to(tmp / "empty.txt")
        return "link.db"
    if kind == "fifo":
        os.mkfifo(tmp / "fifo.db")
        return "fifo.db"
    if kind == "folder":
        (tmp / "adir").mkdir()
        return "adir"
    if kind == "not sqlite":
        (tmp / "notes.txt").write_text("hello\n")
        return "notes.txt"
    if kind == "another program's database":
        _other_program_db(tmp / "other.db")
        return "other.db"
    if kind == "study made elsewhere":
        _optuna_study_without_settings(tmp / "old.db")
        return "old.db"
    return kind  # a path, made by no setup


STORAGE_CASES = [
    # (storage, what the message says)
    ("ds/P01/s.db", "inside the input folder"),
    ("ds/dataset.json", "inside the input folder"),
    ("link to a file", "symbolic link"),
    ("fifo", "not a regular file"),
    ("folder", "is a folder"),
    ("not sqlite", "not a SQLite database"),
    ("another program's database", "another program's SQLite database"),
    ("no/such/folder/s.db", "cannot open the study storage"),
    ("out/best_params.json", "would be overwritten"),
    ("study made elsewhere", "no recorded settings"),
]


@pytest.mark.timeout(30)
@pytest.mark.parametrize(("kind", "message"), STORAGE_CASES, ids=[c[0] for c in STORAGE_CASES])
def test_search_storage_follows_the_output_rules(cli, tmp_path, small_dataset, kind, message):
    shutil.copytree(small_dataset, tmp_path / "ds")
    storage = tmp_path / _setup_storage(tmp_path, kind)
    before = snapshot(tmp_path)
    code, _, err = cli(
        "search", tmp_path / "ds", "--trials", "1", "--max-epochs", "1", "--folds", "1",
        "--device", "cpu", "--out", tmp_path / "out", "--storage", f"sqlite:///{storage}",
    )  # fmt: skip
    assert code == 2, err
    assert message in err
    assert str(storage) in err
    # nothing written: not the dataset, not the link's target, no (empty) --out folder
    assert snapshot(tmp_path) == before


def test_search_resumes_an_existing_storage_outside_its_folder(cli, tmp_path, small_dataset):
    """The path checks keep a search storage a valid resume target (here a fresh Optuna one)."""
    import optuna

    storage = f"sqlite:///{tmp_path / 'study.db'}"
    optuna.create_study(storage=storage, study_name="empathic")._storage.remove_session()
    code, out, err = cli(
        "search", small_dataset, "--trials", "1", "--max-epochs", "1", "--folds", "1",
        "--device", "cpu", "--out", tmp_path / "out", "--storage", storage,
    )  # fmt: skip
    assert code == 0, err
    assert "1 trials" in out
    assert (tmp_path / "out" / "best_params.json").is_file()


def _drop_last_annotation(ds: Path) -> Path:
    ann = ds / "P01" / "episode_1" / "annotations.csv"
    ann.write_text("".join(ann.read_text().splitlines(keepends=True)[:-1]))
    return ann


def _no_participants(ds: Path) -> Path:
    index = ds / "dataset.json"
    info = json.loads(index.read_text())
    info["participants"] = []
    index.write_text(json.dumps(info))
    return ds


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (_drop_last_annotation, "rows, but frames.csv has"),
        (_no_participants, "no episodes"),
    ],
)
def test_train_names_a_dataset_it_cannot_use(damage, message, tiny_dataset, tmp_path, cli):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset, ds)
    named = damage(ds)
    code, _, err = cli("train", ds, "--out", tmp_path / "m.pt", "--max-epochs", "1")
    assert code == 2 and "internal error" not in err, err
    assert f"empathic: error: {named}" in err and message in err, err
    assert not (tmp_path / "m.pt").exists()
