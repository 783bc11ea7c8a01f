"""Outputs that never destroy data.

Every command checks each output path *before* its work starts (``check_output``) and writes it
atomically (``atomic_output`` / ``write_text`` / ``write_bytes``):

- an existing output is replaced only with ``--force``;
- an output may not be one of the command's inputs, nor lie inside an input folder (a
  dataset is never written into);
- an output, when it exists, must be a regular file: symlinks, FIFOs, devices and folders are
  refused, even with ``--force`` (an atomic rename over a symlink would replace the link, over
  a device it would fail after the work is done);
- the parent folder must exist or be creatable;
- a write goes to a hidden temporary file beside the target and is renamed over it only once
  complete, so a failed write leaves the old file and no temporary behind.

Sidecar files (a model's summary, a feature file's config) are named by appending to the main
output's full name (``sidecar(model.pt, "summary.json")`` -> ``model.pt.summary.json``), so
they can never collide with it whatever its suffix.
"""

from __future__ import annotations

import contextlib
import os
import stat
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

from app.errors import CommandError


def sidecar(path: str | os.PathLike[str], tag: str) -> Path:
    """The sidecar of ``path`` called ``tag``: ``<path's name>.<tag>`` beside it."""
    p = Path(path)
    return p.with_name(f"{p.name}.{tag}")


def _same(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and a.samefile(b))
    except OSError:
        return False


def _inside(child: Path, parent: Path) -> bool:
    try:
        return child.resolve().is_relative_to(parent.resolve())
    except OSError:
        return False


def _check_parent(path: Path) -> None:
    parent = path.parent
    while not parent.exists():
        if parent.is_symlink():  # a dangling link on the way
            raise CommandError(path, f"cannot create folder {parent}: a broken symbolic link")
        if parent == parent.parent:
            break
        parent = parent.parent
    if not parent.is_dir():
        raise CommandError(path, f"cannot write here: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CommandError(path, f"cannot write here: folder {parent} is not writable")


def _check_kind(path: Path, what: str) -> None:
    try:
        st = path.lstat()
    except FileNotFoundError:
        return
    except OSError as e:
        raise CommandError(path, f"cannot inspect the {what}: {e.strerror}") from None
    if stat.S_ISLNK(st.st_mode):
        raise CommandError(path, f"the {what} is a symbolic link; refusing to write through it")
    if stat.S_ISDIR(st.st_mode):
        raise CommandError(path, f"the {what} is a folder, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise CommandError(path, f"the {what} is not a regular file (a FIFO, socket or device)")


def check_output(
    path: str | os.PathLike[str],
    *,
    inputs: Iterable[str | os.PathLike[str] | None] = (),
    force: bool = False,
    what: str = "output",
) -> Path:
    """Check that ``path`` may be written as an output file; returns it as a Path.

    Raises :class:`CommandError` naming the path when it is an input (or inside an input
    folder), exists without ``force``, is not a regular file, or cannot be created.
    """
    p = Path(path)
    for src in inputs:
        if src is None:
            continue
        s = Path(src)
        if _same(p, s):
            raise CommandError(p, f"the {what} is also an input ({s}); choose another path")
        if s.is_dir() and _inside(p, s):
            raise CommandError(p, f"the {what} lies inside the input folder {s}; choose another")
    _check_parent(p)
    _check_kind(p, what)
    if p.exists() and not force:
        raise CommandError(p, f"the {what} exists; use --force to replace it")
    return p


def check_output_dir(
    path: str | os.PathLike[str],
    files: Iterable[str] = (),
    *,
    inputs: Iterable[str | os.PathLike[str] | None] = (),
    force: bool = False,
    what: str = "output folder",
) -> Path:
    """Check that a folder may receive a command's output ``files`` (names inside it).

    The folder must be new or empty, unless ``force`` (then only the named files are replaced,
    and each must be a regular file); it may not be, or lie inside, an input folder, and no
    file written may be an input. Symlinks, FIFOs, devices and files are refused as folders.
    """
    p = Path(path)
    if p.is_symlink():
        raise CommandError(p, f"the {what} is a symbolic link; refusing to write through it")
    if p.exists() and not p.is_dir():
        raise CommandError(p, f"the {what} is not a folder")
    inputs = [Path(s) for s in inputs if s is not None]
    for s in inputs:
        if _same(p, s) or (s.is_dir() and _inside(p, s)):
            raise CommandError(p, f"the {what} is (inside) an input ({s}); choose another folder")
    if p.exists() and not force and any(p.iterdir()):
        raise CommandError(p, f"the {what} is not empty; use --force to write into it")
    for name in files:
        check_output(p / name, inputs=inputs, force=force, what=f"output {name}")
    if not p.exists():
        _check_parent(p / "x")
    return p


def _tmp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it over ``path``.

    On any exception the temporary file is removed and ``path`` is left as it was. The target
    is re-checked just before the rename: a symlink, FIFO or device that appeared meanwhile is
    never renamed over.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(p)
    try:
        yield tmp
        if not tmp.exists():
            raise CommandError(p, "nothing was written")
        _check_kind(p, "output")
        os.replace(tmp, p)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_output`)."""
    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically (see :func:`atomic_output`)."""
    write_bytes(path, text.encode("utf-8"))


def open_input(path: str | os.PathLike[str], what: str = "input") -> BinaryIO:
    """Open an input file for reading in binary; raises :class:`CommandError` naming it when it
    is a folder, a FIFO, a socket or a device. It is opened non-blocking and checked by what
    was opened, not by its name, so a FIFO with no writer cannot hang the command. A missing or
    unreadable file raises the OSError, which names it."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    try:
        mode = os.fstat(fd).st_mode
        if stat.S_ISDIR(mode):
            raise CommandError(path, f"the {what} is a folder, not a file")
        if not stat.S_ISREG(mode):
            raise CommandError(path, f"the {what} is not a regular file (a FIFO, socket or device)")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def check_input(path: str | os.PathLike[str], what: str = "input") -> Path:
    """Check up front that ``path`` is a regular, readable file (see :func:`open_input`)."""
    open_input(path, what).close()
    return Path(path)


def read_text_input(path: str | os.PathLike[str], what: str, max_bytes: int = 1_000_000) -> str:
    """A small UTF-8 input file's text (a key script, a list): a regular file (see
    :func:`open_input`), at most ``max_bytes``; else a CommandError naming it."""
    with open_input(path, what) as f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise CommandError(path, f"a {what} is at most {max_bytes:,} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise CommandError(path, f"a {what} is UTF-8 text (byte {e.start} is not)") from None
