"""Every script in bench/ runs in its quick mode and prints its tables, each under the machine
line (bench/machine.py). A smoke test of the scripts, not of speed: timings are never asserted.

The scripts are found by glob, so a new bench cannot skip this. Each runs as a child process
with a deadline; whatever happens, it and every process it started (live sessions lead their
own process groups) are stopped by PID, and a bench that leaves one running fails.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.live.supervisor import descendants

ROOT = Path(__file__).resolve().parents[1]
BENCHES = sorted((ROOT / "bench").glob("*.py"))
PREFIX = "machine: "  # bench/machine.py's line
TIMEOUT = 120.0  # s per script; the quick runs take 1-15 s each on 2 cores


def _cmdline(pid: int) -> str:
    with contextlib.suppress(OSError):
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    return ""


def _remember(proc: subprocess.Popen, known: dict[int, str]) -> None:
    for pid in descendants(proc.pid):
        known.setdefault(pid, _cmdline(pid))


def _still_running(known: dict[int, str]) -> list[int]:
    """The remembered processes that are still the process we saw (not a recycled PID)."""
    return [pid for pid, line in known.items() if line and _cmdline(pid) == line]


def _stop(proc: subprocess.Popen, known: dict[int, str]) -> None:
    """SIGINT the bench (its own clean-up runs), SIGKILL its group if it lingers, then every
    process it started that is still running."""
    _remember(proc, known)
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    for pid in _still_running(known):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)


def _tables(stdout: str) -> list[list[str]]:
    """The non-blank lines under each machine line, up to the next one."""
    blocks: list[list[str]] = []
    for line in stdout.splitlines():
        if line.startswith(PREFIX):
            blocks.append([])
        elif line.strip() and blocks:
            blocks[-1].append(line)
    return blocks


def test_every_bench_is_found():
    names = {p.name for p in BENCHES}
    assert {"machine.py", "replay.py", "camera.py", "online.py"} <= names


@pytest.mark.parametrize("script", BENCHES, ids=lambda p: p.name)
def test_quick_mode_runs_and_prints_tables(script: Path, tmp_path: Path):
    env = {
        **os.environ,
        "SDL_VIDEODRIVER": "dummy",
        "SDL_AUDIODRIVER": "dummy",
        "PYTHONUNBUFFERED": "1",
        "TMPDIR": str(tmp_path),  # what a bench leaves in temporary folders goes with tmp_path
    }
    out_path, err_path = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    known: dict[int, str] = {}
    leaked: list[str] = []
    with open(out_path, "wb") as out, open(err_path, "wb") as err:
        proc = subprocess.Popen(
            [sys.executable, str(script), "--quick"],
            cwd=ROOT, env=env, stdin=subprocess.DEVNULL, stdout=out, stderr=err,
            start_new_session=True,
        )  # fmt: skip
        try:
            deadline = time.monotonic() + TIMEOUT
            while proc.poll() is None:
                if time.monotonic() > deadline:
                    pytest.fail(f"{script.name} --quick ran past {TIMEOUT:.0f} s")
                _remember(proc, known)
                time.sleep(0.2)
            grace = time.monotonic() + 5.0  # a child may take a moment to go after its parent
            while _still_running(known) and time.monotonic() < grace:
                time.sleep(0.1)
            leaked = [known[pid] for pid in _still_running(known)]
        finally:
            _stop(proc, known)
    stdout = out_path.read_text(errors="replace")
    stderr = err_path.read_text(errors="replace")
    assert proc.returncode == 0, f"exit {proc.returncode}\n{stdout[-2000:]}\n{stderr[-3000:]}"
    assert not leaked, f"{script.name} left processes running: {leaked}"
    tables = _tables(stdout)
    assert tables, f"no line starting {PREFIX!r} (bench/machine.py):\n{stdout[-2000:]}"
    for rows in tables:
        assert len(rows) >= 2, f"a machine line with no header and row under it:\n{stdout}"
    for line in stdout.splitlines():
        if line.startswith(PREFIX):
            assert "AVX2" in line and "AVX-512" in line and "Python" in line, line
