"""Rewards from a belief for the Gymnasium environment (``robotaxi.gym``'s ``rewards`` option).

The game package knows nothing of beliefs: its ``rewards`` option takes ``{object name:
reward}`` or a callable ``name -> reward``. This module builds both from a ``belief.Belief``,
so an outside agent can learn from implicit feedback the way the online agent does:

- ``"expected"``: each object's reward averaged over the hypotheses, weighted by the belief;
- ``"map"``: the reward table of the MAP hypothesis (as ``app.bridges.rankings.reward_table`` makes
  it), ties broken with a seeded generator and kept while still tied (``belief.choose_ranking``,
  as the online agent keeps its ranking).

A :class:`BeliefReward` reads the belief at every pickup, so a belief updated in place
(``Belief.update``) during an episode pays its current value.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from app.bridges.rankings import reward_table
from belief import HYPOTHESES, OBJECTS, Belief, choose_ranking

Mode = Literal["expected", "map"]
MODES: tuple[str, ...] = ("expected", "map")


def expected_rewards(belief: Belief) -> dict[str, float]:
    """``{object name: expected reward}`` under ``belief``: sum over m of b(m) * r_m(object)."""
    probs = belief.probs
    values = np.array([[h.reward(o) for o in OBJECTS] for h in HYPOTHESES], dtype=float)
    return {o: float(v) for o, v in zip(OBJECTS, probs @ values, strict=True)}


def map_rewards(belief: Belief, rng: np.random.Generator) -> dict[str, float]:
    """``{object name: reward}`` of the belief's MAP hypothesis (ties broken with ``rng``)."""
    return {t.key: v for t, v in reward_table(belief.map_index(rng)).items()}


class BeliefReward:
    """A callable ``object name -> reward`` that reads ``belief`` each time it is called.

    ``mode="map"`` needs ``rng`` (a Generator or an integer seed): which hypothesis a tied
    belief pays for must be reproducible, and no rule may hand a tie to index 0 (the truth).
    """

    def __init__(
        self, belief: Belief, mode: Mode = "expected", rng: np.random.Generator | int | None = None
    ) -> None:
        if not isinstance(belief, Belief):
            raise ValueError(f"belief must be a belief.Belief, got {type(belief).__name__}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        if mode == "map" and rng is None:
            raise ValueError("mode 'map' needs rng (a numpy Generator or a seed) to break ties")
        self.belief, self.mode = belief, mode
        self.rng = np.random.default_rng(rng) if rng is not None else None
        self.current: int | None = None  # the MAP hypothesis paid for so far (mode "map")

    def table(self) -> dict[str, float]:
        """The reward table the belief stands for now."""
        if self.mode == "expected":
            return expected_rewards(self.belief)
        assert self.rng is not None
        self.current = choose_ranking(self.belief, self.rng, self.current)
        return {t.key: v for t, v in reward_table(self.current).items()}

    def __call__(self, name: str) -> float:
        table = self.table()
        if name not in table:
            raise ValueError(f"unknown object {name!r}: expected one of {', '.join(table)}")
        return table[name]
