"""What a participant saw, and when: the episode timeline of the stage-1 dataset.

A timeline knows nothing of the game's internals: steps with the time their outcome appeared
on screen, the action, the reward and the object taken, plus "near misses" (the taxi passing
right by an object without taking it). Times are on the game clock; the camera clock of the
frame stream is ``game time + clock_offset``.

File form (``timeline.json``)::

    {"format": "empathic-timeline/1", "start": 0.0, "clock_offset": 1.25,
     "steps": [{"t": 0.79, "action": 0, "reward": 0, "object": null, "bounced": false}, ...],
     "near_misses": [{"t": 5.1, "object": "parked_car"}, ...],
     "info": {"level": "8x8-blank", "agent": "mixed", "seed": 3}}
"""

from __future__ import annotations

import itertools
import json
import math
import numbers
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from reaction.fileio import write_atomically
from reaction.jsonfile import JSONFileError, read_json

TIMELINE_FORMAT = "empathic-timeline/1"

FALLBACK_STEP_PERIOD = 0.75
"""The step period assumed for a timeline of one step, which shows none: the studies' pace,
``robotaxi.timing.STUDY_STEP_PERIOD`` (this package knows nothing of the game, so a test keeps
the two equal)."""
OBJECT_NAMES: tuple[str, ...] = ("passenger", "road_block", "parked_car")
REWARD_CLASSES: tuple[float, ...] = (-5.0, -1.0, 6.0)
"""Reward values in the mapping network's class order (class 0 = -5, 1 = -1, 2 = +6)."""


class TimelineError(ValueError):
    """A timeline that cannot be used, with the file and the reason."""


MAX_SECONDS = 1e7
"""Largest time (and clock offset) accepted, in seconds (~4 months): both clocks count from the
start of a session, so anything larger is a corrupt or misread value."""


def reward_class(reward: float) -> int:
    """The class index of a non-zero reward event."""
    try:
        return REWARD_CLASSES.index(float(reward))
    except ValueError:
        raise TimelineError(
            f"reward {reward:g} is not one of the reward classes {REWARD_CLASSES}"
        ) from None


def _kind(value: Any) -> str:
    return {bool: "true/false", str: "a string", list: "a list", dict: "an object"}.get(
        type(value), "null" if value is None else type(value).__name__
    )


def _number_problem(value: Any) -> str | None:
    """Why ``value`` is not a usable time or amount (None if it is)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return f"must be a number, got {_kind(value)}"
    try:
        v = float(value)
    except OverflowError:  # a JSON integer with hundreds of digits
        return "is too large"
    if not math.isfinite(v):
        return f"must be a finite number, got {v}"
    if abs(v) > MAX_SECONDS:
        return f"{v:g} is too large (at most {MAX_SECONDS:g} in magnitude)"
    return None


@dataclass(frozen=True)
class Step:
    t: float  # game-clock seconds when the step's outcome (new state, reward) appeared
    reward: float = 0.0
    object: str | None = None  # the object type taken in this step
    action: int | None = None
    bounced: bool = False


@dataclass(frozen=True)
class NearMiss:
    t: float
    object: str


@dataclass(frozen=True)
class Event:
    """A reward event: a step whose reward was not zero."""

    step: int  # 0-based index into Timeline.steps
    t: float  # game clock
    end: float  # when the next step's outcome appeared (the event's step interval ends)
    reward: float
    object: str | None

    @property
    def label(self) -> int:
        return reward_class(self.reward)


@dataclass
class Timeline:
    steps: list[Step]
    start: float = 0.0  # game-clock time the start state appeared
    clock_offset: float = 0.0  # camera time = game time + clock_offset
    near_misses: list[NearMiss] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self, source: str = "timeline") -> None:
        """Raise TimelineError (naming ``source``) unless every field has a usable value."""

        def check(value: Any, what: str) -> None:
            problem = _number_problem(value)
            if problem:
                raise TimelineError(f"{source}: {what} {problem}")

        check(self.start, "start")
        check(self.clock_offset, "clock_offset")
        prev = self.start
        for i, s in enumerate(self.steps):
            check(s.t, f"step {i + 1}: t")
            check(s.reward, f"step {i + 1}: reward")
            if s.t <= prev:
                raise TimelineError(
                    f"{source}: step {i + 1} at t={s.t} is not after the previous one ({prev})"
                )
            if s.object is not None and s.object not in OBJECT_NAMES:
                raise TimelineError(f"{source}: step {i + 1}: unknown object {s.object!r}")
            if s.action is not None and (
                isinstance(s.action, bool) or not isinstance(s.action, numbers.Integral)
            ):
                raise TimelineError(
                    f"{source}: step {i + 1}: action must be an integer or null,"
                    f" got {_kind(s.action)}"
                )
            if not isinstance(s.bounced, bool):
                raise TimelineError(
                    f"{source}: step {i + 1}: bounced must be true or false, got {_kind(s.bounced)}"
                )
            prev = s.t
        for i, m in enumerate(self.near_misses):
            check(m.t, f"near miss {i + 1}: t")
            if m.object not in OBJECT_NAMES:
                raise TimelineError(f"{source}: near miss at t={m.t}: unknown object {m.object!r}")
        if not isinstance(self.info, dict):
            raise TimelineError(f"{source}: info must be an object, got {_kind(self.info)}")

    @property
    def end(self) -> float:
        """When the last step's outcome stopped being the newest (one typical step later)."""
        if not self.steps:
            return self.start
        return self.steps[-1].t + self.typical_period

    @property
    def typical_period(self) -> float:
        times = [self.start] + [s.t for s in self.steps]
        gaps = sorted(b - a for a, b in itertools.pairwise(times))
        return gaps[len(gaps) // 2] if gaps else FALLBACK_STEP_PERIOD

    def events(self) -> list[Event]:
        out = []
        for i, s in enumerate(self.steps):
            if s.reward != 0:
                end = self.steps[i + 1].t if i + 1 < len(self.steps) else self.end
                out.append(Event(i, s.t, end, s.reward, s.object))
        return out

    @property
    def score(self) -> float:
        return float(sum(s.reward for s in self.steps))

    # --- files ---

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": TIMELINE_FORMAT,
            "start": self.start,
            "clock_offset": self.clock_offset,
            "steps": [asdict(s) for s in self.steps],
            "near_misses": [asdict(m) for m in self.near_misses],
            "info": self.info,
        }

    def save(self, path: str | Path) -> None:
        """Write ``timeline.json`` atomically (never through a symbolic link)."""
        write_atomically(Path(path), (json.dumps(self.to_dict(), indent=1) + "\n").encode())

    @classmethod
    def from_dict(cls, data: Any, source: str = "timeline") -> Timeline:
        """A timeline from its file form, checked field by field (see docs/dataset.md):
        ``clock_offset`` and ``steps`` are required, unknown keys are refused (a misspelt key
        must not silently become a default), and every reward must be 0 or a reward class."""
        if not isinstance(data, dict):
            raise TimelineError(f"{source}: expected a JSON object, got {_kind(data)}")
        if data.get("format") != TIMELINE_FORMAT:
            raise TimelineError(
                f"{source}: format is {data.get('format')!r}, expected {TIMELINE_FORMAT!r}"
            )
        _known_keys(data, _TIMELINE_KEYS, source, "timeline")
        for key in ("clock_offset", "steps"):
            if key not in data:
                raise TimelineError(
                    f"{source}: {key!r} is missing"
                    + (
                        " (camera time = game time + clock_offset: it must be given, a wrong"
                        " one shifts every label)"
                        if key == "clock_offset"
                        else ""
                    )
                )
        steps_data, misses_data = data["steps"], data.get("near_misses", [])
        for key, value in (("steps", steps_data), ("near_misses", misses_data)):
            if not isinstance(value, list):
                raise TimelineError(f"{source}: {key} must be a list, got {_kind(value)}")
        steps = []
        for i, s in enumerate(steps_data):
            where = f"step {i + 1}"
            if not isinstance(s, dict):
                raise TimelineError(f"{source}: {where} must be an object, got {_kind(s)}")
            _known_keys(s, _STEP_KEYS, source, where)
            if "t" not in s:
                raise TimelineError(f"{source}: {where}: 't' is missing")
            if s.get("object") is not None and not isinstance(s["object"], str):
                raise TimelineError(
                    f"{source}: {where}: object must be a name or null, got {_kind(s['object'])}"
                )
            reward = s.get("reward", 0.0)
            if _number_problem(reward) is None and reward != 0 and reward not in REWARD_CLASSES:
                raise TimelineError(
                    f"{source}: {where}: reward {reward:g} is not 0 or one of the reward"
                    f" classes {', '.join(f'{r:+g}' for r in REWARD_CLASSES)}"
                )
            steps.append(Step(**s))
        misses = []
        for i, m in enumerate(misses_data):
            where = f"near miss {i + 1}"
            if not isinstance(m, dict):
                raise TimelineError(f"{source}: {where} must be an object, got {_kind(m)}")
            _known_keys(m, _MISS_KEYS, source, where)
            if "t" not in m or "object" not in m:
                raise TimelineError(f"{source}: {where}: needs 't' and 'object'")
            misses.append(NearMiss(**m))
        timeline = cls.__new__(cls)
        timeline.steps, timeline.near_misses = steps, misses
        timeline.start = data.get("start", 0.0)
        timeline.clock_offset = data["clock_offset"]
        timeline.info = data.get("info", {})
        timeline.validate(source)
        timeline.start, timeline.clock_offset = float(timeline.start), float(timeline.clock_offset)
        return timeline

    @classmethod
    def load(cls, path: str | Path) -> Timeline:
        path = Path(path)
        try:
            data = read_json(path, "timeline")
        except JSONFileError as e:
            raise TimelineError(str(e)) from None
        return cls.from_dict(data, str(path))


_TIMELINE_KEYS = frozenset({"format", "start", "clock_offset", "steps", "near_misses", "info"})
_STEP_KEYS = frozenset({"t", "reward", "object", "action", "bounced"})
_MISS_KEYS = frozenset({"t", "object"})


def _known_keys(data: dict[str, Any], known: frozenset[str], source: str, where: str) -> None:
    unknown = sorted(set(data) - known)
    if unknown:
        raise TimelineError(
            f"{source}: {where}: unknown key(s) {', '.join(map(repr, unknown))}"
            f" (known: {', '.join(sorted(known))})"
        )
