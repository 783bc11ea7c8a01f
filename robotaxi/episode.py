"""An episode: the states an agent went through and what each step did."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from robotaxi.level import OBJECT_TYPES, Level, ObjectType
from robotaxi.rules import State, StepResult


@dataclass
class Episode:
    """``states[0]`` is the start; ``states[i + 1]`` follows ``steps[i]``."""

    level: Level
    states: list[State]
    steps: list[StepResult] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)  # where it came from, agent modes, ...

    def __post_init__(self) -> None:
        if len(self.states) != len(self.steps) + 1:
            raise ValueError(
                f"an episode needs one more state than steps, got {len(self.states)} states"
                f" and {len(self.steps)} steps"
            )

    @classmethod
    def start(cls, level: Level, initial: State, **info: Any) -> Episode:
        return cls(level, [initial], [], dict(info))

    def append(self, result: StepResult) -> None:
        self.steps.append(result)
        self.states.append(result.state)

    def __len__(self) -> int:
        return len(self.steps)

    @property
    def actions(self) -> list[int]:
        return [s.action for s in self.steps]

    @property
    def rewards(self) -> list[float]:
        return [s.reward for s in self.steps]

    @property
    def score(self) -> float:
        return float(sum(self.rewards))

    def pickups(self) -> dict[ObjectType, int]:
        counts = dict.fromkeys(OBJECT_TYPES, 0)
        for s in self.steps:
            if s.picked is not None:
                counts[s.picked] += 1
        return counts


def rollout(env, agent, seed: int | None = None, max_steps: int | None = None) -> Episode:
    """Play one episode without a view, as fast as it computes.

    ``env`` is a :class:`robotaxi.env.RobotaxiEnv`, ``agent`` anything with reset/act."""
    state = env.reset(seed)
    agent.reset(seed)
    episode = Episode.start(env.level, state, seed=seed, agent=type(agent).__name__)
    limit = env.level.step_limit if max_steps is None else min(max_steps, env.level.step_limit)
    for _ in range(limit):
        result = env.step(agent.act(state))
        episode.append(result)
        state = result.state
    return episode
