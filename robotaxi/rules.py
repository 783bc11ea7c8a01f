"""The Robotaxi rules as pure functions: motion with wall bounce, pickups and respawn.

Nothing here owns randomness: where an object must be placed, the caller passes a
``place(object_type, empty_cells) -> cell`` function. The environment passes a seeded RNG;
the legacy-record verifier passes the cells it reads from the next recorded grid.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from robotaxi.level import OBJECT_TYPES, Cell, Heading, Level, ObjectType

KEEP, LEFT, RIGHT = 0, 1, 2
ACTIONS: tuple[int, int, int] = (KEEP, LEFT, RIGHT)
ACTION_NAMES: tuple[str, str, str] = ("keep", "left", "right")

# Codes of a grid snapshot; the same digits the original game wrote in its .record files.
EMPTY, HEAD, BODY, WALL = 0, 4, 5, 6

Place = Callable[[ObjectType, Sequence[Cell]], Cell]
"""Chooses the cell for a new object among the empty cells (row-major order)."""


class SpawnError(RuntimeError):
    """Raised by a ``place`` function that cannot (or will not) place an object."""


@dataclass(frozen=True)
class State:
    """Everything that changes during an episode. Treat as immutable."""

    t: int  # steps taken so far
    head: Cell
    body: Cell  # the cell the head came from: the car's one-cell body
    heading: Heading  # the direction of the last move
    objects: Mapping[Cell, ObjectType]
    spawn_counters: tuple[int, ...] = field(default=(0, 0, 0))  # one per ObjectType

    def count(self, object_type: ObjectType) -> int:
        return sum(1 for t in self.objects.values() if t == object_type)

    def grid(self, level: Level) -> np.ndarray:
        """A (height, width) int8 snapshot with the record digits (0 empty ... 6 wall)."""
        g = np.where(level.walls, WALL, EMPTY).astype(np.int8)
        for (x, y), t in self.objects.items():
            g[y, x] = int(t)
        g[self.body[1], self.body[0]] = BODY
        g[self.head[1], self.head[0]] = HEAD
        return g


@dataclass(frozen=True)
class StepResult:
    """What one step did: everything an observer of the game needs."""

    state: State  # the state after the step
    action: int
    reward: float
    picked: ObjectType | None  # the object type taken in this step, if any
    bounced: bool  # the car hit a wall and was redirected (shown on screen as a turn)
    spawned: tuple[tuple[ObjectType, Cell], ...]  # objects that appeared at the start of the step
    truncated: bool  # the step limit is reached; Robotaxi episodes never end otherwise


def move(level: Level, head: Cell, heading: Heading, action: int) -> tuple[Cell, Heading, bool]:
    """Where a relative action takes the car: (new head, new heading, bounced).

    Bounce rule of the original game: when the cell ahead (after turning) is wall, the car is
    redirected and moves one cell in the new direction within the same step.
    """
    if action not in ACTIONS:
        raise ValueError(f"action must be 0 (keep), 1 (left) or 2 (right), got {action!r}")
    wanted = heading.turned(action)
    ahead = _step(head, wanted)
    if not level.is_wall(ahead):
        return ahead, wanted, False
    for direction in _bounce_candidates(level, head, heading, wanted):
        nxt = _step(head, direction)
        if not level.is_wall(nxt):
            return nxt, direction, True
    return head, wanted, True  # walled in on every side: stay (impossible on a valid level)


def _step(cell: Cell, heading: Heading) -> Cell:
    dx, dy = heading.delta
    return (cell[0] + dx, cell[1] + dy)


def _bounce_candidates(
    level: Level, head: Cell, previous: Heading, wanted: Heading
) -> tuple[Heading, ...]:
    was_horizontal = previous in (Heading.E, Heading.W)
    if wanted in (Heading.N, Heading.S):
        if was_horizontal:  # turned north/south into a wall: carry on east/west
            first: tuple[Heading, ...] = (previous, Heading.S, Heading.N)
        else:  # drove straight into a top/bottom wall: go towards the wider side
            east_first = head[0] < level.width / 2
            first = (Heading.E, Heading.W) if east_first else (Heading.W, Heading.E)
    else:
        if not was_horizontal:  # turned east/west into a wall: carry on north/south
            first = (previous, Heading.E, Heading.W)
        else:  # drove straight into a side wall
            south_first = head[1] < level.height / 2
            first = (Heading.S, Heading.N) if south_first else (Heading.N, Heading.S)
    # Not in the original (it never needs them on a bordered open grid): the remaining
    # directions, so that a corridor dead end turns the car around instead of trapping it.
    rest = tuple(h for h in (wanted.opposite, previous.opposite) if h not in first)
    return first + rest


def initial_state(level: Level, place: Place) -> State:
    """The start state: the car at the level's start, objects placed by ``place``."""
    objects: dict[Cell, ObjectType] = {}
    head, body = level.start_head, level.start_body
    for t in OBJECT_TYPES:
        for _ in range(level.counts[t]):
            cell = place(t, _empty_cells(level, objects, head, body))
            objects[cell] = t
    return State(0, head, body, level.start_heading, objects, (0,) * len(OBJECT_TYPES))


def _empty_cells(
    level: Level, objects: Mapping[Cell, ObjectType], head: Cell, body: Cell
) -> list[Cell]:
    return [c for c in level.road_cells if c not in objects and c != head and c != body]


def next_spawn_counters(level: Level, state: State) -> tuple[int, ...]:
    """The respawn counters after the start of the next step: +1 for a type below its count,
    0 for a full one. The counter is not reset by the spawn that refills a type, only at the
    start of a step that finds the type full: so a type taken twice in a row is refilled 3
    steps after the first pickup and again on the very next step."""
    return tuple(
        c + 1 if state.count(t) < level.counts[t] else 0
        for t, c in zip(OBJECT_TYPES, state.spawn_counters, strict=True)
    )


def transition(level: Level, state: State, action: int, place: Place) -> StepResult:
    """Apply one step of the rules: respawn, then move, then pickup."""
    objects = dict(state.objects)
    counters = next_spawn_counters(level, state)
    spawned: list[tuple[ObjectType, Cell]] = []
    # Respawn, before the move: one object per type whose counter has reached the delay.
    for t, counter in zip(OBJECT_TYPES, counters, strict=True):
        if counter >= level.respawn_delay and state.count(t) < level.counts[t]:
            empty = _empty_cells(level, objects, state.head, state.body)
            if empty:
                cell = place(t, empty)
                objects[cell] = t
                spawned.append((t, cell))

    head, heading, bounced = move(level, state.head, state.heading, action)
    picked = objects.pop(head, None)
    reward = float(level.rewards[picked]) if picked is not None else 0.0
    t = state.t + 1
    new_state = State(t, head, state.head, heading, objects, counters)
    return StepResult(
        state=new_state,
        action=action,
        reward=reward,
        picked=picked,
        bounced=bounced,
        spawned=tuple(spawned),
        truncated=t >= level.step_limit,
    )


def relative_action(heading: Heading, target: Heading) -> int:
    """The relative action that turns ``heading`` towards ``target`` (opposite = keep)."""
    diff = (int(target) - int(heading)) % 4
    return {0: KEEP, 1: RIGHT, 2: KEEP, 3: LEFT}[diff]
