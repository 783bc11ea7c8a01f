"""``empathic online`` and ``empathic node ...``: the supervisor with stand-in processes, the
per-step table, the refused inputs, and whole sessions of the real nodes as real processes
(each with its own session folder, session id and loopback port; every process started is
stopped by PID on every exit path)."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from support import wait_until

from app.live.protocol import BeliefState, Screen, Step
from app.live.recorder import STEPS_COLUMNS, StepTable, reproducible_record, true_hypothesis
from app.live.supervisor import NodeFailed, NodeSpec, Supervisor, pid_alive
from belief import HYPOTHESES, TRUE_HYPOTHESIS, kendall_tau

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


# --- helpers -------------------------------------------------------------------------------


def _sleeper(seconds: float = 60.0, ignore_term: bool = False) -> list[str]:
    code = "import signal, time\n"
    if ignore_term:
        code += "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
    code += f"print('up', flush=True)\ntime.sleep({seconds})\n"
    return [PY, "-c", code]


def _kill_all(pids) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)


class _Lines(list):
    def __call__(self, line: str) -> None:
        self.append(line)


def _logged_pids(events_log: Path) -> dict[int, str]:
    """PID -> node name of every process ``empathic online`` started (from events.log)."""
    if not events_log.exists():
        return {}
    found = re.findall(r"started (\w+) pid=(\d+)", events_log.read_text())
    return {int(pid): name for name, pid in found}


def _online(out: Path, *extra: str, steps: int = 60, time_scale: float = 20.0) -> list[str]:
    return [
        PY,
        "-m",
        "app.cli",
        "online",
        "--headless",
        "--steps",
        str(steps),
        "--time-scale",
        str(time_scale),
        "--out",
        str(out),
        *extra,
    ]


def _start(cmd: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        cmd,
        cwd=ROOT,
        env=env,
        stdout=open(log, "w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def _stop(proc: subprocess.Popen, out: Path) -> None:
    """Whatever happened: the session process and every node it logged, by PID."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=10)
    _kill_all(_logged_pids(out / "events.log"))


def _read(path: Path) -> str:
    return path.read_text() if path.exists() else ""


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# --- the supervisor, with stand-in processes -----------------------------------------------


def test_supervisor_stops_every_child_also_one_that_ignores_sigterm():
    lines = _Lines()
    sup = Supervisor(log=lines, grace=1.0)
    try:
        a = sup.start(NodeSpec("a", command=_sleeper()))
        b = sup.start(NodeSpec("b", command=_sleeper(ignore_term=True)))
        wait_until(lambda: sum("up" in line for line in lines) == 2, 20, "both children up")
        assert pid_alive(a.pid) and pid_alive(b.pid)
        t0 = time.monotonic()
        sup.stop()
        assert time.monotonic() - t0 < 5
        assert not pid_alive(a.pid) and not pid_alive(b.pid)
        assert a.process.returncode == -signal.SIGTERM
        assert b.process.returncode == -signal.SIGKILL
        assert any(line.startswith("killing b") for line in lines)
        assert "[a] up" in lines  # the children's output is in the log, by name
    finally:
        _kill_all(pid for _, pid in sup.pids)


def test_supervisor_restarts_a_restartable_node_and_stops_on_an_essential_one():
    lines = _Lines()
    sup = Supervisor(log=lines)
    crash = [PY, "-c", "import sys, time; time.sleep(0.1); sys.exit(4)"]
    try:
        sup.start(NodeSpec("reaction", command=crash, essential=False, restarts=2))
        sup.start(NodeSpec("agent", command=_sleeper()))
        wait_until(
            lambda: (sup.poll(), sup.restarts["reaction"] == 2 and not sup.alive("reaction"))[1],
            20,
            "two restarts",
        )
        sup.poll()
        assert sum(line.startswith("restart reaction") for line in lines) == 2
        assert any(line.startswith("gone reaction") for line in lines)
        assert sup.alive("agent")  # the others go on
        assert len([p for n, p in sup.pids if n == "reaction"]) == 3
        os.kill(sup.children["agent"].pid, signal.SIGKILL)
        with pytest.raises(NodeFailed, match="agent node was killed"):
            wait_until(lambda: sup.poll() and False, 20, "the agent's death")
    finally:
        sup.stop()
        _kill_all(pid for _, pid in sup.pids)
    assert not any(pid_alive(p) for _, p in sup.pids)


def test_a_child_goes_when_its_supervisor_is_killed_with_sigkill(tmp_path):
    # An intermediate process plays `empathic online`: it starts a node-like child (which
    # calls die_with_parent, as `empathic node` does) and is then killed with -9.
    script = textwrap.dedent(f"""
        import sys, time
        from app.live.supervisor import NodeSpec, Supervisor
        child = [sys.executable, "-c", "from app.live.supervisor import die_with_parent;"
                 " die_with_parent(); import time; time.sleep(60)"]
        sup = Supervisor(log=lambda line: None)
        c = sup.start(NodeSpec("x", command=child))
        open({str(tmp_path / "pid")!r}, "w").write(str(c.pid))
        time.sleep(60)
    """)
    parent = subprocess.Popen([PY, "-c", script], cwd=ROOT, start_new_session=True)
    child_pid = None
    try:
        wait_until(
            lambda: (tmp_path / "pid").exists() and (tmp_path / "pid").read_text(), 20, "the child"
        )
        child_pid = int((tmp_path / "pid").read_text())
        time.sleep(0.5)  # let it reach die_with_parent
        assert pid_alive(child_pid)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)
        wait_until(lambda: not pid_alive(child_pid), 5, "the orphan to go")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)
        if child_pid is not None:
            _kill_all([child_pid])


# --- the per-step table (pure) -------------------------------------------------------------


def _step(k: int) -> Step:
    return Step(
        step=k, game_t=0.75 * k, wall=1000.0 + k, action=0, object=None, fallback=False,
        car=(1, 1), heading=0, objects=(), last=False,
    )  # fmt: skip


def _screen(k: int, earnings: float = 0.0, reward: float = 0.0) -> Screen:
    return Screen(step=k, game_t=0.75 * k, reward=reward, earnings=earnings)


def _belief(k: int, events: int, best: int, seq: int | None = None) -> BeliefState:
    p = np.full(6, 0.1)
    p[best] = 0.5
    return BeliefState(
        step=k, events=events, probs=tuple(p), entropy=1.5, map=best, ranking=best, tied=(best,),
        seq=k if seq is None else seq,
    )  # fmt: skip


def test_step_rows_use_the_last_belief_of_their_step_and_carry_one_forward():
    table = StepTable(TRUE_HYPOTHESIS)
    for k in range(4):
        assert table.add_screen(_screen(k, earnings=-1.0 * k, reward=-1.0 * (k > 0))) == []
    assert table.add_step(_step(0)) == []
    assert table.add_belief(_belief(0, 0, 3)) == []  # a later belief for step 0 may come
    assert table.add_belief(_belief(0, 1, 0)) == []
    assert table.add_step(_step(1)) == []
    rows = table.add_belief(_belief(1, 1, 1))  # now step 0 is final, with its last belief
    assert [r["step"] for r in rows] == [0]
    assert rows[0]["events"] == 1 and rows[0]["map"] == 0 and rows[0]["tau"] == 1.0
    table.add_step(_step(2))  # the agent publishes nothing for step 2
    rows = table.add_belief(_belief(3, 2, 5))
    assert [(r["step"], r["belief_step"]) for r in rows] == [(1, 1), (2, 1)]
    assert rows[0]["tau"] == pytest.approx(1 / 3)
    table.add_step(_step(3))
    rows = table.close()
    assert [(r["step"], r["map"], r["tau"]) for r in rows] == [(3, 5, -1.0)]
    assert (rows[0]["reward"], rows[0]["earnings"]) == (-1.0, -3.0)  # the screen's


def test_a_step_row_waits_for_what_the_participant_saw_of_it():
    table = StepTable(TRUE_HYPOTHESIS)
    table.add_step(_step(0))
    table.add_step(_step(1))
    assert table.add_belief(_belief(1, 0, 0)) == []  # step 0's screen has not come
    rows = table.add_screen(_screen(0))
    assert [(r["step"], r["reward"], r["earnings"]) for r in rows] == [(0, 0.0, 0.0)]
    rows = table.close()  # at the end a row is written without it rather than lost
    assert [(r["step"], r["reward"], r["earnings"]) for r in rows] == [(1, None, None)]


def test_true_ranking_comes_from_the_level_rewards():
    from robotaxi.level import load_level

    assert true_hypothesis(load_level("8x8-blank").rewards) == HYPOTHESES[0]
    # other values: the order of the rewards decides; ties: no true ranking
    other = true_hypothesis({"passenger": -3, "road_block": 10, "parked_car": 0})
    assert other.ranking() == ("road_block", "parked_car", "passenger")
    assert true_hypothesis({"passenger": 1, "road_block": 1, "parked_car": 0}) is None


# --- refused inputs: exit 2, before any process starts -------------------------------------


@pytest.fixture
def no_process(monkeypatch):
    """Fail the test if anything tries to start a node process."""

    def refuse(*a, **k):
        raise AssertionError("a process was started")

    monkeypatch.setattr(Supervisor, "start", refuse)


@pytest.mark.parametrize(
    "args, expected",
    [
        (["online", "--source", "replay:{tmp}/missing.csv"], "missing.csv: no such file"),
        (["online", "--source", "bogus"], "unknown source"),
        (["online", "--source", "replay"], "write --source replay:FILE.csv"),
        (["online", "--source", "sim:3"], "takes no argument"),
        # no webcam on the test machines: camera 9 is absent everywhere
        (["online", "--source", "camera:9"], "camera 9: no camera"),
        (["online", "--source", "camera:{tmp}/missing.mp4"], "missing.mp4: no such file"),
        (
            ["online", "--source", "openface:{tmp}/FeatureExtraction"],
            "FeatureExtraction: no such file",
        ),
        (["online", "--source", "openface:/bin/true", "--time-scale", "20"], "use --time-scale 1"),
        (["online", "--prior", "{tmp}/full/old.txt"], "old.txt"),
        (["online", "--model", "{tmp}/missing.pt"], "missing.pt"),
        (["online", "--prior", "{tmp}/missing.json"], "missing.json: no such prior file"),
        (["online", "--level", "no-such-level"], "no-such-level"),
        (["online", "--steps", "100000"], "limit"),
        (["online", "--out", "{tmp}/full"], "not empty; use --force"),
        (["online", "--time-scale", "0"], "--time-scale"),
        (["online", "--time-scale", "-2"], "--time-scale"),
        (["online", "--time-scale", "inf"], "--time-scale"),
        (["online", "--time-scale", "5000"], "--time-scale"),
        (["online", "--restart-reaction", "-1"], "--restart-reaction"),
        (["online", "--wait-for-source"], "only with --source external"),
        (["online", "--session", "bad id!"], "--session"),
        (["node", "game"], "--session"),
        (["node", "game", "--session", "s", "--time-scale", "nan"], "--time-scale"),
        (["node", "nope"], "invalid choice"),
        (["node", "recorder", "--session", "s", "--out", "{tmp}/full"], "not empty"),
    ],
)
def test_bad_input_is_refused_before_anything_starts(
    cli, no_process, monkeypatch, tmp_path, args, expected
):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "old.txt").write_text("keep")
    out = tmp_path / "new"
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    if args[0] == "online" and "--out" not in args:
        args += ["--out", str(out)]
    if args[0] == "online":
        args.append("--headless")
    code, _, err = cli(*args)
    assert code == 2, err
    assert "empathic: error:" in err and expected in err, err
    assert not out.exists()  # nothing was written
    assert [p.name for p in (tmp_path / "full").iterdir()] == ["old.txt"]


def test_without_a_display_online_runs_headless_and_says_so(cli, no_process, monkeypatch, tmp_path):
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER"):
        monkeypatch.delenv(name, raising=False)
    # a later check fails, so nothing starts: what matters is that the window was not demanded
    code, _, err = cli("online", "--steps", "100000", "--out", tmp_path / "new")
    assert code == 2 and "limit" in err, err
    assert "no display" in err and "running headless" in err, err


# --- whole sessions of the real nodes ------------------------------------------------------


def _rrd_series(
    path: Path, prefixes: tuple[str, ...] = ("/metrics/", "/belief/")
) -> dict[str, dict[int, object]]:
    """entity path -> {step: value} of the per-step entities of a session.rrd."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[int, object]] = {}
    for chunk in RrdReader(str(path)).stream():
        entity = chunk.entity_path
        if not entity.startswith(prefixes):
            continue
        batch = chunk.to_record_batch()
        if "step" not in batch.schema.names:
            continue  # the static series names
        value_col = next(
            n for n in batch.schema.names if n.endswith(":scalars") or n.endswith(":values")
        )
        steps = batch.column("step").to_pylist()
        values = batch.column(value_col).to_pylist()
        for s, v in zip(steps, values, strict=True):
            out.setdefault(entity, {})[s] = v
    return out


def _replayed_game(seed: int, actions: list[int]) -> list[tuple[float, str]]:
    """(reward, object) of each step when robotaxi itself plays ``actions`` from the game's
    seed: what the game did, found without the session's files."""
    from robotaxi.env import RobotaxiEnv
    from robotaxi.episode import episode_seeds

    env = RobotaxiEnv("8x8-blank")
    env.reset(episode_seeds(seed)[0])
    out = []
    for a in actions:
        r = env.step(a)
        out.append((float(r.reward), r.picked.key if r.picked is not None else ""))
    return out


def test_a_headless_session_ends_and_its_rrd_equals_its_steps_csv(tmp_path):
    out = tmp_path / "session"
    proc = _start(_online(out, "--source", "sim", "--seed", "3"), tmp_path / "online.log")
    try:
        code = proc.wait(timeout=90)
        log = (tmp_path / "online.log").read_text()
        assert code == 0, log
        for name in (
            "config.json",
            "steps.csv",
            "predictions.jsonl",
            "belief.csv",
            "events.log",
            "session.rrd",
        ):
            assert (out / name).is_file(), name
        config = json.loads((out / "config.json").read_text())
        assert config["session"] == "session" and config["zenoh"]["port"] is None
        (hub,) = config["zenoh"]["listen"]  # a unix socket: no TCP port
        assert hub.startswith("unixsock-stream/") and hub.endswith("/zenoh.sock"), hub
        assert set(config["nodes"]) == {"game", "reaction", "agent"}
        rows = _rows(out / "steps.csv")
        assert list(rows[0]) == list(STEPS_COLUMNS)
        assert [int(r["step"]) for r in rows] == list(range(61))  # the start and 60 steps
        assert all(r["entropy"] != "" for r in rows), "every step has a belief"
        # what the game did, replayed by robotaxi from the seed and the actions applied; and
        # what the agent believed, as its messages said (belief.csv: as received)
        game = _replayed_game(3, [int(r["action"]) for r in rows[1:]])
        beliefs = _rows(out / "belief.csv")
        last_belief = {int(b["step"]): b for b in beliefs}  # the last one of each step
        assert sorted(last_belief) == list(range(61))
        earned = np.cumsum([0.0] + [reward for reward, _ in game])
        series = _rrd_series(out / "session.rrd")
        for entity in ("/metrics/entropy", "/metrics/return", "/metrics/tau"):
            assert sorted(series[entity]) == list(range(61)), entity
        truth = HYPOTHESES[0]
        for r in rows:
            k = int(r["step"])
            if k:
                assert (float(r["reward"]), r["object"]) == game[k - 1], k
            assert float(r["earnings"]) == earned[k]
            assert series["/metrics/return"][k] == [earned[k]]
            b = last_belief[k]
            probs = [float(b[f"p{i}"]) for i in range(6)]
            assert [float(r[f"p{i}"]) for i in range(6)] == probs
            (bars,) = series["/belief/bars"][k]
            assert bars["buffer"] == probs
            for i in range(6):
                assert series[f"/belief/p/h{i}"][k] == [probs[i]]
            assert series["/metrics/entropy"][k] == [float(b["entropy"])]
            tau = kendall_tau(HYPOTHESES[int(b["map"])], truth)
            assert series["/metrics/tau"][k] == [tau] and float(r["tau"]) == tau
        preds = [json.loads(line) for line in (out / "predictions.jsonl").read_text().splitlines()]
        assert preds, "the agent scored events"
        assert len(beliefs) == len(rows) + 1  # lockstep: one per decision and the final one
        events = (out / "events.log").read_text()
        for node in ("game", "reaction", "agent"):
            assert f"started {node} pid=" in events
        assert all(not pid_alive(pid) for pid in _logged_pids(out / "events.log"))
    finally:
        _stop(proc, out)


def test_sigterm_stops_the_session_and_every_node_within_5_s(tmp_path):
    out = tmp_path / "session"
    proc = _start(_online(out, steps=200), tmp_path / "online.log")
    try:
        wait_until(lambda: len(_logged_pids(out / "events.log")) == 3, 60, "three nodes started")
        wait_until(lambda: len(_rows(out / "steps.csv")) >= 5, 60, "the first steps")
        pids = _logged_pids(out / "events.log")
        assert all(pid_alive(p) for p in pids)
        t0 = time.monotonic()
        os.kill(proc.pid, signal.SIGTERM)
        deadline = t0 + 5.0
        while time.monotonic() < deadline and any(pid_alive(p) for p in pids):
            time.sleep(0.05)
        left = {n: p for p, n in pids.items() if pid_alive(p)}
        assert not left, f"alive {time.monotonic() - t0:.1f} s after SIGTERM: {left}\n" + _read(
            out / "events.log"
        )
        proc.wait(timeout=15)  # and the supervisor itself, once it has closed the files
        assert proc.returncode == 130
        assert "interrupted (SIGTERM)" in (out / "events.log").read_text()
        assert len(_rows(out / "steps.csv")) < 201  # it stopped mid-session, and kept the rows
    finally:
        _stop(proc, out)


def test_a_killed_reaction_node_is_restarted_and_the_session_completes(tmp_path):
    out = tmp_path / "session"
    proc = _start(_online(out, steps=160), tmp_path / "online.log")
    try:
        wait_until(lambda: "reaction" in _logged_pids(out / "events.log").values(), 60, "reaction")
        wait_until(lambda: len(_rows(out / "steps.csv")) >= 30, 60, "30 steps")
        (reaction,) = [p for p, n in _logged_pids(out / "events.log").items() if n == "reaction"]
        os.kill(reaction, signal.SIGKILL)
        code = proc.wait(timeout=90)
        assert code == 0, (tmp_path / "online.log").read_text()
        events = (out / "events.log").read_text()
        assert re.search(r"exited reaction pid=\d+ code=-9", events)
        restart = re.search(r"step=(\d+) restart reaction \(1 of 3\)", events)
        assert restart, events
        assert re.search(r"gap: reaction was away from step \d+ to step \d+", events), events
        assert len([n for n in _logged_pids(out / "events.log").values() if n == "reaction"]) == 2
        rows = _rows(out / "steps.csv")
        assert [int(r["step"]) for r in rows] == list(range(161))  # game and agent went on
        preds = [json.loads(line) for line in (out / "predictions.jsonl").read_text().splitlines()]
        after = [p for p in preds if p["step"] > int(restart.group(1)) and p["probs"] is not None]
        assert after, "events after the restart are scored again"
    finally:
        _stop(proc, out)


def test_an_error_in_the_supervisor_still_stops_every_node(cli, tmp_path, monkeypatch):
    from app.live.recorder import SessionRecorder

    def boom(self, nodes, timeout, stop=None):
        raise RuntimeError("boom")  # after the agent and reaction nodes were started

    monkeypatch.setattr(SessionRecorder, "wait_alive", boom)
    out = tmp_path / "session"
    try:
        code, _, err = cli("online", "--headless", "--time-scale", "20", "--out", out)
        assert code == 3 and "internal error: RuntimeError: boom" in err
        pids = _logged_pids(out / "events.log")
        assert sorted(pids.values()) == ["agent", "reaction"]
        assert not any(pid_alive(p) for p in pids)
        assert "stopping agent" in (out / "events.log").read_text()
    finally:
        _kill_all(_logged_pids(out / "events.log"))


def test_nodes_run_alone_and_the_recorder_node_records_them(tmp_path):
    # The multi-machine recipe on one machine: the recorder listens, the nodes connect.
    from app.live.bus import free_loopback_port

    port = free_loopback_port()
    common = ["--session", "alone", "--time-scale", "20"]
    connect = [*common, "--connect", f"tcp/127.0.0.1:{port}"]
    out = tmp_path / "rec"
    cmds = {
        "recorder": ["recorder", *common, "--listen", f"tcp/127.0.0.1:{port}", "--out", out],
        "agent": ["agent", *connect],
        "reaction": ["reaction", *connect],
        "game": ["game", *connect, "--headless", "--steps", "40", "--wait-for", "agent,reaction"],
    }
    procs = {}
    try:
        for name, args in cmds.items():
            if name == "agent":  # the recorder first, so that it sees every step
                wait_until(lambda: "up" in _read(out / "events.log"), 30, "the recorder")
            procs[name] = _start(
                [PY, "-m", "app.cli", "node", *map(str, args)], tmp_path / f"{name}.log"
            )
        for name in ("game", "recorder", "agent", "reaction"):
            assert procs[name].wait(timeout=60) == 0, (tmp_path / f"{name}.log").read_text()
        rows = _rows(out / "steps.csv")
        assert [int(r["step"]) for r in rows] == list(range(41))
        assert all(r["entropy"] != "" for r in rows)
        assert (out / "predictions.jsonl").read_text().strip()
        assert "end of the episode: 40 steps" in (out / "events.log").read_text()
    finally:
        for p in procs.values():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)


def test_a_dead_agent_stops_the_session_with_a_clear_error(tmp_path):
    out = tmp_path / "session"
    proc = _start(_online(out, steps=200), tmp_path / "online.log")
    try:
        wait_until(lambda: len(_logged_pids(out / "events.log")) == 3, 60, "three nodes started")
        wait_until(lambda: len(_rows(out / "steps.csv")) >= 5, 60, "the first steps")
        pids = _logged_pids(out / "events.log")
        (agent,) = [p for p, n in pids.items() if n == "agent"]
        os.kill(agent, signal.SIGKILL)
        assert proc.wait(timeout=20) == 2
        log = (tmp_path / "online.log").read_text()
        assert "empathic: error: the agent node: was killed by a signal" in log, log
        assert not any(pid_alive(p) for p in pids)
    finally:
        _stop(proc, out)


class _Sample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr, self.payload = key, payload


def test_the_recorder_writes_rows_as_they_come_and_counts_garbage(tmp_path):
    from app.live.protocol import Keys, encode
    from app.live.recorder import SessionRecorder
    from robotaxi.level import load_level

    keys = Keys("unit")
    rec = SessionRecorder(tmp_path, "unit", level=load_level("8x8-blank"), viz=None)
    try:
        for k in range(3):
            rec.on_sample(_Sample(keys.screen, encode(_screen(k, earnings=float(k)), "unit")))
            rec.on_sample(_Sample(keys.step, encode(_step(k), "unit")))
            rec.on_sample(_Sample(keys.belief, encode(_belief(k, k, k), "unit")))
        for key in (
            keys.step,
            keys.screen,
            keys.event,
            keys.end,
            keys.action,
            keys.prediction,
            keys.belief,
            keys.frames,
            keys.offset,
            keys.sync,
        ):
            for junk in (b"", b"\xff\xfe", b'{"v": 2, "kind": "step", "step": NaN}', b"[]"):
                rec.on_sample(_Sample(key, junk))
        wait_until(lambda: len(_rows(tmp_path / "steps.csv")) == 2, 10, "rows before the end")
    finally:
        rec.close(drain=0.0)
    rows = _rows(tmp_path / "steps.csv")
    assert [(r["step"], r["map"], r["earnings"]) for r in rows] == [
        ("0", "0", "0.0"),
        ("1", "1", "1.0"),
        ("2", "2", "2.0"),
    ]
    assert rec.decoder.total_dropped() == 40
    assert "drops (recorder):" in (tmp_path / "events.log").read_text()
    assert len(_rows(tmp_path / "belief.csv")) == 3


# --- reproducible sessions -----------------------------------------------------------------


def _burn() -> subprocess.Popen:
    return subprocess.Popen([PY, "-c", "while True: pass"], start_new_session=True)


def test_the_same_seed_gives_the_same_session_at_any_speed_and_under_load(tmp_path):
    """Lockstep: the game waits for the agent, the agent for the frames, and nothing is drawn
    by the clock: at the studies' pace, 3x and 100x beside two busy processes, the same seed
    gives byte for byte the same steps, beliefs and predictions."""
    runs: dict[str, dict[str, object]] = {}
    burners: list[subprocess.Popen] = []
    for name, scale, load in (("x1", 1.0, False), ("x3", 3.0, False), ("x100", 100.0, True)):
        out = tmp_path / name
        if load:
            burners = [_burn(), _burn()]
        proc = _start(_online(out, "--seed", "5", steps=16, time_scale=scale), tmp_path / "log")
        try:
            assert proc.wait(timeout=120) == 0, _read(tmp_path / "log")
        finally:
            _stop(proc, out)
            for b in burners:
                b.kill()
                b.wait(timeout=10)
        runs[name] = reproducible_record(out)
        summary = _read(out / "events.log")
        assert "lockstep, 0 decisions without their sync" in summary
        assert re.search(r"game: 16 steps \(done\).* 0 fallbacks", summary)
    first = runs["x1"]
    assert len(first["steps.csv"]) == 18 and first["predictions"], first  # a header, 17 steps
    assert any(p["probs"] for p in first["predictions"])
    for name in ("x3", "x100"):
        for what in first:
            assert runs[name][what] == first[what], f"{name}: {what} differs from x1"


# --- the truth stays on the participant's side ---------------------------------------------


class _AgentWorld:
    """A stand-in for a session's game and frame source, on its own zenoh listener: it plays
    a recorded agent's inputs back to a real agent node, in their order, waiting for its
    answer wherever the recording says the agent answered; before each step it publishes
    what the participant's screen showed, scrambled - or nothing at all."""

    def __init__(self, session: str, screens) -> None:
        from app.live.bus import BusConfig, Publishers, free_loopback_port, open_session
        from app.live.protocol import Decoder, Keys

        self.keys, self.screens = Keys(session), screens
        self.port = free_loopback_port()
        self.session = open_session(BusConfig(listen=(f"tcp/127.0.0.1:{self.port}",)))
        self.pubs = Publishers(self.session)
        self.decoder = Decoder(session)
        self.got: dict[str, list] = {"action": [], "prediction": [], "belief": []}
        self.cond = threading.Condition()
        self.subs = [
            self.session.declare_subscriber(getattr(self.keys, kind), self._collect(kind))
            for kind in self.got
        ]

    def _collect(self, kind: str):
        def callback(sample) -> None:
            msg = self.decoder.decode(kind, sample.payload.to_bytes())
            with self.cond:
                self.got[kind].append(msg)
                self.cond.notify_all()

        return callback

    def play(self, inputs, timeout: float = 60.0) -> None:
        from app.live.protocol import encode

        deadline = time.monotonic() + timeout
        while not list(self.session.liveliness().get(self.keys.alive("agent"), timeout=1.0)):
            assert time.monotonic() < deadline, "the agent never came up"
        for kind in ("step", "frames", "offset", "sync", "end", "screen"):
            pub = self.pubs.publisher(getattr(self.keys, kind))
            while kind != "screen" and not pub.matching_status.matching:
                assert time.monotonic() < deadline, f"the agent does not subscribe to {kind}"
                time.sleep(0.02)
        for topic, payload, _ in inputs:
            if topic == "decide":  # the recorded agent answered here: so must this one
                step = json.loads(payload)["step"]
                with self.cond:
                    assert self.cond.wait_for(
                        lambda s=step: any(a.step == s + 1 for a in self.got["action"]), timeout
                    ), f"no answer to step {step}"
                continue
            if topic == "step":
                screen = self.screens(json.loads(payload)["step"])
                if screen is not None:
                    self.pubs.put(self.keys.screen, encode(screen, self.keys.session))
            self.pubs.put(getattr(self.keys, topic), payload)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.pubs.close()
        self.session.close()


def test_the_agent_acts_the_same_whatever_the_participants_side_says(tmp_path):
    """A session's agent inputs are played back to a new agent node (same seed and options),
    once with the participant's side scrambled (random rewards and scores published before
    every step) and once without it: both times the agent answers, predicts and believes
    exactly what the session's agent did. It does not read what it is meant to learn."""
    from app.live.input_log import INPUTS_FILE
    from app.live.protocol import Screen
    from app.study.replay import read_input_log

    out = tmp_path / "session"
    proc = _start(
        _online(out, "--seed", "2", "--store", str(tmp_path / "study.db"), steps=40,
                time_scale=50.0),
        tmp_path / "online.log",
    )  # fmt: skip
    try:
        assert proc.wait(timeout=120) == 0, _read(tmp_path / "online.log")
    finally:
        _stop(proc, out)
    inputs = read_input_log(out / INPUTS_FILE)
    assert {t for t, _, _ in inputs} == {"step", "frames", "offset", "sync", "end", "decide"}
    rows = _rows(out / "steps.csv")
    recorded = reproducible_record(out)
    assert any(float(r["reward"]) for r in rows), "the session took objects"
    rng = np.random.default_rng(0)

    def scrambled(k: int) -> Screen:
        reward = float(rng.choice([-5.0, -1.0, 0.0, 6.0]))
        return Screen(step=k, game_t=0.75 * k, reward=reward, earnings=float(rng.normal(0, 50)))

    # the recorded payloads name their session: the new agent joins one of the same id (on a
    # listener of its own), or it would drop them all as another session's
    session = json.loads((out / "config.json").read_text())["session"]
    for name, screens in (("scrambled", scrambled), ("deleted", lambda k: None)):
        world = _AgentWorld(session, screens)
        agent = subprocess.Popen(
            [PY, "-m", "app.cli", "node", "agent", "--session", session, "--seed", "2",
             "--time-scale", "50", "--connect", f"tcp/127.0.0.1:{world.port}",
             "--listen", "tcp/127.0.0.1:0"],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
            start_new_session=True,
        )  # fmt: skip
        try:
            world.play(inputs)
            _, err = agent.communicate(timeout=60)
            assert agent.returncode == 0, err
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(agent.pid, signal.SIGKILL)
            agent.wait(timeout=10)
            world.close()
        with world.cond:
            actions = {a.step: a.action for a in world.got["action"]}
            preds = [p.to_dict() for p in world.got["prediction"]]
            beliefs = list(world.got["belief"])
        assert [actions[int(r["step"])] for r in rows[1:]] == [int(r["action"]) for r in rows[1:]]
        assert [{k: v for k, v in p.items() if "wall" not in k} for p in preds] == recorded[
            "predictions"
        ], name
        columns = recorded["belief.csv"][0]
        assert [[_cell(getattr(b, c) if c != "tied" else b.tied) for c in columns
                 if not c.startswith("p")] + [repr(p) for p in b.probs] for b in beliefs
                ] == recorded["belief.csv"][1:], name  # fmt: skip


def _cell(v) -> str:
    """A belief value as belief.csv writes it."""
    if isinstance(v, tuple):
        return " ".join(map(str, v))
    return repr(v) if isinstance(v, float) else str(v)


# --- the loop learns -----------------------------------------------------------------------


def _final(out: Path) -> tuple[float, float]:
    last = _rows(out / "steps.csv")[-1]
    return float(last["earnings"]), float(last["tau"])


def test_the_loop_learns_from_the_simulated_participant_and_not_from_the_control(tmp_path):
    """Whole lockstep sessions (exact: the same every run, on any machine): a participant
    whose reactions carry the reward beats the control whose reactions carry none. An agent
    that ignored the frames could not."""
    results = {}
    for source in ("sim", "flat"):
        for seed in (0, 2, 3):
            out = tmp_path / f"{source}-{seed}"
            cmd = _online(out, "--source", source, "--seed", str(seed), steps=200,
                          time_scale=1000.0)  # fmt: skip
            proc = _start(cmd, tmp_path / "log")
            try:
                assert proc.wait(timeout=120) == 0, _read(tmp_path / "log")
            finally:
                _stop(proc, out)
            results[source, seed] = _final(out)
    sim = [results["sim", s] for s in (0, 2, 3)]
    flat = [results["flat", s] for s in (0, 2, 3)]
    assert all(ret > 100 and tau == 1.0 for ret, tau in sim), sim  # learned the true ranking
    assert all(ret < 50 and tau < 1.0 for ret, tau in flat), flat  # found nothing to learn
    assert sum(r for r, _ in sim) > sum(r for r, _ in flat) + 300


def test_late_updates_are_counted_in_the_summary_and_the_rrd(tmp_path):
    """A real-time session: predictions that missed decisions are counted in the recorder's
    summary (which the session prints) and drawn in the .rrd as /updates/late*."""
    from app.live.protocol import Keys, Prediction, encode
    from app.live.recorder import SessionRecorder
    from app.live.viz import SessionViz
    from robotaxi.level import load_level

    keys = Keys("late")
    level = load_level("8x8-blank")
    viz = SessionViz("late", tmp_path / "session.rrd", level=level)
    rec = SessionRecorder(tmp_path, "late", level=level, viz=viz)
    late = {3: (0, 0.0), 5: (2, 1.4), 9: (4, 2.9)}
    try:
        for k in range(12):
            rec.on_sample(_Sample(keys.screen, encode(_screen(k), "late")))
            rec.on_sample(_Sample(keys.step, encode(_step(k), "late")))
            if k in late:
                steps, seconds = late[k]
                p = Prediction(step=k, object="passenger", probs=(0.2, 0.3, 0.5), windows=4,
                               late_steps=steps, late_s=seconds, seq=k)  # fmt: skip
                rec.on_sample(_Sample(keys.prediction, encode(p, "late")))
            rec.on_sample(_Sample(keys.belief, encode(_belief(k, k, 0), "late")))
    finally:
        rec.close(drain=0.2)
    s = rec.summary()
    assert (s["late"], s["late_max_steps"], s["late_max_s"]) == (2, 4, 2.9)
    series = _rrd_series(tmp_path / "session.rrd", prefixes=("/updates/",))
    assert [v for _, v in sorted(series["/updates/late"].items())] == [[0.0], [1.0], [2.0]]
    assert sorted(v[0] for v in series["/updates/late_steps"].values()) == [0.0, 2.0, 4.0]


def test_a_replayed_recording_gives_the_same_session_at_any_speed(tmp_path, tiny_dataset):
    """--source replay: a recording follows the game clock too (it starts with the episode):
    lockstep by default, the same session at 3x and 200x."""
    csv_path = tiny_dataset / "P01" / "episode_1" / "frames.csv"
    runs = {}
    for scale in (3.0, 200.0):
        out = tmp_path / f"x{scale:g}"
        cmd = _online(out, "--source", f"replay:{csv_path}", "--seed", "1", steps=24,
                      time_scale=scale)  # fmt: skip
        proc = _start(cmd, tmp_path / "log")
        try:
            assert proc.wait(timeout=120) == 0, _read(tmp_path / "log")
        finally:
            _stop(proc, out)
        assert "lockstep, 0 decisions without their sync" in _read(out / "events.log")
        runs[scale] = reproducible_record(out)
    assert runs[3.0] == runs[200.0]
    assert any(p["probs"] for p in runs[3.0]["predictions"])
