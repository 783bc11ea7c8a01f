"""Damaged session stores: every row a command reads is checked where the store reads it.

Each case is one SQL statement applied to a copy of a small valid store (or a few pages of it
overwritten). ``payout``, ``export`` and ``replay`` must then refuse the store with one
``empathic: error: <store>: ...`` line (exit 2), write nothing, and - being read-only
commands - leave the store file's bytes as they were.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
from pathlib import Path

import pytest
from support import simulate_into_store

from app.bridges.stage1 import SimulationConfig
from app.study.store import Store

TINY = SimulationConfig(participants=2, episodes=2, pool=2, seed=7)
NAN_ROW = "x'" + "000000000000f87f" * 41 + "'"  # 41 NaN values

# name -> (SQL run on the copy, commands that must refuse it, words the message holds)
CASES: dict[str, tuple[str, tuple[str, ...], str]] = {
    "meta_notjson": ("UPDATE participants SET meta = '{not json'", ("payout", "export"), "meta"),
    "meta_nonutf8": (
        "UPDATE participants SET meta = CAST(x'ff80' AS TEXT)",
        ("payout", "export"),
        "meta",
    ),
    "pid_odd": (
        "UPDATE participants SET pid = 'a b/../c' WHERE pid = 'P02'",
        ("export",),
        "participant id",
    ),
    "ledger_cents_text": ("UPDATE ledger SET cents = 'lots'", ("payout",), "cents"),
    "ledger_cents_real": ("UPDATE ledger SET cents = 12.345", ("payout",), "cents"),
    "ledger_cents_huge": ("UPDATE ledger SET cents = 1e308", ("payout",), "cents"),
    "ledger_cents_int64": ("UPDATE ledger SET cents = 9223372036854775807", ("payout",), "cents"),
    "ledger_note_blob": ("UPDATE ledger SET note = x'ff00fe'", ("payout",), "note"),
    "ledger_kind_weird": ("UPDATE ledger SET kind = 'bribe'", ("payout",), "kind"),
    "config_notjson": ("UPDATE sessions SET config = 'xx'", ("export", "replay"), "config"),
    "config_nan": ("UPDATE sessions SET config = '{\"a\": NaN}'", ("export", "replay"), "config"),
    "survey_notjson": ("UPDATE surveys SET answers = '{x'", ("export",), "answers"),
    "ep_attempt_text": ("UPDATE episodes SET attempt = 'x'", ("export", "replay"), "attempt"),
    "ep_offset_text": ("UPDATE episodes SET clock_offset = 'abc'", ("export", "replay"), "offset"),
    "step_reward_text": ("UPDATE steps SET reward = 'big'", ("export", "replay"), "reward"),
    "step_gamet_rev": ("UPDATE steps SET game_t = 1000 - game_t", ("export", "replay"), "game_t"),
    "frames_vals_short": ("UPDATE frames SET vals = x'0011'", ("export", "replay"), "vals"),
    "frames_vals_text": ("UPDATE frames SET vals = 'abc'", ("export", "replay"), "vals"),
    "frames_vals_nan": (
        f"UPDATE frames SET vals = {NAN_ROW} WHERE success = 1",
        ("export", "replay"),
        "all NaN",
    ),
    "frames_t_text": ("UPDATE frames SET t = 'abc'", ("export", "replay"), "row"),
    "frames_t_rev": ("UPDATE frames SET t = 1e6 - t", ("export", "replay"), "before"),
    "frames_frame_text": ("UPDATE frames SET frame = 'f'", ("export", "replay"), "frame"),
    "frames_conf_text": ("UPDATE frames SET confidence = 'c'", ("export", "replay"), "confidence"),
    "drop_sessions": ("DROP TABLE sessions", ("payout", "export"), "table sessions is missing"),
    "drop_frames": ("DROP TABLE frames", ("payout", "export"), "table frames is missing"),
}
PAGES = {  # byte damage: name -> (offset as a fraction of the file, bytes)
    "garbage_mid": 0.5,
    "zero_third": 0.34,
}


@pytest.fixture(scope="module")
def valid_store(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("valid") / "study.db"
    with Store.open(path) as s:
        simulate_into_store(s, TINY)
    return path


def _damaged(valid: Path, folder: Path, name: str) -> Path:
    store = folder / "s.db"
    shutil.copyfile(valid, store)
    if name in PAGES:
        data = bytearray(store.read_bytes())
        start = int(len(data) * PAGES[name]) // 4096 * 4096
        filler = bytes(8192) if name.startswith("zero") else bytes(range(256)) * 32
        data[start : start + len(filler)] = filler
        store.write_bytes(bytes(data))
        return store
    conn = sqlite3.connect(store, isolation_level=None)
    try:  # the ledger's triggers keep it append-only: damage ignores them
        conn.execute("DROP TRIGGER ledger_no_update")
        conn.execute("DROP TRIGGER ledger_no_delete")
        conn.execute("PRAGMA foreign_keys = OFF")
        conn.execute(CASES[name][0])
    finally:
        conn.close()
    assert not Path(f"{store}-wal").exists()
    return store


def _argv(command: str, store: Path, out: Path) -> list:
    if command == "payout":
        return ["payout", "P01", "--store", store]
    if command == "export":
        return ["export", store, out]
    return ["replay", f"{store}#1", "--out", out, "--no-rrd"]


PARAMS = [(n, c) for n, (_, cmds, _) in CASES.items() for c in cmds] + [
    (n, c) for n in PAGES for c in ("payout", "export")
]


@pytest.mark.parametrize(("name", "command"), PARAMS, ids=[f"{c}-{n}" for n, c in PARAMS])
def test_a_damaged_store_is_refused_and_left_as_it_was(valid_store, tmp_path, cli, name, command):
    store = _damaged(valid_store, tmp_path, name)
    before = store.read_bytes()
    listing = sorted(os.listdir(tmp_path))
    out = tmp_path / "out"
    code, _, err = cli(*_argv(command, store, out))
    assert code == 2, (code, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"empathic: error: {store}: "), err
    assert "the store is corrupt" in err, err
    if name in CASES:
        assert CASES[name][2] in err, err
    assert "internal error" not in err
    assert store.read_bytes() == before  # a read-only command never writes its input
    assert sorted(os.listdir(tmp_path)) == listing  # no OUT, no partial folder, no -wal left
    assert not out.exists() or not any(out.iterdir())


def test_the_valid_store_passes_payout_without_being_written(valid_store, tmp_path, cli):
    """The control, with a WAL left over by a killed writer: payout reads through it and
    neither checkpoints it into the store nor removes it."""
    store = tmp_path / "s.db"
    shutil.copyfile(valid_store, store)
    writer = sqlite3.connect(store, isolation_level=None)
    writer.execute("PRAGMA wal_autocheckpoint = 0")
    writer.execute("DROP TRIGGER ledger_no_update")
    writer.execute("UPDATE ledger SET note = 'from the wal' WHERE seq = 1")
    shutil.copyfile(store, tmp_path / "copy.db")  # as it is now: the change only in the WAL
    shutil.copyfile(f"{store}-wal", tmp_path / "copy.db-wal")
    writer.close()
    copy = tmp_path / "copy.db"
    main, wal = copy.read_bytes(), Path(f"{copy}-wal").read_bytes()
    code, out, err = cli("payout", "P01", "--store", copy)
    assert code == 0, err
    assert "from the wal" in out
    assert copy.read_bytes() == main and Path(f"{copy}-wal").read_bytes() == wal


def test_export_of_a_valid_store_still_writes_the_dataset(valid_store, tmp_path, cli):
    code, out, err = cli("export", valid_store, tmp_path / "ds")
    assert code == 0, err
    assert "2 participants, 4 episodes" in out
    assert sorted(os.listdir(tmp_path)) == ["ds"]  # the staging folder became OUT


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        (lambda d: (d / "p.json").write_text('{"rewards": {"unicorn": 5}}'), "unknown object"),
        (lambda d: (d / "p.json").write_text('{"rewards": {"passenger": "6"}}'), "a number"),
    ],
    ids=["unknown-object", "bad-amount"],
)
def test_collect_refuses_a_bad_payout_file_before_the_store(tmp_path, cli, setup, message):
    setup(tmp_path)
    payout = tmp_path / "p.json"
    store = tmp_path / "s.db"
    code, _, err = cli("collect", "--participant", "P01", "--store", store, "--payout", payout,
                       "--headless", "--source", "sim")  # fmt: skip
    assert code == 2 and err.startswith(f"empathic: error: {payout}: ") and message in err, err
    assert sorted(os.listdir(tmp_path)) == ["p.json"]


def test_collect_reads_every_record_file_before_the_store(tmp_path, cli):
    records = tmp_path / "d"
    records.mkdir()
    (records / "new_user_study_episode_2.record").write_bytes(bytes(range(256)) * 8)
    store = tmp_path / "s.db"
    code, _, err = cli("collect", "--participant", "P01", "--store", store, "--recorded", "0",
                       "--records", records, "--headless", "--source", "sim")  # fmt: skip
    assert code == 2 and "not a text file" in err and "new_user_study_episode_2" in err, err
    assert sorted(os.listdir(tmp_path)) == ["d"]


def test_a_payout_table_keeps_the_default_of_every_left_out_reward():
    from app.study.payout import DEFAULT_REWARDS, PayoutTable

    table = PayoutTable.from_dict({"rewards": {"passenger": 3}}, "p.json")
    assert dict(table.rewards) == {**DEFAULT_REWARDS, "passenger": 3.0}
