"""Hostile inputs to the live commands (``online``, ``node ...``, ``replay``): each is refused
with exit 2 and one ``empathic: error:`` line naming the file or option, before anything is
written or any node starts. Node commands run as real processes (stopped by PID whatever
happens); ``online`` runs in-process with node starts refused."""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from app.live.supervisor import Supervisor

ROOT = Path(__file__).resolve().parents[1]
CSV = ROOT / "tests" / "data" / "pyfeat_OpenFace_Test.csv"


@pytest.fixture
def no_process(monkeypatch):
    """Fail the test if anything tries to start a node process."""

    def refuse(*a, **k):
        raise AssertionError("a process was started")

    monkeypatch.setattr(Supervisor, "start", refuse)


def _tree(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` with its bytes (None: a folder, a link or a FIFO)."""
    out: dict[str, bytes | None] = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = p.read_bytes() if p.is_file() and not p.is_symlink() else None
    return out


def _bad_csv(path: Path, value: str) -> None:
    """An OpenFace CSV whose 5th frame's timestamp is ``value`` (the first ones are fine)."""
    lines = CSV.read_text().splitlines()
    cols = [c.strip() for c in lines[0].split(",")]
    at = cols.index("timestamp")
    row = lines[5].split(",")
    row[at] = value
    lines[5] = ",".join(row)
    path.write_text("\n".join(lines) + "\n")


def _store(path: Path, agent: dict | None = None) -> None:
    """A store holding one online session (session 1) with one agent message."""
    from app.live.protocol import End, encode
    from app.study.replay import store_online_session
    from app.study.store import Store

    agent = {"model": "default", "prior": None, "policy": "map", "level": "8x8-blank",
             "anchors": "step", "seed": 0, "weight": 1.0, **(agent or {})}  # fmt: skip
    with Store.open(path) as store:
        store.add_participant("sim", consent_data=True, consent_video=False, meta={})
        messages = [("end", encode(End(1, 1.0, "done"), "s1"), 1.0)]
        store_online_session(
            store, "sim", messages, {"agent": agent}, level="8x8-blank", seed=0, source="sim"
        )


def _setup(tmp: Path, kind: str) -> None:
    """The files a case needs, made in ``tmp``."""
    (tmp / "care.csv").write_text("precious\n")
    (tmp / "full").mkdir()
    (tmp / "full" / "old.txt").write_text("keep")
    if kind == "real_store":
        from app.study.store import Store

        Store.open(tmp / "real.db").close()
        (tmp / "link.db").symlink_to(tmp / "real.db")
    elif kind == "dropped_table":
        from app.study.store import Store

        Store.open(tmp / "s.db").close()
        with contextlib.closing(sqlite3.connect(tmp / "s.db")) as c:
            c.execute("DROP TABLE messages")
            c.commit()
    elif kind == "prior_list":
        (tmp / "p.json").write_text(json.dumps([1 / 6] * 6))
    elif kind == "prior_kind_list":
        (tmp / "p.json").write_text(json.dumps({"kind": ["uniform"]}))
    elif kind.startswith("csv_"):
        _bad_csv(tmp / "g.csv", {"csv_rev": "-5.0", "csv_nan": "nan", "csv_huge": "1e308"}[kind])
    elif kind == "inputs_link":
        (tmp / "o").mkdir()
        (tmp / "o" / "agent_inputs.bin").symlink_to(tmp / "care.csv")
    elif kind == "inputs_exists":
        (tmp / "in.bin").write_text("old log\n")
    elif kind == "inputs_link_file":
        (tmp / "in.bin").symlink_to(tmp / "care.csv")
    elif kind == "inputs_fifo":
        os.mkfifo(tmp / "in.bin")
    elif kind == "openface_link":
        (tmp / "of").symlink_to(tmp / "full")
    elif kind.startswith("agent_"):
        bad = {
            "agent_policy": {"policy": "yolo"},
            "agent_weight": {"weight": "heavy"},
            "agent_weight_neg": {"weight": -5},
            "agent_prior": {"prior": [-1.0, 1.0, 0.25, 0.25, 0.25, 0.25]},
            "agent_prior_short": {"prior": [1.0]},
            "agent_seed": {"seed": -1},
            "agent_seed_text": {"seed": "x"},
            "agent_model": {"model": 5},
            "agent_level": {"level": 5},
        }[kind]
        _store(tmp / "o.db", bad)
    elif kind == "payload_text":
        _store(tmp / "o.db")
        with contextlib.closing(sqlite3.connect(tmp / "o.db")) as c:
            c.execute("UPDATE messages SET payload = 'hello'")
            c.commit()
    elif kind == "store":
        _store(tmp / "o.db")


ONLINE = ["online", "--headless", "--steps", "5", "--time-scale", "1000", "--out", "{tmp}/o"]

# (id, setup, command line, the text the error must hold); {tmp}: the case's folder
IN_PROCESS = [
    ("store inside --out", "", [*ONLINE, "--store", "{tmp}/o/steps.csv"], "inside the session"),
    ("store is a symlink", "real_store", [*ONLINE, "--store", "{tmp}/link.db"], "symbolic link"),
    (
        "store is the prior",
        "prior_list",
        [*ONLINE, "--prior", "{tmp}/p.json", "--store", "{tmp}/p.json"],
        "also an input",
    ),
    (
        "unknown participant, external",
        "",
        [*ONLINE, "--store", "{tmp}/s.db", "--participant", "Q1", "--source", "external"],
        "participant 'Q1' is not in the store",
    ),
    ("store missing a table", "dropped_table", [*ONLINE, "--store", "{tmp}/s.db"], "s.db"),
    ("prior kind a list", "prior_kind_list", [*ONLINE, "--prior", "{tmp}/p.json"], "p.json"),
    ("replay csv goes back", "csv_rev", [*ONLINE, "--source", "replay:{tmp}/g.csv"], "g.csv"),
    ("replay csv nan", "csv_nan", [*ONLINE, "--source", "replay:{tmp}/g.csv"], "g.csv"),
    ("replay csv 1e308", "csv_huge", [*ONLINE, "--source", "replay:{tmp}/g.csv"], "g.csv"),
    ("empty --source", "", [*ONLINE, "--source", ""], "--source"),
    (
        "agent_inputs.bin a symlink",
        "inputs_link",
        [*ONLINE, "--force", "--store", "{tmp}/s.db"],
        "agent_inputs.bin",
    ),
    ("replay --no-rrd alone", "store", ["replay", "{tmp}/o.db#1", "--no-rrd"], "--no-rrd"),
    ("replay huge session", "store", ["replay", "{tmp}/o.db#99999999999999999999999"], "o.db"),
    (
        "replay huge --session",
        "store",
        ["replay", "{tmp}/o.db", "--session", "99999999999999999999"],
        "--session",
    ),
    ("replay payload text", "payload_text", ["replay", "{tmp}/o.db#1"], "o.db"),
    *(
        (f"replay {k}", k, ["replay", "{tmp}/o.db#1"], f"o.db#1: the agent's settings: {f}")
        for k, f in [
            ("agent_policy", "policy"),
            ("agent_weight", "weight"),
            ("agent_weight_neg", "weight"),
            ("agent_prior", "prior"),
            ("agent_prior_short", "prior"),
            ("agent_seed", "seed"),
            ("agent_seed_text", "seed"),
            ("agent_model", "model"),
            ("agent_level", "level"),
        ]
    ),
]


def _argv(args: list[str], tmp: Path) -> list[str]:
    return [a.replace("{tmp}", str(tmp)) for a in args]


def _check_refused(code: int, err: str, expected: str, before: dict, tmp: Path) -> None:
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.startswith("empathic: error:")]
    assert len(lines) == 1 and expected in lines[0], err
    assert _tree(tmp) == before, "something was written"


@pytest.mark.parametrize(
    "setup, args, expected", [c[1:] for c in IN_PROCESS], ids=[c[0] for c in IN_PROCESS]
)
def test_online_and_replay_refuse_hostile_input_before_anything_starts(
    cli, no_process, tmp_path, setup, args, expected
):
    _setup(tmp_path, setup)
    before = _tree(tmp_path)
    code, _, err = cli(*_argv(args, tmp_path))
    _check_refused(code, err, expected, before, tmp_path)


NODE = ["--session", "s", "--time-scale", "1000"]
AGENT = ["node", "agent", *NODE]
RECORDER = ["node", "recorder", *NODE, "--out", "{tmp}/o"]

# Nodes as processes: on a bug they would run (and wait for a session that never comes).
AS_PROCESS = [
    ("inputs exist", "inputs_exists", [*AGENT, "--record-inputs", "{tmp}/in.bin"], "in.bin"),
    ("inputs a symlink", "inputs_link_file", [*AGENT, "--record-inputs", "{tmp}/in.bin"], "in.bin"),
    ("inputs a FIFO", "inputs_fifo", [*AGENT, "--record-inputs", "{tmp}/in.bin"], "in.bin"),
    (
        "inputs the model",
        "",
        [*AGENT, "--model", "{tmp}/care.csv", "--record-inputs", "{tmp}/care.csv"],
        "also an input",
    ),
    ("listen garbage", "", [*RECORDER, "--listen", "garbage"], "--listen garbage"),
    ("listen empty", "", [*RECORDER, "--listen", ""], "--listen"),
    ("listen bad port", "", [*RECORDER, "--listen", "tcp/127.0.0.1:99999"], "--listen tcp/"),
    ("listen bad ip", "", [*RECORDER, "--listen", "tcp/999.1.1.1:1"], "--listen tcp/"),
    ("listen not here", "", [*RECORDER, "--listen", "tcp/8.8.8.8:7447"], "--listen tcp/"),
    ("connect //", "", [*RECORDER, "--connect", "//"], "--connect //"),
    ("client, no connect", "", [*RECORDER, "--mode", "client"], "--mode client"),
    ("game bad port", "", ["node", "game", *NODE, "--listen", "tcp/:1"], "--listen"),
    ("agent bad port", "", [*AGENT, "--connect", "tcp/127.0.0.1:x"], "--connect"),
    (
        "openface-out not empty",
        "",
        [
            "node",
            "reaction",
            "--session",
            "s",
            "--source",
            "openface:/bin/true",
            "--openface-out",
            "{tmp}/full",
        ],
        "not empty",
    ),
    (
        "openface-out a symlink",
        "openface_link",
        [
            "node",
            "reaction",
            "--session",
            "s",
            "--source",
            "openface:/bin/true",
            "--openface-out",
            "{tmp}/of",
        ],
        "symbolic link",
    ),
    ("reaction empty --source", "", ["node", "reaction", *NODE, "--source", ""], "--source"),
]


@pytest.mark.parametrize(
    "setup, args, expected", [c[1:] for c in AS_PROCESS], ids=[c[0] for c in AS_PROCESS]
)
def test_nodes_refuse_hostile_input_before_the_bus(tmp_path, setup, args, expected):
    _setup(tmp_path, setup)
    before = _tree(tmp_path)
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", *_argv(args, tmp_path)],
        cwd=tmp_path,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:  # a node that ran: stop it, then fail
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, 9)
            proc.wait()
    assert "Traceback" not in err
    _check_refused(proc.returncode, err, expected, before, tmp_path)
