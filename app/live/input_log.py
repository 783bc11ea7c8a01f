"""The agent node's input log (``--record-inputs``, ``agent_inputs.bin`` in a session folder):
every message the agent consumed, in the order it consumed them - what ``empathic replay``
(:func:`app.study.replay.read_input_log`) needs to reproduce a session's beliefs exactly.
The format's one home: the writer here, the reader in the study's replay."""

from __future__ import annotations

import struct
import time
from pathlib import Path
from typing import BinaryIO

INPUTS_FILE = "agent_inputs.bin"
"""The agent node's input log in a session folder (``--record-inputs``)."""

INPUTS_MAGIC = b"EMPI"

INPUTS_VERSION = 2  # 2: protocol version 2's messages, with the lockstep decisions marked

INPUTS_HEADER = struct.Struct("<4sH")  # magic, version

RECORD = struct.Struct("<BId")  # topic code, payload length, arrival wall time

TOPICS: tuple[str, ...] = ("step", "event", "frames", "offset", "end", "sync", "decide")
"""The topics of the log; ``decide`` (payload ``{"step": k}``) marks where a lockstep agent
answered step ``k``, which it does once the frame source's sync has come."""

CODE_OF_TOPIC = {t: i + 1 for i, t in enumerate(TOPICS)}

TOPIC_OF_CODE = {i + 1: t for i, t in enumerate(TOPICS)}


class InputLog:
    """Appends the messages an agent consumed to a file, in its order: one ``write`` per
    message on an unbuffered file, so a killed agent leaves every message it had consumed
    (the kernel holds what was written). Layout: ``EMPI``, version (uint16), then per message
    topic code (uint8), payload length (uint32), wall time (float64), the raw payload."""

    def __init__(self, path: str | Path, *, replace: bool = False) -> None:
        self.path = Path(path)
        self._f: BinaryIO | None = _open_new_log(self.path, replace)
        self._f.write(INPUTS_HEADER.pack(INPUTS_MAGIC, INPUTS_VERSION))
        self.count = 0

    def __call__(self, topic: str, payload: bytes, wall: float | None = None) -> None:
        if self._f is None:
            return
        wall = time.time() if wall is None else wall
        self._f.write(RECORD.pack(CODE_OF_TOPIC[topic], len(payload), wall) + bytes(payload))
        self.count += 1

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def _open_new_log(path: Path, replace: bool) -> BinaryIO:
    """A growing log cannot be written atomically: it is created new instead (O_EXCL, which
    also refuses any symlink, dangling or not, a FIFO and a device). ``replace``: an existing
    regular file (only that) is removed first. Raises CommandError naming the file."""
    import os

    from app.errors import CommandError
    from app.outputs import check_output

    if replace:
        check_output(path, force=True, what="input log")  # a regular file, if anything
        path.unlink(missing_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags, 0o644)
    except FileExistsError:
        if path.is_symlink() or (path.exists() and not path.is_file()):
            raise CommandError(
                path, "the input log is a symbolic link, FIFO or device; refusing to write it"
            ) from None
        raise CommandError(path, "the input log exists; use --force to replace it") from None
    except OSError as e:
        raise CommandError(path, f"cannot create the input log ({e.strerror})") from None
    return os.fdopen(fd, "wb", buffering=0)
