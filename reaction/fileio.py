"""Writing the project's files so that a failure never leaves half a file or destroys one.

One rule for every writer in ``reaction/`` (datasets, timelines, OpenFace CSVs, feature
configs, model files): the bytes go to a hidden temporary file beside the target, which is
renamed over it once complete; an existing target that is not a regular file is refused,
also when it appears while writing.
"""

from __future__ import annotations

import errno
import os
import stat
import tempfile
from pathlib import Path


def refuse_non_regular(path: Path) -> None:
    """FileExistsError (naming ``path``) if it exists and is not a regular file."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISREG(st.st_mode):
        kind = (
            "a symbolic link"
            if stat.S_ISLNK(st.st_mode)
            else "a folder"
            if stat.S_ISDIR(st.st_mode)
            else "not a regular file"
        )
        raise FileExistsError(errno.EEXIST, f"{kind}; refusing to replace it", str(path))


def current_umask() -> int:
    """The process's umask (read by setting it and setting it back)."""
    umask = os.umask(0o077)
    os.umask(umask)
    return umask


def write_atomically(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file beside it, renamed over it once
    complete: a crash never leaves half a file, a failure leaves the old file and no temporary.

    An existing ``path`` that is not a regular file (a symbolic link, FIFO, device, folder) is
    refused with FileExistsError, also when it appears while writing: renaming over a link
    would replace the link, not write where it points."""
    target = Path(path)
    refuse_non_regular(target)
    # mkstemp makes the file 0600: give it the mode a plain open() would under this umask (or
    # the old file's, never wider than the umask allows).
    umask = current_umask()
    mode = (target.stat().st_mode & 0o777 if target.exists() else 0o666) & ~umask
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        refuse_non_regular(target)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
