"""Reading the project's small JSON files (configs, timelines, dataset indexes, model
summaries) so that no byte sequence can crash a command: every failure is a
:class:`JSONFileError` naming the file and what is wrong with it."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Any

MAX_JSON_BYTES = 64 * 1024 * 1024  # no file of ours comes near; a bigger one is not ours


class JSONFileError(ValueError):
    """A JSON file that cannot be read: ``str`` is ``"<file>: <what>"``."""


def read_json(
    path: str | os.PathLike[str], what: str = "JSON file", max_bytes: int = MAX_JSON_BYTES
) -> Any:
    """The parsed content of a UTF-8 JSON file.

    Refuses (with :class:`JSONFileError`): a missing or unreadable file, one larger than
    ``max_bytes``, bytes that are not UTF-8, text that is not JSON (with line and column),
    nesting too deep for the parser, NaN/Infinity literals (not JSON, and never a value
    any of our files may hold), a key given twice in one object (which value counts would
    be a guess), and anything but a regular file (a FIFO would block).
    """
    p = Path(path)
    try:
        if p.is_dir():
            raise JSONFileError(f"{p}: the {what} is a folder, not a file")
        info = p.stat()
        if not stat.S_ISREG(info.st_mode):  # a FIFO would block the read for ever
            raise JSONFileError(f"{p}: the {what} is not a regular file (a FIFO, socket or device)")
        size = info.st_size
        if size > max_bytes:
            raise JSONFileError(f"{p}: the {what} is {size:,} bytes (at most {max_bytes:,})")
        raw = p.read_bytes()[: max_bytes + 1]
    except FileNotFoundError:
        raise JSONFileError(f"{p}: no such {what}") from None
    except OSError as e:
        raise JSONFileError(f"{p}: cannot read the {what}: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise JSONFileError(f"{p}: the {what} is not UTF-8 text (byte {e.start})") from None
    return parse_json(text, f"{p}", what)


def _no_constants(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON value")


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"the key {key!r} appears twice in one object")
        out[key] = value
    return out


def parse_json(text: str, source: str, what: str = "JSON file") -> Any:
    """``json.loads`` with every failure as a :class:`JSONFileError` naming ``source``."""
    try:
        return json.loads(text, parse_constant=_no_constants, object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as e:
        raise JSONFileError(
            f"{source}: the {what} is not valid JSON: {e.msg} (line {e.lineno}, column {e.colno})"
        ) from None
    except RecursionError:
        raise JSONFileError(f"{source}: the {what} is nested too deeply") from None
    except ValueError as e:
        raise JSONFileError(f"{source}: the {what} is not valid JSON: {e}") from None
