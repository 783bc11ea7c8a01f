"""A search's storage (``empathic search --storage``): a SQLite file is an output like any
other, and an existing one is resumed only when it is a search's (Optuna's)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

from app.errors import CommandError
from app.outputs import check_output

SQLITE_MAGIC = b"SQLite format 3\x00"


OPTUNA_TABLES = {"studies", "version_info"}  # an Optuna storage has these


def sqlite_file(url: str) -> Path | None:
    """The database file of a SQLite URL (SQLAlchemy's ``sqlite:///relative`` or
    ``sqlite:////absolute``); None for another database or an in-memory one."""
    scheme, sep, rest = url.partition("://")
    if not sep or scheme.split("+")[0].lower() != "sqlite" or not rest.startswith("/"):
        return None
    name = rest[1:].split("?")[0]
    return None if name in ("", ":memory:") else Path(name)


def check_storage(
    storage: str, *, dataset: Path, split: Path | None, out: Path, explicit: bool
) -> None:
    """A SQLite storage is an output like any other (it is written): not an input, nor inside
    one, not a link, FIFO or device, not a file of the search folder. An existing one is
    resumed, so it may exist - when it is a search storage (Optuna's), or an empty file."""
    path = sqlite_file(storage)
    if path is None:  # a server's database (postgresql://...): nothing on this disk to check
        return
    what = "search storage"
    check_output(path, inputs=[dataset, split], force=True, what=what)
    for other in (out / "best_params.json", out / "split.json"):
        if path.resolve() == other.resolve():
            raise CommandError(path, f"the {what} would be overwritten by {other}; choose another")
    if explicit and not path.parent.is_dir():  # SQLite creates the file, never its folder
        raise CommandError(
            path, f"cannot open the study storage: folder {path.parent} does not exist"
        )
    if not path.exists() or path.stat().st_size == 0:
        return
    with open(path, "rb") as f:  # a regular file (checked above): reading cannot block
        magic = f.read(len(SQLITE_MAGIC))
    if magic != SQLITE_MAGIC:
        raise CommandError(path, f"the {what} exists and is not a SQLite database; not touching it")
    try:
        con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
        try:
            tables = {
                r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")
            }
        finally:
            con.close()
    except sqlite3.Error as e:
        raise CommandError(path, f"the {what} cannot be read ({e})") from None
    if tables and not tables >= OPTUNA_TABLES:
        raise CommandError(
            path,
            f"the {what} is another program's SQLite database, not a search's; not touching it",
        )
