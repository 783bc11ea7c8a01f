"""Exact planning on a static snapshot of the map.

States are (cell, heading) pairs; the dynamics are the game's own :func:`robotaxi.rules.move`
(bounce included), tabulated once per level. Objects neither vanish nor respawn while planning:
entering an object's cell always pays its reward. Walls are a mask in the transition table,
never a reward value (the original online agent marked walls with the same value as an object
class, so its planner treated that object as wall).

Solved by policy iteration with exact policy evaluation: a deterministic policy makes every
state follow a single successor, so its discounted return is summed by pointer doubling
(2**k steps after k doublings; 10 doublings cover 1024 steps, where 0.95**1024 ~ 1e-23).
That is exact to float precision and takes a few dozen vectorised operations, for one reward
assignment or for many at once.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from robotaxi.level import OBJECT_TYPES, Cell, Heading, Level, ObjectType
from robotaxi.rules import ACTIONS, move

GAMMA = 0.95
_DOUBLINGS = 10
_WARM_SWEEPS = 10
_TIE = 1e-9  # Q-values this close (relative to the reward scale) count as equal


@dataclass(frozen=True, eq=False)
class Dynamics:
    """The level's transition table over its road states (road cell, heading)."""

    level: Level
    next_state: np.ndarray  # (S, 3) int: successor state per action
    next_cell: np.ndarray  # (S, 3) int: the cell entered per action (row-major index)
    index: np.ndarray  # (height * width * 4,) int: state id of (cell, heading), -1 on walls

    @property
    def n_states(self) -> int:
        return self.next_state.shape[0]

    def state_index(self, cell: Cell, heading: Heading) -> int:
        s = int(self.index[(cell[1] * self.level.width + cell[0]) * 4 + int(heading)])
        if s < 0:
            raise ValueError(f"{cell} is not a road cell of level {self.level.name!r}")
        return s


def dynamics(level: Level) -> Dynamics:
    """The tabulated dynamics of a level (cached per level object)."""
    return _dynamics_cached(level)


@lru_cache(maxsize=32)
def _dynamics_cached(level: Level) -> Dynamics:
    w = level.width
    cells = level.road_cells
    index = np.full(w * level.height * 4, -1, dtype=np.intp)
    for i, (x, y) in enumerate(cells):
        index[(y * w + x) * 4 : (y * w + x) * 4 + 4] = np.arange(4) + 4 * i
    next_state = np.zeros((len(cells) * 4, 3), dtype=np.intp)
    next_cell = np.zeros_like(next_state)
    for i, cell in enumerate(cells):
        for heading in Heading:
            for a in ACTIONS:
                (nx, ny), nh, _ = move(level, cell, heading, a)
                next_cell[4 * i + heading, a] = ny * w + nx
                next_state[4 * i + heading, a] = index[(ny * w + nx) * 4 + int(nh)]
    return Dynamics(level, next_state, next_cell, index)


def cell_rewards(
    level: Level,
    objects: Mapping[Cell, ObjectType],
    rewards: Sequence[Mapping[ObjectType, float]],
) -> np.ndarray:
    """(K, cells) reward for entering each cell, one row per reward assignment."""
    table = np.array([[r[t] for t in OBJECT_TYPES] for r in rewards], dtype=np.float64)
    out = np.zeros((len(rewards), level.width * level.height))
    if objects:
        idx = np.array([y * level.width + x for x, y in objects])
        kinds = np.array([OBJECT_TYPES.index(t) for t in objects.values()])
        out[:, idx] = table[:, kinds]
    return out


@dataclass(frozen=True)
class Plan:
    """Optimal values and actions for K reward assignments on one map."""

    dynamics: Dynamics
    q: np.ndarray  # (K, S, 3)
    policy: np.ndarray  # (K, S) int: the greedy action, ties to the earliest of keep/left/right

    def action(self, cell: Cell, heading: Heading, k: int = 0) -> int:
        return int(self.policy[k, self.dynamics.state_index(cell, heading)])

    def values(self, cell: Cell, heading: Heading) -> np.ndarray:
        """(K, 3) action values at a state."""
        return self.q[:, self.dynamics.state_index(cell, heading)]


def solve(
    level: Level,
    objects: Mapping[Cell, ObjectType],
    rewards: Mapping[ObjectType, float] | Sequence[Mapping[ObjectType, float]],
    gamma: float = GAMMA,
) -> Plan:
    """Plan on the static map for one reward assignment or a sequence of them."""
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"discount must be in [0, 1), got {gamma}")
    many = [rewards] if isinstance(rewards, Mapping) else list(rewards)
    dyn = dynamics(level)
    r = cell_rewards(level, objects, many)[:, dyn.next_cell]  # (K, S, 3)
    q, policy = _policy_iteration(dyn.next_state, r, gamma)
    return Plan(dyn, q, policy)


def _policy_iteration(
    next_state: np.ndarray, r: np.ndarray, gamma: float
) -> tuple[np.ndarray, np.ndarray]:
    # Flattened over (K, S), one array per action: on arrays this small, numpy's per-call
    # overhead dominates, and three gathers beat one fancy-indexed (K, S, 3) operation.
    k, n = r.shape[:2]
    succ = next_state[None] + (np.arange(k) * n)[:, None, None]
    s_a = [np.ascontiguousarray(succ[..., a]).ravel() for a in ACTIONS]
    r_a = [np.ascontiguousarray(r[..., a]).ravel() for a in ACTIONS]
    tol = _TIE * max(1.0, float(np.abs(r).max(initial=0.0)))

    # A few value-iteration sweeps give a starting policy that is nearly optimal,
    # which saves policy-iteration rounds (each costs an exact evaluation).
    v = np.zeros(k * n)
    for _ in range(_WARM_SWEEPS):
        v = np.maximum(
            np.maximum(r_a[0] + gamma * v[s_a[0]], r_a[1] + gamma * v[s_a[1]]),
            r_a[2] + gamma * v[s_a[2]],
        )
    policy = None
    for _ in range(100):
        q_a = [r_a[a] + gamma * v[s_a[a]] for a in ACTIONS]
        lim = np.maximum(np.maximum(q_a[0], q_a[1]), q_a[2]) - tol
        greedy = np.where(q_a[0] >= lim, 0, np.where(q_a[1] >= lim, 1, 2))
        if policy is None:
            policy = greedy
        else:
            improve = np.choose(policy, q_a) < lim  # switch only on a real gain: no tie cycling
            if not improve.any():
                break
            policy = np.where(improve, greedy, policy)
        v = _evaluate(np.choose(policy, s_a), np.choose(policy, r_a), gamma)
    q = np.stack(q_a, axis=-1).reshape(k, n, 3)
    return q, greedy.reshape(k, n)


def _evaluate(succ: np.ndarray, r: np.ndarray, gamma: float) -> np.ndarray:
    """Discounted return of a deterministic policy, summed by pointer doubling."""
    acc = r.copy()
    ptr = succ
    disc = gamma
    for _ in range(_DOUBLINGS):
        acc += disc * acc[ptr]
        ptr = ptr[ptr]
        disc *= disc
    return acc


def value_iteration(
    level: Level,
    objects: Mapping[Cell, ObjectType],
    rewards: Mapping[ObjectType, float],
    gamma: float = GAMMA,
    tol: float = 1e-10,
) -> np.ndarray:
    """Plain value iteration to a tolerance: the slow reference :func:`solve` is checked
    against. Returns Q with shape (S, 3)."""
    dyn = dynamics(level)
    r = cell_rewards(level, objects, [rewards])[0][dyn.next_cell]
    v = np.zeros(dyn.n_states)
    while True:
        q = r + gamma * v[dyn.next_state]
        v_new = q.max(axis=1)
        if np.abs(v_new - v).max() < tol * (1 - gamma):
            return r + gamma * v_new[dyn.next_state]
        v = v_new
