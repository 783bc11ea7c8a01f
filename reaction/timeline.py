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
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

TIMELINE_FORMAT = "empathic-timeline/1"
OBJECT_NAMES: tuple[str, ...] = ("passenger", "road_block", "parked_car")
REWARD_CLASSES: tuple[float, ...] = (-5.0, -1.0, 6.0)
"""Reward values in the mapping network's class order (class 0 = -5, 1 = -1, 2 = +6)."""


class TimelineError(ValueError):
    """A timeline that cannot be used, with the file and the reason."""


def reward_class(reward: float) -> int:
    """The class index of a non-zero reward event."""
    try:
        return REWARD_CLASSES.index(float(reward))
    except ValueError:
        raise ValueError(
            f"reward {reward:g} is not one of the reward classes {REWARD_CLASSES}"
        ) from None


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
        prev = self.start
        for i, s in enumerate(self.steps):
            if not math.isfinite(s.t) or s.t <= prev:
                raise TimelineError(
                    f"{source}: step {i + 1} at t={s.t} is not after the previous one ({prev})"
                )
            if s.object is not None and s.object not in OBJECT_NAMES:
                raise TimelineError(f"{source}: step {i + 1}: unknown object {s.object!r}")
            if not math.isfinite(s.reward):
                raise TimelineError(f"{source}: step {i + 1}: reward must be a number")
            prev = s.t
        for m in self.near_misses:
            if m.object not in OBJECT_NAMES:
                raise TimelineError(f"{source}: near miss at t={m.t}: unknown object {m.object!r}")
        if not math.isfinite(self.clock_offset):
            raise TimelineError(f"{source}: clock_offset must be a number")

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
        return gaps[len(gaps) // 2] if gaps else 0.75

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
        _atomic_write(Path(path), json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def from_dict(cls, data: Any, source: str = "timeline") -> Timeline:
        if not isinstance(data, dict):
            raise TimelineError(f"{source}: expected a JSON object")
        if data.get("format") != TIMELINE_FORMAT:
            raise TimelineError(
                f"{source}: format is {data.get('format')!r}, expected {TIMELINE_FORMAT!r}"
            )
        try:
            steps = [Step(**s) for s in data["steps"]]
            misses = [NearMiss(**m) for m in data.get("near_misses", [])]
            timeline = cls.__new__(cls)
            timeline.steps, timeline.near_misses = steps, misses
            timeline.start = float(data.get("start", 0.0))
            timeline.clock_offset = float(data.get("clock_offset", 0.0))
            timeline.info = dict(data.get("info", {}))
        except (KeyError, TypeError, ValueError) as e:
            raise TimelineError(f"{source}: malformed timeline ({e})") from None
        timeline.validate(source)
        return timeline

    @classmethod
    def load(cls, path: str | Path) -> Timeline:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except OSError as e:
            raise TimelineError(f"{path}: cannot read ({e.strerror})") from None
        except json.JSONDecodeError as e:
            raise TimelineError(f"{path}: not valid JSON (line {e.lineno}: {e.msg})") from None
        return cls.from_dict(data, str(path))


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
