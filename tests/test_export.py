"""``empathic export``: stores -> the stage-1 dataset layout, which train and evaluate read."""

from __future__ import annotations

import json
import os
import sqlite3

import pytest
from support import simulate_into_store

from app.bridges.stage1 import SimulationConfig, simulate_dataset
from app.study.store import SCHEMA_VERSION, Store
from reaction.dataset import Dataset

SMALL = SimulationConfig(participants=4, episodes=3, pool=3, seed=99)


@pytest.fixture(scope="module")
def simulated_store(tmp_path_factory):
    path = tmp_path_factory.mktemp("store") / "station1.db"
    with Store.open(path) as s:
        simulate_into_store(s, SMALL)
    return path


def test_export_reproduces_the_simulated_dataset_exactly(simulated_store, tmp_path, cli):
    code, out, err = cli("export", simulated_store, tmp_path / "out")
    assert code == 0, err
    assert "4 participants, 12 episodes" in out and "left out" not in out
    simulate_dataset(tmp_path / "ref", SMALL)  # the same draws, written directly
    got, ref = Dataset.open(tmp_path / "out"), Dataset.open(tmp_path / "ref")
    assert [p.id for p in got.participants] == [p.id for p in ref.participants]
    for a, b in zip(got.episodes(), ref.episodes(), strict=True):
        assert (a.participant, a.name) == (b.participant, b.name)
        ta, tb = a.timeline(), b.timeline()
        assert ta.steps == tb.steps and ta.clock_offset == tb.clock_offset
        assert sorted(map(repr, ta.near_misses)) == sorted(map(repr, tb.near_misses))
        assert a.frames_path.read_bytes() == b.frames_path.read_bytes()
    info = json.loads((tmp_path / "out" / "dataset.json").read_text())
    assert (
        info["complete"]
        and not info["simulated"]
        and info["generator"]["stores"] == ["station1.db"]
    )
    meta = json.loads((tmp_path / "out" / "P02" / "participant.json").read_text())
    assert meta["survey"] == {"age": 21, "ai_familiarity": 2}


def test_export_then_train_then_evaluate(simulated_store, tmp_path, cli):
    data, model = tmp_path / "data", tmp_path / "model.pt"
    assert cli("export", simulated_store, data)[0] == 0
    code, out, err = cli(
        "train", data, "--out", model, "--max-epochs", "1", "--epoch-windows", "200"
    )
    assert code == 0 and "SIMULATED" not in out, err  # collected data, as far as train knows
    code, _, err = cli("evaluate", model, data, "--out", tmp_path / "eval")
    assert code == 0, err
    report = json.loads((tmp_path / "eval" / "report.json").read_text())
    assert set(report["participants"]) == {"P01", "P02", "P03", "P04"}


def _session(s: Store, pid: str, *, finish: bool = True, kind: str = "collect") -> int:
    """One session with a practice drive, a finished episode (unless not ``finish``)."""
    import numpy as np

    from reaction.schema import FrameStream

    if s.participant(pid) is None:
        s.add_participant(pid, consent_data=True, consent_video=False, meta={"a": 1})
    sid = s.start_session(pid, kind, {})
    for index, ep_kind in ((0, "practice"), (1, "mixed"), (2, "mixed")):
        eid = s.start_episode(sid, index, name=f"e{index}", kind=ep_kind, seed=index,
                              level="8x8-blank", skin=None, source="test",
                              clock_offset=1.0)  # fmt: skip
        n = 90
        s.add_frames(eid, FrameStream(np.arange(n) / 30, np.ones(n, bool), np.zeros((n, 6)),
                                      np.zeros((n, 17)), np.zeros((n, 18))))  # fmt: skip
        s.add_step(eid, 1, 0.79, "keep", 6.0, "passenger", {})
        s.add_step(eid, 2, 1.58, "left", -1.0, "road_block", {})
        if finish or index < 2:
            s.finish_episode(eid, steps=2, earnings=5.0)
    return sid


def test_several_stations_one_person_in_two_and_what_is_left_out(tmp_path, cli):
    a, b = tmp_path / "a.db", tmp_path / "b.db"
    with Store.open(a) as s:
        _session(s, "P01")
        _session(s, "P02", finish=False)
        _session(s, "P03", kind="online")
    with Store.open(b) as s:
        _session(s, "P01")  # the same person (same consent and metadata) at station b
        _session(s, "P04")
    code, out, err = cli("export", a, b, tmp_path / "out")
    assert code == 0, err
    ds = Dataset.open(tmp_path / "out")
    assert [p.id for p in ds.participants] == ["P01", "P02", "P04"]
    assert [e.name for e in ds.episodes("P01")] == [f"episode_{i}" for i in (1, 2, 3, 4)]
    assert [e.name for e in ds.episodes("P02")] == ["episode_1"]
    assert "a.db: session 2 episode 2 (e2): not finished" in out
    assert "session 3 of P03: an online session" in out and "participant P03: no episode" in out
    assert "e0" not in out  # practice is never exported, nor reported
    tl = ds.episodes("P04")[0].timeline()
    assert [(s.reward, s.object, s.action) for s in tl.steps] == [
        (6.0, "passenger", 0), (-1.0, "road_block", 1)
    ]  # fmt: skip


def _newer(p):
    Store.open(p).close()
    c = sqlite3.connect(p)
    c.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    c.commit()
    c.close()


def _foreign(p):
    c = sqlite3.connect(p)
    c.execute("CREATE TABLE t (x)")
    c.commit()
    c.close()


def _ok(p):
    with Store.open(p) as s:
        _session(s, "P01")


def _clash(p):
    _ok(p)
    with Store.open(p.with_name("other.db")) as s:
        s.add_participant("P01", consent_data=True, consent_video=True)  # another person
        _session(s, "P01")


def _empty(p):
    with Store.open(p) as s:
        _session(s, "P01", finish=False, kind="online")


@pytest.mark.parametrize(
    ("make", "args", "where", "message"),
    [
        (lambda p: None, ["{s}", "{o}"], "{s}", "no such store"),
        (lambda p: p.mkdir(), ["{s}", "{o}"], "{s}", "is a folder"),
        (lambda p: p.write_bytes(os.urandom(2000)), ["{s}", "{o}"], "{s}", "not an SQLite"),
        (_foreign, ["{s}", "{o}"], "{s}", "another application's"),
        (_newer, ["{s}", "{o}"], "{s}", "newer empathic"),
        (_ok, ["{o}"], "export", "at least one STORE and then OUT"),
        (_ok, ["{s}", "{s}", "{o}"], "{s}", "given twice"),
        (_ok, ["{s}", "{s}"], "{s}", "is not a folder"),
        (_ok, ["{s}", "{v}/out"], "{v}/out", "inside) an input"),
        (_ok, ["{s}", "{d}", "--force"], "{d}", "holds the store"),
        (_ok, ["{s}", "{full}"], "{full}", "not empty; use --force"),
        (_clash, ["{s}", "{d}/other.db", "{o}"], "{d}/other.db", "two people share an id"),
        (_empty, ["{s}", "{o}"], "{s}", "no finished episode to export"),
    ],
    ids=["missing", "folder", "garbage", "foreign", "newer", "no-store", "twice",
         "out-is-store", "in-videos", "holds-store", "not-empty", "clash", "nothing"],
)  # fmt: skip
def test_export_bad_inputs(tmp_path, cli, make, args, where, message):
    store = tmp_path / "s.db"
    make(store)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    (tmp_path / "s.db.videos").mkdir(exist_ok=True)
    names = {"s": store, "o": tmp_path / "out", "v": tmp_path / "s.db.videos", "d": tmp_path,
             "full": tmp_path / "full"}  # fmt: skip
    before = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    code, _, err = cli("export", *[a.format(**names) for a in args])
    assert code == 2 and err.startswith(f"empathic: error: {where.format(**names)}: "), err
    assert message in err, err
    assert not (tmp_path / "out").exists()
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == before
