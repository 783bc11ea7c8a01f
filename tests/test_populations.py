"""Simulated populations: the packaged files, simulate-dataset --population, and how the second
population differs from the default one."""

from __future__ import annotations

import json
import re
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from app.bridges.timelines import episode_timeline
from reaction.dataset import Dataset
from reaction.features import FeatureConfig, extract
from reaction.simulator import (
    POPULATIONS_DIR,
    ReactionModel,
    SimulatedParticipant,
    load_population,
    population_names,
)
from robotaxi.agents import MixedAgent
from robotaxi.env import RobotaxiEnv
from robotaxi.episode import rollout

SMALL = ["--participants", "2", "--episodes", "2", "--pool", "2", "--seed", "5"]
DOCS = Path(__file__).resolve().parents[1] / "docs" / "dataset.md"


def _files(root: Path) -> dict[str, bytes]:
    """Every file of a dataset by relative path; dataset.json without its write time."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            data = p.read_bytes()
            if p.name == "dataset.json":
                data = re.sub(rb'"created": "[^"]*"', b"", data)
            out[str(p.relative_to(root))] = data
    return out


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """The same small simulation without --population, with default, and with second."""
    from app.cli import main

    root = tmp_path_factory.mktemp("pop")
    out = {}
    for name, extra in (("plain", []), ("default", ["default"]), ("second", ["second"])):
        out[name] = root / name
        opts = ["--population", *extra] if extra else []
        assert main(["simulate-dataset", str(out[name]), *SMALL, *opts]) == 0
    return out


def test_the_packaged_default_is_the_reaction_model_defaults_written_out():
    assert population_names() == ("default", "second")
    raw = json.loads((POPULATIONS_DIR / "default.json").read_text())
    defaults = ReactionModel()
    assert list(raw) == [f.name for f in fields(ReactionModel)]  # in full, in field order
    for f in fields(ReactionModel):
        value = getattr(defaults, f.name)
        assert raw[f.name] == (list(value) if isinstance(value, tuple) else value), f.name
    model, info = load_population("default")
    assert model == defaults and info == {"name": "default", "file": None, "packaged": True}


def test_the_second_population_is_written_out_and_differs_on_purpose():
    raw = json.loads((POPULATIONS_DIR / "second.json").read_text())
    assert list(raw) == [f.name for f in fields(ReactionModel)]
    second, default = load_population("second")[0], ReactionModel()
    assert second.barely_reacting_share > default.barely_reacting_share
    assert second.latency_median > default.latency_median
    assert second.amused_share > 0 and second.amused_prob[0] > 0 and second.lost_frame_garbage
    assert second.face_lost_per_min > default.face_lost_per_min
    assert second.rotation_noise > default.rotation_noise
    neg, pos = second.gestures_negative, second.gestures_positive
    assert neg["head_shake"] > default.gestures_negative["head_shake"]
    assert neg["eyebrow_frown"] < default.gestures_negative["eyebrow_frown"]
    assert pos["smile"] > default.gestures_positive["smile"]
    assert pos["head_nod"] < default.gestures_positive["head_nod"]


def test_without_population_and_with_the_default_the_datasets_are_the_same(datasets):
    plain, default = _files(datasets["plain"]), _files(datasets["default"])
    assert plain.keys() == default.keys() and len(plain) > 5
    for name in plain:
        assert plain[name] == default[name], name
    info = json.loads((datasets["plain"] / "dataset.json").read_text())["generator"]
    assert info["population"] == {"name": "default", "file": None, "packaged": True}
    assert ReactionModel.from_dict(info["reaction_model"]) == ReactionModel()
    assert (
        _files(datasets["second"])["P01/episode_1/frames.csv"] != plain["P01/episode_1/frames.csv"]
    )


def test_a_second_population_dataset_reads_back_and_passes_check(datasets, cli):
    root = datasets["second"]
    info = json.loads((root / "dataset.json").read_text())["generator"]
    assert info["population"] == {"name": "second", "file": None, "packaged": True}
    assert ReactionModel.from_dict(info["reaction_model"]) == load_population("second")[0]
    ds = Dataset.open(root)
    for ref in ds.episodes():
        frames = ref.frames()
        assert 0 < frames.n_face_lost < len(frames)
        f = extract(frames, FeatureConfig())
        assert np.isfinite(f.fau).all() and np.isfinite(f.head).all()
    code, out, _ = cli("dataset", "check", root, "--json")
    assert code == 0, out
    lost = {}
    for name in ("plain", "second"):
        _, out, _ = cli("dataset", "check", datasets[name], "--json")
        lost[name] = json.loads(out)["face_lost_ratio"]
    assert lost["second"] > 2 * lost["plain"]


def _reaction_stats(model: ReactionModel, people: int = 60) -> dict[str, float]:
    """Shares over simulated participants (reactions drawn, no frames rendered)."""
    env = RobotaxiEnv()
    tls = [episode_timeline(rollout(env, MixedAgent(env.level), seed=k)) for k in range(3)]
    events = reacted = crashes = amused_crashes = 0
    for k in range(people):
        person = SimulatedParticipant(model, seed=500 + k)
        tl = tls[k % len(tls)]
        labels = [e.label for e in tl.events()]
        drawn = person.reactions(tl, seed=k)
        by_event = {r.event: r for r in drawn if r.cause == "event"}
        events += len(labels)
        reacted += len(by_event)
        for e, r in by_event.items():
            if labels[e] == 0:  # -5, a crash into a parked car
                crashes += 1
                amused_crashes += r.sentiment == "positive" and "smile" in r.gestures
    return {"reacted": reacted / events, "amused": amused_crashes / max(crashes, 1)}


def test_the_second_population_reacts_less_and_some_of_it_laughs_at_crashes():
    default, second = (
        _reaction_stats(ReactionModel()),
        _reaction_stats(load_population("second")[0]),
    )
    assert second["reacted"] < default["reacted"] - 0.08
    assert default["amused"] == 0.0 and second["amused"] > 0.05


def test_help_lists_the_packaged_populations(cli):
    code, out, _ = cli("simulate-dataset", "--help")
    assert code == 0 and "--population" in out
    assert all(name in out for name in population_names())
    assert "--model" not in out  # the old name still works, unadvertised


def test_a_population_file_may_be_partial_and_is_recorded(tmp_path, cli):
    pop = tmp_path / "shy.json"
    pop.write_text(json.dumps({"barely_reacting_share": 0.5, "react_prob": [0.5, 0.4, 0.5]}))
    out = tmp_path / "out"
    code, _, err = cli("simulate-dataset", out, *SMALL, "--population", pop)
    assert code == 0, err
    info = json.loads((out / "dataset.json").read_text())["generator"]
    assert info["population"] == {"name": "shy", "file": str(pop), "packaged": False}
    model = ReactionModel.from_dict(info["reaction_model"])
    assert model.barely_reacting_share == 0.5 and model.react_prob == (0.5, 0.4, 0.5)
    assert model.latency_median == ReactionModel().latency_median  # the rest: defaults
    # the old --model FILE makes the same dataset
    old = tmp_path / "old"
    assert cli("simulate-dataset", old, *SMALL, "--model", pop)[0] == 0
    assert _files(old) == _files(out)


def _write(name: str, data: bytes):
    def make(d: Path) -> Path:
        (d / name).write_bytes(data)
        return d / name

    return make


def _folder(d: Path) -> Path:
    (d / "pop.json").mkdir()
    return d / "pop.json"


def _as_json(obj) -> bytes:
    return json.dumps(obj).encode()


# (how to make the --population argument, the text the error must hold; "{}" = the argument)
BAD = {
    "missing file": (lambda d: d / "none.json", "{}: no such population file"),
    "a folder": (_folder, "{}: the population file is a folder"),
    "not JSON": (_write("p.json", b"{smile: very}"), "{}: the population file is not valid JSON"),
    "not UTF-8": (_write("p.json", b"\xff\xfe{}"), "{}: the population file is not UTF-8"),
    "a JSON list": (_write("p.json", b"[0.5]"), "{}: a population file holds a JSON object"),
    "unknown key": (
        _write("p.json", _as_json({"smile_rate": 2})),
        "{}: unknown reaction model parameter key(s) ['smile_rate']",
    ),
    "wrong type": (
        _write("p.json", _as_json({"latency_median": "late"})),
        "{}: reaction model parameter 'latency_median' must be a finite number",
    ),
    "wrong type in a triple": (
        _write("p.json", _as_json({"react_prob": [0.5, "x", 0.5]})),
        "'react_prob' must be a list of 3 values",
    ),
    "negative probability": (
        _write("p.json", _as_json({"amused_share": -0.1})),
        "'amused_share' must be a number within 0-1",
    ),
    "probability above 1": (
        _write("p.json", _as_json({"react_prob": [0.5, 0.5, 1.5]})),
        "'react_prob' must be numbers within 0-1",
    ),
    "partial gesture table": (
        _write("p.json", _as_json({"gestures_negative": {"smile": 0.5}})),
        "'gestures_negative' must map each of smile",
    ),
    "gesture probability above 1": (
        _write(
            "p.json",
            _as_json({"gestures_positive": {**ReactionModel().gestures_positive, "smile": 1.2}}),
        ),
        "'gestures_positive' ['smile'] must be a probability (0-1)",
    ),
    "NaN": (_write("p.json", b'{"latency_median": NaN}'), "{}: the population file is not"),
    "a bool for a number": (
        _write("p.json", _as_json({"au_noise": True})),
        "'au_noise' must be a finite number",
    ),
    "unknown name": (lambda d: "third", "third: no such population"),
}


@pytest.mark.parametrize(("make", "message"), BAD.values(), ids=BAD.keys())
def test_bad_populations_are_refused_before_anything_is_written(make, message, tmp_path, cli):
    inputs = tmp_path / "in"
    inputs.mkdir()
    arg = make(inputs)
    before = sorted(p.name for p in inputs.rglob("*"))
    out = tmp_path / "out"
    code, _, err = cli("simulate-dataset", out, *SMALL, "--population", arg)
    assert code == 2, err
    line = [x for x in err.splitlines() if x.startswith("empathic: error:")][-1]
    assert message.replace("{}", str(arg)) in line, line
    assert not out.exists()
    assert sorted(p.name for p in inputs.rglob("*")) == before


def test_population_and_its_old_name_together_are_refused(tmp_path, cli):
    pop = tmp_path / "p.json"
    pop.write_text("{}")
    out = tmp_path / "out"
    code, _, err = cli("simulate-dataset", out, "--population", "second", "--model", pop)
    assert code == 2 and "empathic: error: --model: is the old name of --population" in err
    assert not out.exists()


def test_the_output_may_not_hold_the_population_file_nor_exist_without_force(tmp_path, cli):
    out = tmp_path / "out"
    out.mkdir()
    pop = out / "p.json"
    pop.write_text("{}")
    code, _, err = cli("simulate-dataset", out, *SMALL, "--population", pop, "--force")
    assert code == 2 and f"empathic: error: {out}: holds the input" in err
    code, _, err = cli("simulate-dataset", out, *SMALL, "--population", "second")
    assert code == 2 and f"empathic: error: {out}: the output folder is not empty" in err
    assert sorted(p.name for p in out.iterdir()) == ["p.json"]


def test_the_docs_table_lists_every_parameter_with_both_populations_values():
    # docs/dataset.md, "Populations": | `name` | meaning | default | second |, one row per
    # parameter (one per gesture for the gesture tables), values as JSON
    rows = {}
    for line in DOCS.read_text().splitlines():
        m = re.match(r"\| `([a-z_.]+)` \|[^|]+\| (.+?) \| (.+?) \|$", line)
        if m:
            rows[m.group(1)] = (json.loads(m.group(2)), json.loads(m.group(3)))
    default, second = ReactionModel().to_dict(), load_population("second")[0].to_dict()
    expected = {}
    for name in default:
        if isinstance(default[name], dict):
            for g in default[name]:
                expected[f"{name}.{g}"] = (default[name][g], second[name][g])
        else:
            as_json = lambda v: list(v) if isinstance(v, tuple) else v  # noqa: E731
            expected[name] = (as_json(default[name]), as_json(second[name]))
    assert rows == expected
