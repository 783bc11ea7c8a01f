"""Model files that torch reads but whose content is wrong, given to every command that reads a
model: each is refused with exit 2 naming the file (never an internal error), and nothing is
written. Each comes twice: in torch's zip format and in its legacy one (torch < 1.6). Then
pickles that would run code or allocate by a declared size, in both formats: refused, nothing
run. Also the inputs beside them: a FIFO as the model, out-of-range --lambda and
--repetitions, and a participant file whose simulation seed numpy cannot take."""

from __future__ import annotations

import collections
import copy
import json
import os
import pickle
import shutil
import sys

import numpy as np
import pytest
import torch

from app.cli import main
from belief.posterior import kl_divergence, soft_truth
from reaction.mapping import MappingModel, ModelFileError, PredictionError


@pytest.fixture(scope="module")
def trained(tiny_dataset, tmp_path_factory):
    """A model trained for one epoch on the tiny dataset, and its payload as torch reads it."""
    path = tmp_path_factory.mktemp("trained") / "m.pt"
    code = main(["train", str(tiny_dataset), "--max-epochs", "1", "--out", str(path)])
    assert code == 0
    return path, torch.load(path, weights_only=True)


def _meta(key, value):
    def edit(p):
        p["metadata"][key] = value

    return edit


def _set(section, key, value):
    def edit(p):
        p[section][key] = value

    return edit


def _temperature(p):
    p["temperature"] = 1e-308


def _int_weights(p):
    p["state_dict"]["out.weight"] = p["state_dict"]["out.weight"].to(torch.int32)


# how each format is written: torch >= 1.6 writes zip files, torch < 1.6 the legacy format
SAVE = {
    "zip": torch.save,
    "legacy": lambda obj, path: torch.save(obj, path, _use_new_zipfile_serialization=False),
}

# name -> (edit of the payload, a word the error names)
HOSTILE = {
    "history a string": (_meta("history", "abc"), "history"),
    "history of ints": (_meta("history", [1, 2, 3]), "history"),
    "history a dict": (_meta("history", {"epoch": 1}), "history"),
    "history of strings": (
        _meta("history", [{"epoch": "one", "train_loss": "x", "test_ce": "y"}]),
        "history",
    ),
    "best epoch a string": (_meta("best_epoch", "three"), "best_epoch"),
    "train config a string": (_meta("train_config", "abc"), "train_config"),
    "params a string": (_meta("params", "abc"), "params"),
    "split a string": (_meta("split", "abc"), "split"),
    "split parts garbage": (_meta("split", {"train": "x", "test": 5, "holdout": {}}), "split"),
    "split holdout a list": (_meta("split", {"holdout": [1, 2]}), "holdout"),
    "split seed negative": (_meta("split_seed", -5), "split_seed"),
    "head scale 1e308": (_set("feature_config", "head_scale", 1e308), "head_scale"),
    "leaky slope 1e30": (_set("mapping_config", "leaky_slope", 1e30), "leaky_slope"),
    "temperature 1e-308": (_temperature, "temperature"),
    "integer weights": (_int_weights, "out.weight"),
}


def _commands(model, dataset, out):
    frames = dataset / "P01" / "episode_1" / "frames.csv"
    commands = {
        "model info": ("model", "info", model),
        "evaluate": ("evaluate", model, dataset, "--out", out),
        "evaluate --baselines": ("evaluate", model, dataset, "--out", out, "--baselines"),
        "evaluate-priors": ("evaluate-priors", model, dataset, "--out", out, "--repetitions", 2),
        "features --config": ("features", frames, "--config", model, "--out", out / "f.csv"),
    }
    return commands


def _run(capsys, *args):
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and "internal error" not in captured.err
    return code, captured.out, captured.err


def _last_line(err: str) -> str:
    return err.rstrip().split("\n")[-1].split("\r")[-1]  # after a progress bar, if any


@pytest.mark.parametrize("fmt", sorted(SAVE))
@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_a_hostile_model_is_refused_by_every_command_naming_it(
    case, fmt, trained, tiny_dataset, tmp_path, capsys
):
    edit, word = HOSTILE[case]
    payload = copy.deepcopy(trained[1])
    edit(payload)
    bad = tmp_path / "bad.pt"
    SAVE[fmt](payload, bad)
    out = tmp_path / "out"
    for name, args in _commands(bad, tiny_dataset, out).items():
        code, _, err = _run(capsys, *args)
        line = _last_line(err)
        assert code == 2 and line.startswith(f"empathic: error: {bad}: "), (name, err)
        assert word in line, (name, line)
        assert not out.exists(), (name, sorted(os.listdir(out)))


class _Call:
    """Pickled as the call ``func(*args)``: what an unpickler would run."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _victims(tmp_path):
    """What a pickle that ran would change: a file it writes, a folder it removes."""
    folder = tmp_path / "victim"
    folder.mkdir(exist_ok=True)
    return tmp_path / "ran", folder


# name -> (the pickled object, given what it would harm; words the error holds). Each is
# written by torch.save itself, in both formats.
HOSTILE_PICKLES = {
    "os.system": (lambda ran, _: _Call(os.system, f"touch {ran}"), "names posix.system"),
    "eval": (lambda ran, _: _Call(eval, f"open({str(ran)!r}, 'w')"), "names eval"),
    "exec in a state dict": (
        lambda ran, _: {"out.weight": _Call(exec, f"open({str(ran)!r}, 'w')")},
        "names exec",
    ),
    "shutil.rmtree, off the allow-list": (
        lambda _, folder: _Call(shutil.rmtree, str(folder)),
        "names shutil.rmtree",
    ),
    "sys.exit, a blocked module": (lambda *_: _Call(sys.exit, 3), "names sys.exit"),
    "a class off the allow-list": (
        lambda *_: {"state_dict": collections.deque([1])},
        "names collections.deque",
    ),
    # on the allow-list, but allocating what the pickle declares (zeroed: memory really used)
    "bytearray of 1 PiB": (lambda *_: _Call(bytearray, 2**50), "memory by size"),
    "a tensor constructor of 4 PiB": (
        lambda *_: {"w": _Call(torch.FloatTensor, 2**25, 2**25)},
        "memory by size",
    ),
    "bytearray through _rebuild_from_type_v2": (
        lambda *_: _Call(
            torch._tensor._rebuild_from_type_v2, bytearray, torch.Tensor, (2**50,), {}
        ),
        "memory by size",
    ),
}


@pytest.mark.parametrize("fmt", sorted(SAVE))
@pytest.mark.parametrize("case", sorted(HOSTILE_PICKLES))
def test_a_pickle_that_would_run_code_or_allocate_is_refused_and_nothing_runs(
    case, fmt, tiny_dataset, tmp_path, capsys
):
    make, words = HOSTILE_PICKLES[case]
    ran, folder = _victims(tmp_path)
    bad = tmp_path / "bad.pt"
    SAVE[fmt](make(ran, folder), bad)
    out = tmp_path / "out"
    commands = _commands(bad, tiny_dataset, out)
    commands["model import-original"] = ("model", "import-original", bad, out / "m.pt")
    for name, args in commands.items():
        code, _, err = _run(capsys, *args)
        line = _last_line(err)
        assert code == 2 and line.startswith(f"empathic: error: {bad}: "), (name, err)
        assert words in line, (name, line)
        assert not out.exists(), name
    assert not ran.exists() and folder.is_dir(), "the pickle ran"


@pytest.mark.parametrize("fmt", sorted(SAVE))
def test_torch_itself_refuses_code_in_either_format_with_weights_only(fmt, tmp_path):
    # what read_torch_file relies on: torch's weights-only unpickler reads the legacy format
    # (torch < 1.6) as well as the zip one, and refuses a global off its allow-list unrun
    ran, _ = _victims(tmp_path)
    bad = tmp_path / "bad.pt"
    SAVE[fmt](_Call(os.system, f"touch {ran}"), bad)
    with pytest.raises(pickle.UnpicklingError, match=r"posix\.system"):
        torch.load(bad, weights_only=True)
    assert not ran.exists()


def test_a_history_without_losses_is_refused_by_evaluate_before_any_output(
    trained, tiny_dataset, tmp_path, capsys
):
    payload = copy.deepcopy(trained[1])
    payload["metadata"]["history"] = [{"epoch": 1}]
    bad = tmp_path / "bad.pt"
    torch.save(payload, bad)
    out = tmp_path / "out"
    code, _, err = _run(capsys, "evaluate", bad, tiny_dataset, "--out", out)
    line = _last_line(err)
    assert code == 2 and line.startswith(f"empathic: error: {bad}: "), err
    assert "train_loss" in line and "loss profile" in line
    assert not out.exists()
    # the model itself is usable: model info reads it
    assert _run(capsys, "model", "info", bad)[0] == 0


def test_a_model_predicting_nan_is_an_error_naming_its_file(trained):
    payload = copy.deepcopy(trained[1])
    # finite weights that overflow float32 on the way through the network
    payload["state_dict"]["out.weight"].fill_(3e38)
    payload["state_dict"]["out.bias"].fill_(-3e38)
    path = trained[0].parent / "overflowing.pt"
    torch.save(payload, path)
    model = MappingModel.load(path)
    rng = np.random.default_rng(0)
    w = model.features.window
    fau, head = rng.random((4, w, 35)), rng.normal(size=(4, w, 54))
    with pytest.raises(PredictionError) as e:
        model.predict(fau, head, model.features)
    assert str(e.value).startswith(f"{path}: ") and isinstance(e.value, ModelFileError)


@pytest.mark.timeout(30)
def test_a_fifo_as_the_model_is_refused_without_opening_it(tmp_path, tiny_dataset, capsys):
    fifo = tmp_path / "m.pt"
    os.mkfifo(fifo)
    out = tmp_path / "out"
    for name, args in _commands(fifo, tiny_dataset, out).items():
        code, _, err = _run(capsys, *args)
        line = _last_line(err)
        assert code == 2 and line.startswith(f"empathic: error: {fifo}: "), (name, err)
        assert "not a regular file" in line
        assert not out.exists()


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("--lambda", "1000"),
        ("--lambda", "1e308"),
        ("--lambda", "-1e308"),
        ("--lambda", "-1"),
        ("--repetitions", "1000000000"),
    ],
)
def test_evaluate_priors_refuses_out_of_range_options(
    option, value, trained, tiny_dataset, tmp_path, capsys
):
    out = tmp_path / "out"
    args = ["evaluate-priors", trained[0], tiny_dataset, "--out", out, f"{option}={value}"]
    try:
        code = main([str(a) for a in args])
    except SystemExit as e:  # argparse's usage error
        code = e.code
    err = capsys.readouterr().err
    assert code == 2 and option in err and "out of range" in err, err
    assert not out.exists()


@pytest.mark.parametrize("lam", [1000.0, 1e308, -1e308])
def test_the_kl_from_a_sharp_soft_truth_is_finite(lam):
    # the soft truth's other rankings underflow to exactly 0: 0 log 0 counts as 0, not NaN
    truth = soft_truth(lam)
    assert np.count_nonzero(truth == 0) >= 3
    uniform = np.log(np.full((2, 6), 1 / 6))
    np.testing.assert_allclose(kl_divergence(truth, uniform), np.log(6))


def test_a_negative_simulation_seed_is_flagged_and_the_ideal_observer_leaves_it_out(
    trained, tiny_dataset, tmp_path, capsys
):
    data = tmp_path / "data"
    shutil.copytree(tiny_dataset, data)
    meta_path = data / "P01" / "participant.json"
    meta = json.loads(meta_path.read_text())
    meta["reaction_params"]["seed"] = -1
    meta_path.write_text(json.dumps(meta))
    code, out, err = _run(capsys, "dataset", "check", data)
    assert code == 1 and "'seed' must be an integer >= 0" in out + err, out + err
    report = tmp_path / "report"
    code, out, err = _run(capsys, "evaluate", trained[0], data, "--out", report, "--baselines")
    assert code == 0, err
    skipped = json.loads((report / "report.json").read_text())["baselines"]["ideal observer"]
    assert "P01" in skipped["skipped"] and "seed" in skipped["skipped"]
