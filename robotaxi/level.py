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
        if self.step_limit < 1:
            raise LevelError(f"level {self.name!r}: step_limit must be >= 1, got {self.step_limit}")
        if self.respawn_delay < 1:
            raise LevelError(
                f"level {self.name!r}: respawn_delay must be >= 1, got {self.respawn_delay}"
            )
        for t in OBJECT_TYPES:
            if t not in self.rewards or t not in self.counts:
                raise LevelError(f"level {self.name!r}: object type {t.key!r} is missing")
            if self.counts[t] < 0:
                raise LevelError(f"level {self.name!r}: {t.key} count must be >= 0")
            if not np.isfinite(self.rewards[t]):
                raise LevelError(f"level {self.name!r}: {t.key} reward must be a finite number")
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

        grid = data["grid"]
        if not isinstance(grid, list) or not grid or not all(isinstance(r, str) for r in grid):
            raise fail("'grid' must be a non-empty list of strings")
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
        try:
            head = start["head"]
            if not (
                isinstance(head, list) and len(head) == 2 and all(isinstance(v, int) for v in head)
            ):
                raise TypeError
            heading = Heading[str(start.get("heading", "N")).upper()]
        except (TypeError, KeyError):
            raise fail('\'start\' must look like {"head": [x, y], "heading": "N|E|S|W"}') from None
        if not (0 <= head[0] < width and 0 <= head[1] < len(grid)):
            raise fail(f"start head {head} is outside the {width}x{len(grid)} grid")

        objects = data["objects"]
        if not isinstance(objects, dict):
            raise fail("'objects' must be an object keyed by object type")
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
            if isinstance(reward, bool) or not isinstance(reward, int | float):
                raise fail(f"objects.{key}.reward must be a number, got {reward!r}")
            if isinstance(count, bool) or not isinstance(count, int):
                raise fail(f"objects.{key}.count must be an integer, got {count!r}")
            rewards[t], counts[t] = float(reward), count
        missing = [t.key for t in OBJECT_TYPES if t not in rewards]
        if missing:
            raise fail(f"'objects' lacks {missing}")

        ints = {}
        for key, default in (("step_limit", 200), ("respawn_delay", 3)):
            value = data.get(key, default)
            if isinstance(value, bool) or not isinstance(value, int):
                raise fail(f"{key!r} must be an integer, got {value!r}")
            ints[key] = value

        level = cls(
            name=str(data.get("name", source)),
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


def load_level(name_or_path: str | Path) -> Level:
    """Load a level by built-in name (e.g. ``8x8-blank``) or from a JSON file path."""
    path = Path(name_or_path)
    if path.suffix == ".json" or path.exists():
        try:
            text = path.read_text()
        except OSError as e:
            raise LevelError(f"{path}: cannot read level file ({e.strerror})") from None
        source = str(path)
    else:
        res = resources.files("robotaxi") / "levels" / f"{name_or_path}.json"
        if not res.is_file():
            known = ", ".join(builtin_levels())
            raise LevelError(f"no level named {str(name_or_path)!r}; built-in levels: {known}")
        text, source = res.read_text(), f"{name_or_path}.json"
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise LevelError(
            f"{source}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})"
        ) from None
    return Level.from_dict(data, source=source)


def builtin_levels() -> list[str]:
    folder = resources.files("robotaxi") / "levels"
    return sorted(
        p.name.removesuffix(".json") for p in folder.iterdir() if p.name.endswith(".json")
    )
