"""Participants' data is the experimenter's alone: what a session, a collection, an export or a
face extraction writes is 0700 (folders) and 0600 (files) whatever the shell's umask, and a
default session on one machine opens no TCP or UDP socket at all (its nodes meet on a unix
socket inside the private run folder)."""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def _under_umask(umask: int, argv: list[str], **kw) -> subprocess.CompletedProcess:
    cmd = f"umask {umask:03o}; exec {shlex.join([PY, '-m', 'app.cli', *map(str, argv)])}"
    return subprocess.run(
        ["sh", "-c", cmd], cwd=ROOT, capture_output=True, text=True, timeout=300, **kw
    )


def _modes(root: Path) -> dict[str, str]:
    """Every folder and file under ``root`` (itself included): its permission bits."""
    out = {".": oct(root.stat().st_mode & 0o777)}
    for p in sorted(root.rglob("*")):
        out[str(p.relative_to(root))] = oct(p.lstat().st_mode & 0o777)
    return out


def _not_private(root: Path) -> dict[str, str]:
    wrong = {}
    for name, mode in _modes(root).items():
        p = root / name
        want = "0o700" if p.is_dir() else "0o600"
        if mode != want:
            wrong[name] = mode
    return wrong


@pytest.mark.parametrize("umask", [0o022, 0o000])
def test_everything_one_session_writes_is_private(tmp_path, umask):
    root = tmp_path / "lab"
    out, store = root / "runs" / "s1", root / "study" / "online.db"
    done = _under_umask(
        umask,
        ["online", "--headless", "--steps", "30", "--time-scale", "100", "--out", out,
         "--store", store],
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    written = _modes(root)
    # what a session writes, all of it: the checked list is not empty by accident
    for name in ("runs/s1/steps.csv", "runs/s1/session.rrd", "runs/s1/agent_inputs.bin",
                 "runs/s1/events.log", "runs/s1/config.json", "study/online.db"):  # fmt: skip
        assert name in written, sorted(written)
    assert not (out / "zenoh.sock").exists()  # the hub's socket goes with the session
    assert _not_private(root) == {}, written


def test_a_collection_its_export_and_a_face_extraction_are_private(tmp_path):
    pytest.importorskip("skimage", reason="the test video needs scikit-image (the test extra)")
    from reaction.face.synthetic import SyntheticConfig, make_test_video

    root = tmp_path / "lab"
    store = root / "study" / "stage1.db"
    done = _under_umask(
        0o000,
        ["collect", "--participant", "P01", "--store", store, "--headless", "--time-scale",
         "50", "--source", "sim", "--steps", "20", "--practice-steps", "5"],
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    video = tmp_path / "face.mp4"  # an input, outside the checked folder
    make_test_video(video, config=SyntheticConfig(script=(("neutral", 0.5), ("smile", 0.5))))
    # a participant who consents to keeping the raw video: the store keeps it beside itself
    done = _under_umask(
        0o000,
        ["collect", "--participant", "P02", "--store", store, "--headless", "--time-scale",
         "2", "--source", f"camera:{video}", "--episodes", "1", "--steps", "3",
         "--practice-steps", "0", "--consent-video"],
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    done = _under_umask(0o000, ["export", store, root / "dataset"])
    assert done.returncode == 0, done.stderr
    done = _under_umask(
        0o000,
        ["face", "extract", video, "--out", root / "face" / "frames.csv", "--preview",
         root / "face" / "preview", "--preview-every", "5"],
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    written = _modes(root)
    assert any(n.startswith("dataset/") and n.endswith(".csv") for n in written), written
    assert any(n.startswith("face/preview/") for n in written), written
    assert any(".videos/P02/" in n for n in written), written  # the raw video
    assert _not_private(root) == {}, written


# --- no TCP or UDP socket ------------------------------------------------------------------


def _children(pid: int) -> set[int]:
    """``pid`` and all its descendants now."""
    parents: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                stat = (d / "stat").read_text()
                parents[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    tree, grew = {pid}, True
    while grew:
        new = {c for c, p in parents.items() if p in tree} - tree
        tree |= new
        grew = bool(new)
    return tree


def _socket_inodes(pid: int) -> set[int]:
    out = set()
    with contextlib.suppress(OSError):
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            with contextlib.suppress(OSError):
                target = os.readlink(fd)
                if target.startswith("socket:["):
                    out.add(int(target[8:-1]))
    return out


def _inet_inodes() -> dict[int, str]:
    """The inode of every TCP, UDP and raw socket of this network namespace, with its table."""
    out = {}
    for table in ("tcp", "tcp6", "udp", "udp6", "raw", "raw6"):
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
                fields = line.split()
                out[int(fields[9])] = f"{table} {fields[1]}"
    return out


def _unix_inodes() -> dict[int, str]:
    out = {}
    for line in Path("/proc/net/unix").read_text().splitlines()[1:]:
        fields = line.split()
        out[int(fields[6])] = fields[7] if len(fields) > 7 else ""
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads Linux's /proc")
def test_a_default_session_opens_no_tcp_or_udp_socket(tmp_path):
    out = tmp_path / "s"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [PY, "-m", "app.cli", "online", "--headless", "--steps", "60", "--time-scale", "10",
         "--out", str(out)],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    seen_procs, inet, unix_paths = 0, {}, set()
    try:
        while proc.poll() is None:
            pids = _children(proc.pid)
            sockets = set().union(*map(_socket_inodes, pids))
            tables, unix = _inet_inodes(), _unix_inodes()
            inet.update({i: tables[i] for i in sockets if i in tables})
            unix_paths |= {unix[i] for i in sockets if i in unix}
            seen_procs = max(seen_procs, len(pids))
            time.sleep(0.2)
        assert proc.returncode == 0, proc.stderr.read()
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    assert seen_procs >= 4, "the session and its three nodes were looked at"
    assert str(out.resolve() / "zenoh.sock") in unix_paths, unix_paths  # they met there
    assert inet == {}, f"TCP/UDP sockets of the session: {inet}"


def _listening(inodes: set[int]) -> list[str]:
    """The local addresses of the listening TCP sockets among ``inodes``."""
    out = []
    for table in ("tcp", "tcp6"):
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
                f = line.split()
                if f[3] == "0A" and int(f[9]) in inodes:
                    host, port = f[1].split(":")
                    out.append(f"{table}:{host}:{int(port, 16)}")
    return out


LOOPBACK_HEX = ("0100007F", "00000000000000000000000001000000")  # 127.0.0.1 and ::1


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads Linux's /proc")
def test_the_served_rerun_viewer_listens_on_loopback_only(tmp_path):
    out = tmp_path / "s"
    log = tmp_path / "online.log"
    with open(log, "w") as sink:
        proc = subprocess.Popen(
            [PY, "-m", "app.cli", "online", "--headless", "--serve", "--steps", "20",
             "--time-scale", "50", "--out", str(out)],
            cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"}, stdout=sink,
            stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
    pids: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while "the viewer stays at" not in log.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.2)
        pids = _children(proc.pid)
        listening = _listening(set().union(*map(_socket_inodes, pids)))
        assert len(listening) >= 2, listening  # the viewer's gRPC and web ports
        assert all(a.split(":")[1] in LOOPBACK_HEX for a in listening), listening
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        for pid in pids - {proc.pid}:  # the viewer, had it outlived the session
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def test_a_run_folder_too_deep_for_a_unix_socket_gets_a_private_one_and_removes_it(tmp_path):
    out = tmp_path / ("a-long-folder-name-" * 5) / "run"
    done = _under_umask(
        0o022, ["online", "--headless", "--steps", "10", "--time-scale", "100", "--out", out]
    )
    assert done.returncode == 0, done.stderr
    (hub,) = json.loads((out / "config.json").read_text())["zenoh"]["listen"]
    socket = Path(hub.removeprefix("unixsock-stream/"))
    assert socket.name == "zenoh.sock" and socket.parent != out.resolve(), hub
    assert len(os.fsencode(socket)) <= 100
    assert not socket.parent.exists(), "the private folder went with the session"
    assert _not_private(out) == {}
