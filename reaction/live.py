"""Following an OpenFace CSV while OpenFace is still writing it.

``FeatureExtraction -device 0 -of file.csv`` appends one row per webcam frame as it goes. The
file may not exist yet when we start, its header may arrive in pieces, and its last line is
usually incomplete. :func:`tail_openface` waits for the file, buffers partial lines and yields
one :class:`~reaction.schema.Frame` per complete row, parsed by the same
:class:`~reaction.openface.OpenFaceParser` as :func:`~reaction.openface.read_openface`.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from typing import BinaryIO

from reaction.openface import OpenFaceError, OpenFaceParser, decode_line
from reaction.schema import Frame

__all__ = ["tail_openface"]

_CHUNK = 1 << 20  # bytes per read: bounds memory when we start on a long file


def tail_openface(
    path: str | os.PathLike[str],
    poll_interval: float = 0.05,
    timeout: float | None = None,
    stop: threading.Event | None = None,
) -> Iterator[Frame]:
    """Yield the frames of an OpenFace CSV as they are appended, in file order.

    Waits for the file to appear and for its header line to be complete; then yields one Frame
    per complete data row (a partial last line waits for its newline). Values, NaN masking and
    errors (OpenFaceError naming file, line and column) are those of ``read_openface``.

    Stops when ``stop`` is set, or when ``timeout`` seconds pass without a new byte: then a last
    line without a newline is taken as the file's final row, as ``read_openface`` would. If the
    file or a complete header has not appeared by then, raises TimeoutError. ``timeout=None``
    waits forever. Raises OpenFaceError if the file shrinks (overwritten by a new run).
    """
    source = str(path)
    f: BinaryIO | None = None
    parser: OpenFaceParser | None = None
    pending = b""  # the incomplete last line
    offset = 0  # bytes consumed so far
    lineno = 0  # the last complete line handed to the parser
    last_progress = time.monotonic()

    def stopped() -> bool:
        return stop is not None and stop.is_set()

    try:
        while not stopped():
            if f is None:
                try:
                    f = open(path, "rb")  # noqa: SIM115 - kept open across polls
                    last_progress = time.monotonic()  # the file appearing is progress
                except FileNotFoundError:
                    pass
            chunk = b""
            if f is not None:
                size = os.fstat(f.fileno()).st_size
                if size < offset:
                    raise OpenFaceError(
                        source,
                        lineno + 1,
                        f"the file shrank from {offset} to "
                        f"{size} bytes while being read (overwritten by a new "
                        "OpenFace run?)",
                    )
                chunk = f.read(_CHUNK)
            if chunk:
                offset += len(chunk)
                *complete, pending = (pending + chunk).split(b"\n")
                for raw in complete:
                    lineno += 1
                    text = decode_line(raw, source, lineno)
                    if parser is None:
                        parser = OpenFaceParser(text, source, lineno)
                        continue
                    row = parser.parse_line(text, lineno)
                    if row is not None:
                        if stopped():
                            return
                        yield parser.to_frame(row)
                # Counted after the yields, so a slow consumer never looks like a silent file.
                last_progress = time.monotonic()
                continue  # there may be more: read again before sleeping
            if timeout is not None and time.monotonic() - last_progress >= timeout:
                if parser is None:
                    what = "did not appear" if f is None else "has no complete OpenFace header line"
                    raise TimeoutError(f"{source}: the file {what} within {timeout:g} s")
                if pending:  # no newline is coming: the final row of a finished file
                    lineno += 1
                    row = parser.parse_line(decode_line(pending, source, lineno), lineno)
                    if row is not None:
                        yield parser.to_frame(row)
                return
            if stop is not None:
                stop.wait(poll_interval)  # wakes at once when stop is set
            else:
                time.sleep(poll_interval)
    finally:
        if f is not None:
            f.close()
