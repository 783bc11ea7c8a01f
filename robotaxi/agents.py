"""Agents that drive the taxi. Each one maps a state to a relative action (0 keep, 1 left, 2 right).

All agents share a tiny interface: ``reset(seed)`` at the start of an episode and
``act(state) -> action`` at every step. Randomness comes from the seed given to ``reset``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal, Protocol

import numpy as np

from robotaxi.level import OBJECT_TYPES, Heading, Level, ObjectType
from robotaxi.planner import GAMMA, Plan, solve
from robotaxi.rules import KEEP, State, relative_action

Rewards = Mapping[ObjectType, float]
Ranking = tuple[ObjectType, ObjectType, ObjectType]
"""Object types from most to least rewarding.

The game names a ranking by its objects only; it keeps no numbered list of the six. The one
indexed order is the belief's (``belief.HYPOTHESES``), and ``app.bridges.rankings`` converts between
the two by object name.
"""

REWARD_CLASSES: tuple[float, float, float] = (6.0, -1.0, -5.0)
"""The reward values a ranking assigns, from the best-ranked object to the worst."""

TRUE_RANKING: Ranking = (ObjectType.PASSENGER, ObjectType.ROAD_BLOCK, ObjectType.PARKED_CAR)
"""The study's true ranking; the mixed behaviour policy keeps it for its non-favoured objects.
A learning agent must not start from it (see :class:`RankingAgent`)."""


def ranking_rewards(
    ranking: Ranking, values: tuple[float, float, float] = REWARD_CLASSES
) -> Rewards:
    """The reward assignment a ranking stands for: +6 to its first object, -1, -5 to the rest."""
    if sorted(ranking) != sorted(OBJECT_TYPES):
        raise ValueError(f"a ranking must order each object type once, got {ranking!r}")
    return dict(zip(ranking, values, strict=True))


class Agent(Protocol):
    def reset(self, seed: int | None = None) -> None: ...

    def act(self, state: State) -> int: ...


class PlannerAgent:
    """Acts optimally on the current map for a given reward assignment.

    Plans again only when the map changes (objects taken or spawned): the plan covers
    every (cell, heading), so moving alone needs no new plan.
    """

    def __init__(self, level: Level, rewards: Rewards, gamma: float = GAMMA) -> None:
        missing = [t.key for t in OBJECT_TYPES if t not in rewards]
        if missing:
            raise ValueError(f"rewards lack object type(s) {missing}")
        self.level, self.rewards, self.gamma = level, dict(rewards), gamma
        self._plan: Plan | None = None
        self._objects: dict | None = None

    def reset(self, seed: int | None = None) -> None:
        self._plan = self._objects = None

    def plan(self, state: State) -> Plan:
        if self._plan is None or state.objects != self._objects:
            self._plan = solve(self.level, state.objects, self.rewards, self.gamma)
            self._objects = dict(state.objects)
        return self._plan

    def act(self, state: State) -> int:
        return self.plan(state).action(state.head, state.heading)


class RankingAgent(PlannerAgent):
    """Plans for one of the 6 rankings, which the caller always names.

    There is no default ranking: a learner starts from its prior's MAP with ties broken
    fairly (``belief.choose_ranking(prior, rng)``, converted by ``app.bridges.rankings``), never
    from the true ranking, and calls :meth:`set_ranking` with its current choice before every step.
    """

    def __init__(self, level: Level, ranking: Ranking, gamma: float = GAMMA) -> None:
        super().__init__(level, ranking_rewards(ranking), gamma)
        self.ranking = ranking

    def set_ranking(self, ranking: Ranking) -> None:
        if ranking != self.ranking:
            self.ranking = ranking
            self.rewards = dict(ranking_rewards(ranking))
            self._plan = None


def mixed_mode_rewards(favoured: ObjectType) -> Rewards:
    """The reward assignment of one "pseudo-optimal" planner of the mixed agent: +6 on the
    favoured type, and the other two keep their true order (-1 then -5)."""
    rest = [t for t in TRUE_RANKING if t != favoured]
    return ranking_rewards((favoured, *rest))  # type: ignore[arg-type]


class MixedAgent:
    """The stage-1 behaviour policy: three pseudo-optimal planners, one favouring each object
    type. One is drawn uniformly at the start; then at every step, with probability
    ``switch_prob``:

    - ``"switch"`` (default, matches the recorded episodes: ~10% mode changes per step):
      change to one of the two other planners, uniformly;
    - ``"redraw"`` (the thesis's wording): redraw uniformly among all three, possibly the same.
    """

    def __init__(
        self,
        level: Level,
        switch_prob: float = 0.1,
        rule: Literal["switch", "redraw"] = "switch",
        gamma: float = GAMMA,
    ) -> None:
        if not 0.0 <= switch_prob <= 1.0:
            raise ValueError(f"switch_prob must be in [0, 1], got {switch_prob}")
        if rule not in ("switch", "redraw"):
            raise ValueError(f"rule must be 'switch' or 'redraw', got {rule!r}")
        self.switch_prob, self.rule = switch_prob, rule
        self.planners = [PlannerAgent(level, mixed_mode_rewards(t), gamma) for t in OBJECT_TYPES]
        self.mode = 0
        self._first = True  # no switch before the first action
        self._rng = np.random.default_rng()

    def reset(self, seed: int | None = None) -> None:
        self._rng = np.random.default_rng(seed)
        for p in self.planners:
            p.reset()
        self.mode = int(self._rng.integers(3))
        self._first = True

    def act(self, state: State) -> int:
        if not self._first and self._rng.random() < self.switch_prob:
            if self.rule == "switch":
                self.mode = (self.mode + 1 + int(self._rng.integers(2))) % 3
            else:
                self.mode = int(self._rng.integers(3))
        self._first = False
        return self.planners[self.mode].act(state)


class RandomAgent:
    """Uniformly random relative actions."""

    def __init__(self) -> None:
        self._rng = np.random.default_rng()

    def reset(self, seed: int | None = None) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, state: State) -> int:
        return int(self._rng.integers(3))


class HumanAgent:
    """A person at the keyboard: arrow keys name absolute directions.

    The view feeds key presses in with :meth:`press`; :meth:`act` turns the latest one into a
    relative action at the next step (the opposite of the current heading counts as keep, and
    so does no key at all). Kept free of pygame so the mapping is testable on its own.
    """

    def __init__(self) -> None:
        self._pending: Heading | None = None

    def reset(self, seed: int | None = None) -> None:
        self._pending = None

    def press(self, direction: Heading) -> None:
        self._pending = direction

    def act(self, state: State) -> int:
        direction, self._pending = self._pending, None
        return KEEP if direction is None else relative_action(state.heading, direction)
