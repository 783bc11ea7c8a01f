"""The one conversion between the belief's hypotheses and the game's rankings.

``belief.HYPOTHESES`` is the only indexed order of the six rankings: belief index i is
``HYPOTHESES[i]`` everywhere. The game (``robotaxi``) knows a ranking only as a tuple of its
``ObjectType`` members, best to worst, and its reward table as ``{ObjectType: reward}``. Objects
cross over by NAME: ``ObjectType``'s integer values are 1..3 while the belief's object indices
are 0..2, so reading one as the other would shift every object by one.
"""

from __future__ import annotations

import numpy as np

from belief import HYPOTHESES, N_HYPOTHESES, Hypothesis
from robotaxi.agents import Ranking, RankingAgent, Rewards
from robotaxi.level import Level, ObjectType
from robotaxi.planner import GAMMA

HypothesisLike = Hypothesis | int
"""A hypothesis, or its index in ``belief.HYPOTHESES``."""


def hypothesis(h: HypothesisLike) -> Hypothesis:
    """``h`` itself, or ``HYPOTHESES[h]`` for a belief index 0..5."""
    if isinstance(h, Hypothesis):
        return h
    is_int = isinstance(h, (int, np.integer)) and not isinstance(h, (bool, np.bool_))
    if is_int and 0 <= int(h) < N_HYPOTHESES:
        return HYPOTHESES[int(h)]
    raise ValueError(f"expected a Hypothesis or a belief index 0..{N_HYPOTHESES - 1}; got {h!r}")


def game_ranking(h: HypothesisLike) -> Ranking:
    """The game's ranking (object types best to worst) for a hypothesis or belief index."""
    return tuple(ObjectType.from_key(name) for name in hypothesis(h).ranking())  # type: ignore[return-value]


def reward_table(h: HypothesisLike) -> Rewards:
    """``{ObjectType: reward}`` for a hypothesis or belief index: the hypothesis's own values."""
    return {ObjectType.from_key(name): float(v) for name, v in hypothesis(h).rewards().items()}


def reward_tables() -> list[Rewards]:
    """The six reward tables in belief order: entry i is hypothesis i's (e.g. for planning all
    six at once with ``robotaxi.planner.solve``)."""
    return [reward_table(h) for h in HYPOTHESES]


def belief_index(ranking: Ranking) -> int:
    """The belief index of a game ranking (the inverse of ``game_ranking``)."""
    ranking = tuple(ranking)
    for i in range(N_HYPOTHESES):
        if game_ranking(i) == ranking:
            return i
    raise ValueError(f"not a ranking of the three object types: {ranking!r}")


def ranking_agent(level: Level, h: HypothesisLike, gamma: float = GAMMA) -> RankingAgent:
    """A ``RankingAgent`` planning for hypothesis ``h`` (or belief index ``h``)."""
    return RankingAgent(level, game_ranking(h), gamma)


def set_agent_hypothesis(agent: RankingAgent, h: HypothesisLike) -> None:
    """Point an existing agent at hypothesis ``h`` (it replans only if the ranking changed)."""
    agent.set_ranking(game_ranking(h))
