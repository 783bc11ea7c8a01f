"""Payout rules (pure), the payout table file, and ``empathic payout``."""

from __future__ import annotations

import json
import os
import sqlite3

import pytest

from app.errors import CommandError
from app.study.payout import (
    ROBOTAXI,
    SORTING,
    PayoutError,
    PayoutTable,
    episode_entries,
    parse_table,
    read_payout_table,
    start_entry,
    statement,
    total,
)
from app.study.store import SCHEMA_VERSION, Store


def test_a_session_adds_up_by_hand():
    entries = [start_entry(ROBOTAXI, "c/1/start")]
    # 2 passengers, a road block and a parked car; zeros are steps without a reward
    entries += episode_entries(ROBOTAXI, "c/1/episode_1", [0, 6, 0, 6, -1, "parked_car", 0])
    entries += episode_entries(ROBOTAXI, "c/1/episode_2", [0, 0])
    assert [(e.key, e.amount) for e in entries] == [
        ("c/1/start", 12.0),
        ("c/1/episode_1/lease", -4.0),
        ("c/1/episode_1/earnings", 6.0),  # 6 + 6 - 1 - 5
        ("c/1/episode_2/lease", -4.0),
        ("c/1/episode_2/earnings", 0.0),
    ]
    assert total(entries) == 12 - 4 + 6 - 4 + 0 == 10
    lines = statement(entries)
    assert "episode_1: earnings (2 x +6, 1 x -1, 1 x -5)" in lines[2]
    assert lines[2].split()[-1] == "14.00" and lines[-1].split() == ["total", "10.00"]


def test_the_sorting_table_and_a_configured_one():
    assert total(episode_entries(SORTING, "s/1", ["recycled", "recycled", "wrong_bin"])) == 3
    table = parse_table('{"lease": 2.5, "rewards": {"passenger": 3, "parked_car": -0.25}}', "t")
    assert table.start == 12 and table.lease == 2.5
    e = episode_entries(table, "x", ["passenger", "parked_car", "passenger"])
    assert [x.amount for x in e] == [-2.5, 5.75]
    assert PayoutTable.from_dict(table.to_dict()) == table
    # a left-out reward keeps its default (docs/store.md)
    assert table.rewards["road_block"] == -1
    assert [x.amount for x in episode_entries(table, "x", ["road_block"])] == [-2.5, -1]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("not json", "not JSON"),
        ("[1, 2]", "must be a JSON object"),
        ('{"lease": 4, "bonus": 1}', "unknown key"),
        ('{"lease": "4"}', "lease must be a number"),
        ('{"lease": -4}', "must be >= 0"),
        ('{"start": 1e300}', "within a million"),
        ('{"rewards": {}}', "non-empty object"),
        ('{"rewards": {"passenger": 0.001}}', "whole number of cents"),
        ('{"rewards": {"passenger": true}}', "must be a number"),
    ],
)
def test_bad_payout_tables_are_refused(tmp_path, text, message):
    path = tmp_path / "payout.json"
    path.write_text(text)
    with pytest.raises(PayoutError, match=message) as e:
        read_payout_table(path)
    assert str(e.value).startswith(f"{path}: ")


def test_a_missing_or_folder_payout_table_is_a_command_error(tmp_path):
    with pytest.raises(CommandError, match="no such payout table"):
        read_payout_table(tmp_path / "nope.json")
    with pytest.raises(CommandError, match="is a folder"):
        read_payout_table(tmp_path)


def _filled(path):
    with Store.open(path) as s:
        s.add_participant("P01", consent_data=True, consent_video=False)
        s.add_participant("P02", consent_data=True, consent_video=False)
        sid = s.start_session("P01", "collect", {})
        paid = episode_entries(ROBOTAXI, f"c/{sid}/episode_1", [6, 6, 6, -5])
        for e in [start_entry(ROBOTAXI, f"c/{sid}/start"), *paid]:
            for _ in range(2):  # a resumed session pays again: the keys make it a no-op
                s.ledger_append("P01", e.key, e.kind, e.amount, e.note, session_id=sid)
    return path


def test_payout_prints_the_statement_and_json(tmp_path, cli):
    store = _filled(tmp_path / "s.db")
    code, out, err = cli("payout", "P01", "--store", store)
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0] == "payout statement of P01 (3 entries)"
    assert lines[1].startswith("starting chips") and lines[1].split()[-1] == "12.00"
    assert "episode_1: vehicle lease" in lines[2] and "-4.00" in lines[2]
    assert "episode_1: earnings (3 x +6, 1 x -5)" in lines[3] and "+13.00" in lines[3]
    assert lines[-1].split() == ["total", "21.00"]
    code, out, _ = cli("payout", "P01", "--store", store, "--json")
    data = json.loads(out)
    assert (
        code == 0
        and data["total"] == 21
        and [e["balance"] for e in data["entries"]]
        == [
            12,
            8,
            21,
        ]
    )
    code, out, _ = cli("payout", "P02", "--store", store)  # nothing paid yet
    assert code == 0 and out.splitlines()[-1].split() == ["total", "0.00"]


def _newer(p):
    Store.open(p).close()
    c = sqlite3.connect(p)
    c.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 5}")
    c.commit()
    c.close()


def _foreign(p):
    c = sqlite3.connect(p)
    c.execute("CREATE TABLE cookies (name TEXT)")
    c.commit()
    c.close()


@pytest.mark.parametrize(
    ("make", "pid", "message"),
    [
        (lambda p: None, "P01", "no such store"),
        (lambda p: p.mkdir(), "P01", "is a folder"),
        (lambda p: p.write_bytes(os.urandom(3000)), "P01", "not an SQLite database"),
        (_foreign, "P01", "another application's SQLite database"),
        (_newer, "P01", "newer empathic"),
        (_filled, "P07", "no participant 'P07' (known: P01, P02)"),
        (_filled, "../P01", "participant id '../P01' is not"),
    ],
    ids=["missing", "folder", "garbage", "foreign", "newer", "unknown", "bad-id"],
)
def test_payout_bad_inputs(tmp_path, cli, make, pid, message):
    store = tmp_path / "s.db"
    make(store)
    before = sorted(os.listdir(tmp_path))
    code, out, err = cli("payout", pid, "--store", store)
    assert code == 2 and out == ""
    assert err.startswith(f"empathic: error: {store}: ") and message in err, err
    assert sorted(os.listdir(tmp_path)) == before  # nothing created, nothing migrated
