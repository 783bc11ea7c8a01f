"""Levels: the static part of a Robotaxi world, loaded from JSON data files.

A level file looks like this (``#`` is wall, ``.`` is road; x grows right, y grows down)::

    {
      "name": "8x8-blank",
      "grid": ["########", "#......#", ..., "########"],
      "start": {"head": [4, 3], "heading": "N"},
      "objects": {
        "passenger":  {"reward": 6,  "count": 2},
        "road_block": {"reward": -1, "count": 2},
        "parked_car": {"reward": -5, "count": 2}
      },
      "step_limit": 200,
      "respawn_delay": 3
    }
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
import stat
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

Cell = tuple[int, int]
"""A grid cell as (x, y), y growing downward."""


class ObjectType(enum.IntEnum):
    """Object kinds; the values are the digits the original game wrote in its records."""

    PASSENGER = 1
    ROAD_BLOCK = 2
    PARKED_CAR = 3

    @property
    def key(self) -> str:
        """The name used in level files and on the command line."""
        return self.name.lower()

    @classmethod
    def from_key(cls, key: str) -> ObjectType:
        try:
            return cls[key.strip().upper()]
        except KeyError:
            names = ", ".join(t.key for t in cls)
            raise ValueError(f"unknown object type {key!r} (expected one of: {names})") from None


OBJECT_TYPES: tuple[ObjectType, ...] = tuple(ObjectType)


class Heading(enum.IntEnum):
    """Absolute directions, in the order the relative actions turn through."""

    N = 0
    E = 1
    S = 2
    W = 3

    @property
    def delta(self) -> Cell:
        return _DELTAS[self]

    @classmethod
    def from_delta(cls, delta: tuple[int, int]) -> Heading:
        for heading, d in _DELTAS.items():
            if d == tuple(delta):
                return heading
        raise ValueError(f"{delta!r} is not a unit direction")

    def turned(self, action: int) -> Heading:
        """The heading after a relative action (0 keep, 1 left, 2 right)."""
        return Heading((self + (0, -1, 1)[action]) % 4)

    @property
    def opposite(self) -> Heading:
        return Heading((self + 2) % 4)


_DELTAS: dict[Heading, Cell] = {
    Heading.N: (0, -1),
    Heading.E: (1, 0),
    Heading.S: (0, 1),
    Heading.W: (-1, 0),
}


class LevelError(ValueError):
    """A level file or level description that cannot be used, with the reason."""


MAX_LEVEL_BYTES = 1 << 20
"""A level file is a few hundred bytes; anything over 1 MiB is refused unread."""
MAX_SIDE = 100
"""The largest grid side accepted (the planner's table and the window grow with the area)."""
MAX_STEP_LIMIT = 100_000
MAX_ABS_REWARD = 1e6
"""Rewards beyond this would make the planner's discounted sums meaningless."""


@dataclass(frozen=True, eq=False)
class Level:
    """Everything about a world that does not change during an episode."""

    name: str
    walls: np.ndarray  # bool, shape (height, width), indexed [y, x]
    start_head: Cell
    start_heading: Heading
    rewards: Mapping[ObjectType, float]
    counts: Mapping[ObjectType, int]
    step_limit: int = 200
    respawn_delay: int = 3

    @property
    def width(self) -> int:
        return int(self.walls.shape[1])

    @property
    def height(self) -> int:
        return int(self.walls.shape[0])

    def is_wall(self, cell: Cell) -> bool:
        x, y = cell
        if not (0 <= x < self.width and 0 <= y < self.height):
            return True  # outside the grid behaves like wall
        return bool(self.walls[y, x])

    @cached_property
    def road_cells(self) -> tuple[Cell, ...]:
        """Drivable cells in row-major order (the order random placement draws from)."""
        ys, xs = np.nonzero(~self.walls)
        return tuple((int(x), int(y)) for y, x in zip(ys, xs, strict=True))

    @property
    def start_body(self) -> Cell:
        dx, dy = self.start_heading.delta
        return (self.start_head[0] - dx, self.start_head[1] - dy)

    def replace(self, **changes: Any) -> Level:
        """A copy with some fields changed (validated again)."""
        if "rewards" in changes:
            changes["rewards"] = {**self.rewards, **changes["rewards"]}
        level = dataclasses.replace(self, **changes)
        level.validate()
        return level

    def validate(self) -> None:
        """Raise LevelError naming the first problem found."""
        if self.walls.ndim != 2 or self.walls.shape[0] < 3 or self.walls.shape[1] < 3:
            raise LevelError(f"level {self.name!r}: the grid must be at least 3x3")
        if self.is_wall(self.start_head):
            raise LevelError(f"level {self.name!r}: start head {self.start_head} is on a wall")
        if self.is_wall(self.start_body):
            raise LevelError(
                f"level {self.name!r}: the cell behind the start head {self.start_body} is a wall"
                " (the car needs a free cell behind it)"
            )
        if max(self.walls.shape) > MAX_SIDE:
            raise LevelError(
                f"level {self.name!r}: the grid is {self.width}x{self.height}; at most"
                f" {MAX_SIDE} cells a side are supported"
            )
        if not 1 <= self.step_limit <= MAX_STEP_LIMIT:
            raise LevelError(
                f"level {self.name!r}: step_limit must be in 1..{MAX_STEP_LIMIT},"
                f" got {self.step_limit}"
            )
        if self.respawn_delay < 1:
            raise LevelError(
                f"level {self.name!r}: respawn_delay must be >= 1, got {self.respawn_delay}"
            )
        for t in OBJECT_TYPES:
            if t not in self.rewards or t not in self.counts:
                raise LevelError(f"level {self.name!r}: object type {t.key!r} is missing")
            if self.counts[t] < 0:
                raise LevelError(f"level {self.name!r}: {t.key} count must be >= 0")
            if not (np.isfinite(self.rewards[t]) and abs(self.rewards[t]) <= MAX_ABS_REWARD):
                raise LevelError(
                    f"level {self.name!r}: {t.key} reward must be a finite number of at most"
                    f" {MAX_ABS_REWARD:g} in size, got {self.rewards[t]!r}"
                )
        free = len(self.road_cells) - 2  # head and body take two cells
        if sum(self.counts.values()) > free:
            raise LevelError(
                f"level {self.name!r}: {sum(self.counts.values())} objects do not fit in"
                f" {free} free road cells"
            )

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "grid": ["".join("#" if w else "." for w in row) for row in self.walls],
            "start": {"head": list(self.start_head), "heading": self.start_heading.name},
            "objects": {
                t.key: {"reward": self.rewards[t], "count": self.counts[t]} for t in OBJECT_TYPES
            },
            "step_limit": self.step_limit,
            "respawn_delay": self.respawn_delay,
        }

    @classmethod
    def from_dict(cls, data: Any, source: str = "level") -> Level:
        """Build and validate a level from parsed JSON; errors name ``source``."""

        def fail(msg: str) -> LevelError:
            return LevelError(f"{source}: {msg}")

        if not isinstance(data, dict):
            raise fail("expected a JSON object at the top level")
        for key in ("grid", "start", "objects"):
            if key not in data:
                raise fail(f"missing required key {key!r}")
        unknown = set(data) - {"name", "grid", "start", "objects", "step_limit", "respawn_delay"}
        if unknown:
            raise fail(f"unknown key(s) {sorted(unknown)}")

        name = data.get("name", Path(source).stem[:200] or "level")
        if not isinstance(name, str) or not 0 < len(name) <= 200:
            raise fail(f"'name' must be a string of 1 to 200 characters, got {_show(name)}")

        grid = data["grid"]
        if not isinstance(grid, list) or not grid or not all(isinstance(r, str) for r in grid):
            raise fail(f"'grid' must be a non-empty list of strings, got {_show(grid)}")
        if len(grid) > MAX_SIDE or max(len(r) for r in grid) > MAX_SIDE:
            raise fail(f"the grid may have at most {MAX_SIDE} rows of at most {MAX_SIDE} cells")
        width = len(grid[0])
        for y, row in enumerate(grid):
            if len(row) != width:
                raise fail(f"grid row {y} has {len(row)} cells, expected {width}")
            bad = set(row) - {"#", "."}
            if bad:
                raise fail(
                    f"grid row {y} has unknown cell character(s) {sorted(bad)} (use # and .)"
                )
        walls = np.array([[c == "#" for c in row] for row in grid], dtype=bool)

        start = data["start"]
        shape = '\'start\' must look like {"head": [x, y], "heading": "N|E|S|W"}'
        if not isinstance(start, dict) or set(start) - {"head", "heading"} or "head" not in start:
            raise fail(f"{shape}, got {_show(start)}")
        head, heading_name = start["head"], start.get("heading", "N")
        if not (isinstance(head, list) and len(head) == 2 and all(_is_int(v) for v in head)):
            raise fail(f"{shape}; 'head' must be two integers, got {_show(head)}")
        if not isinstance(heading_name, str) or heading_name.upper() not in Heading.__members__:
            raise fail(f"{shape}; 'heading' must be N, E, S or W, got {_show(heading_name)}")
        heading = Heading[heading_name.upper()]
        if not (0 <= head[0] < width and 0 <= head[1] < len(grid)):
            raise fail(f"start head {head} is outside the {width}x{len(grid)} grid")

        objects = data["objects"]
        if not isinstance(objects, dict):
            raise fail(f"'objects' must be an object keyed by object type, got {_show(objects)}")
        rewards: dict[ObjectType, float] = {}
        counts: dict[ObjectType, int] = {}
        for key, spec in objects.items():
            try:
                t = ObjectType.from_key(key)
            except ValueError as e:
                raise fail(str(e)) from None
            if not isinstance(spec, dict) or set(spec) - {"reward", "count"}:
                raise fail(f'objects.{key} must be {{"reward": number, "count": integer}}')
            reward, count = spec.get("reward"), spec.get("count", 2)
            if not _is_number(reward) or abs(reward) > MAX_ABS_REWARD:
                raise fail(
                    f"objects.{key}.reward must be a number of at most {MAX_ABS_REWARD:g} in"
                    f" size, got {_show(reward)}"
                )
            if not _is_int(count) or not 0 <= count <= MAX_SIDE * MAX_SIDE:
                raise fail(f"objects.{key}.count must be an integer >= 0, got {_show(count)}")
            rewards[t], counts[t] = float(reward), count
        missing = [t.key for t in OBJECT_TYPES if t not in rewards]
        if missing:
            raise fail(f"'objects' lacks {missing}")

        ints = {}
        for key, default in (("step_limit", 200), ("respawn_delay", 3)):
            value = data.get(key, default)
            if not _is_int(value) or not 1 <= value <= MAX_STEP_LIMIT:
                raise fail(f"{key!r} must be an integer in 1..{MAX_STEP_LIMIT}, got {_show(value)}")
            ints[key] = value

        level = cls(
            name=name,
            walls=walls,
            start_head=(head[0], head[1]),
            start_heading=heading,
            rewards=rewards,
            counts=counts,
            **ints,
        )
        try:
            level.validate()
        except LevelError as e:
            raise fail(str(e)) from None
        return level


def level_file(name_or_path: str | Path) -> Path | None:
    """The file a level spec names, or None for a built-in level's name: how
    :func:`load_level` tells them apart (and what a command counts as an input file)."""
    path = Path(name_or_path)
    if path.suffix == ".json" or path.exists() or os.sep in str(name_or_path):
        return path
    return None


def load_level(name_or_path: str | Path) -> Level:
    """Load a level by built-in name (e.g. ``8x8-blank``) or from a JSON file path.

    Any problem - a missing or unreadable file, bytes that are not UTF-8 JSON, JSON nested too
    deeply, NaN or Infinity, a field of the wrong type - is a :class:`LevelError` whose message
    starts with the file."""
    path = level_file(name_or_path)
    if path is not None:
        return Level.from_dict(read_level_json(path), source=str(path))
    name = str(name_or_path)
    res = resources.files("robotaxi") / "levels" / f"{name}.json"
    if not name or not res.is_file():
        known = ", ".join(builtin_levels())
        raise LevelError(f"{name}: no level file or built-in level of that name; built-in: {known}")
    return Level.from_dict(_parse_json(res.read_bytes(), f"{name}.json"), source=f"{name}.json")


def read_level_json(path: str | Path) -> Any:
    """The parsed JSON of a level file, read carefully (see :func:`read_bounded`); every way
    the bytes can be bad is a :class:`LevelError` naming the file."""
    path = Path(path)
    return _parse_json(read_bounded(path, MAX_LEVEL_BYTES, LevelError, "level file"), str(path))


def read_bounded(path: Path, limit: int, error: type[ValueError], what: str) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes; anything else raises ``error``
    naming the file. A FIFO or a device is refused without blocking or reading (it is opened
    non-blocking and checked by what was opened, not by its name)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except IsADirectoryError:
        raise error(f"{path}: a folder, not a {what}") from None
    except OSError as e:
        raise error(f"{path}: cannot read the {what} ({e.strerror or e})") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise error(f"{path}: a folder, not a {what}")
        if not stat.S_ISREG(st.st_mode):
            raise error(f"{path}: not a regular file (a FIFO, socket or device)")
        if st.st_size > limit:
            raise error(f"{path}: {st.st_size} bytes is too large for a {what} (at most {limit})")
        with open(fd, "rb", closefd=False) as f:
            data = f.read(limit + 1)
    except OSError as e:
        raise error(f"{path}: cannot read the {what} ({e.strerror or e})") from None
    finally:
        os.close(fd)
    if len(data) > limit:  # it grew while being read
        raise error(f"{path}: too large for a {what} (over {limit} bytes)")
    return data


def _parse_json(data: bytes, source: str) -> Any:
    try:
        text = data.decode("utf-8-sig")  # a byte-order mark some editors write is fine
    except UnicodeDecodeError as e:
        raise LevelError(f"{source}: not UTF-8 text (byte {e.start})") from None

    def refuse_constant(name: str) -> Any:
        raise LevelError(f"{source}: {name} is not a valid number in a level file")

    try:
        return json.loads(text, parse_constant=refuse_constant)
    except json.JSONDecodeError as e:
        raise LevelError(
            f"{source}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})"
        ) from None
    except RecursionError:
        raise LevelError(f"{source}: the JSON is nested too deeply") from None
    except LevelError:
        raise
    except ValueError as e:  # e.g. an integer literal with thousands of digits
        raise LevelError(f"{source}: not a usable JSON value ({e})") from None


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:  # an int too large for a float
        return False


def _show(v: Any) -> str:
    """A short description of a JSON value for an error message."""
    try:
        text = repr(v)
    except ValueError:  # an int too long to print
        return "a very large integer"
    return text if len(text) <= 40 else f"{type(v).__name__} {text[:30]}..."


def builtin_levels() -> list[str]:
    folder = resources.files("robotaxi") / "levels"
    return sorted(
        p.name.removesuffix(".json") for p in folder.iterdir() if p.name.endswith(".json")
    )
