"""Objects, reward classes and the six reward-ranking hypotheses.

The package knows the task only through small integers and names defined here, so it does not
depend on the game or the reaction model:

- objects: ``OBJECTS = ("passenger", "road_block", "parked_car")`` = indices 0, 1, 2;
- reward classes in the reaction-mapping network's output order: class 0 = -5, 1 = -1, 2 = +6
  (``CLASS_VALUES``).

A hypothesis m is a bijection object -> class (3! = 6 of them). ``HYPOTHESES`` lists them in
a fixed order: the per-object class tuples ``(class(passenger), class(road_block),
class(parked_car))`` in decreasing lexicographic order, i.e. ``itertools.permutations((2, 1,
0))``. That order starts with the true hypothesis and is sorted by Kendall's tau against the
truth, non-increasing:

    index  ranking (best to worst)                         tau    name
    0      passenger +6 > road_block -1 > parked_car -5     1     TRUE_HYPOTHESIS
    1      passenger +6 > parked_car -1 > road_block -5     1/3   SECOND_BEST
    2      road_block +6 > passenger -1 > parked_car -5     1/3
    3      parked_car +6 > passenger -1 > road_block -5    -1/3
    4      road_block +6 > parked_car -1 > passenger -5    -1/3
    5      parked_car +6 > road_block -1 > passenger -5    -1     WORST
"""

from __future__ import annotations

import enum
import itertools
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

OBJECTS: tuple[str, ...] = ("passenger", "road_block", "parked_car")
PASSENGER, ROAD_BLOCK, PARKED_CAR = 0, 1, 2
N_OBJECTS = len(OBJECTS)

# Reward value of each class, in the mapping network's class order.
CLASS_VALUES: tuple[int, ...] = (-5, -1, 6)
N_CLASSES = len(CLASS_VALUES)

ObjectLike = Any  # a name, an index 0..2, or an Enum member whose name is an object name


def object_index(obj: ObjectLike) -> int:
    """The index (0..2) of an object given by name, index or Enum member.

    Enum members are resolved by NAME, never by value: the game's ``ObjectType`` is an IntEnum
    whose values (1, 2, 3) are not our indices (0, 1, 2), and reading it as an int would
    silently shift every object by one.
    """
    if isinstance(obj, enum.Enum):
        obj = obj.name
    if isinstance(obj, str):
        key = obj.strip().lower().replace(" ", "_").replace("-", "_")
        if key in OBJECTS:
            return OBJECTS.index(key)
        raise ValueError(f"unknown object {obj!r}: expected one of {OBJECTS} or an index 0..2")
    # bool is an int subclass, but True/False as an object is surely a mistake.
    is_int = isinstance(obj, (int, np.integer)) and not isinstance(obj, (bool, np.bool_))
    if is_int and 0 <= int(obj) < N_OBJECTS:
        return int(obj)
    raise ValueError(f"unknown object {obj!r}: expected one of {OBJECTS} or an index 0..2")


def object_name(obj: ObjectLike) -> str:
    """The canonical name of an object given by name, index or Enum member."""
    return OBJECTS[object_index(obj)]


def _format_reward(value: int) -> str:
    return f"{value:+d}"


@dataclass(frozen=True)
class Hypothesis:
    """A reward ranking: the class index each object gets, ``classes[object index]``.

    Immutable and hashable (a frozen dataclass over a tuple). ``str`` lists the objects best
    to worst, e.g. ``"passenger +6 > road_block -1 > parked_car -5"``.
    """

    classes: tuple[int, ...]

    def __post_init__(self) -> None:
        classes = tuple(int(c) for c in self.classes)
        if sorted(classes) != list(range(N_CLASSES)):
            raise ValueError(
                f"a hypothesis must give each of the {N_OBJECTS} objects a different class "
                f"0..{N_CLASSES - 1}; got {self.classes!r}"
            )
        object.__setattr__(self, "classes", classes)

    @classmethod
    def from_rewards(cls, rewards: Mapping[ObjectLike, int]) -> Hypothesis:
        """Build from ``{object: reward value}``, e.g. ``{"passenger": 6, ...}``."""
        classes = [-1] * N_OBJECTS
        for obj, value in rewards.items():
            if value not in CLASS_VALUES:
                raise ValueError(f"unknown reward value {value!r}: expected one of {CLASS_VALUES}")
            classes[object_index(obj)] = CLASS_VALUES.index(value)
        return cls(tuple(classes))

    def class_of(self, obj: ObjectLike) -> int:
        """The class index (0..2) this hypothesis gives the object."""
        return self.classes[object_index(obj)]

    def reward(self, obj: ObjectLike) -> int:
        """The reward value (-5, -1 or +6) this hypothesis gives the object."""
        return CLASS_VALUES[self.class_of(obj)]

    def rewards(self) -> dict[str, int]:
        """``{object name: reward value}`` for all objects."""
        return {name: self.reward(i) for i, name in enumerate(OBJECTS)}

    def ranking(self) -> tuple[str, ...]:
        """Object names from best (highest reward) to worst.

        Names rather than indices: the game numbers its objects differently (1..3), and a name
        cannot be misread across that boundary.
        """
        order = sorted(range(N_OBJECTS), key=lambda i: -CLASS_VALUES[self.classes[i]])
        return tuple(OBJECTS[i] for i in order)

    @property
    def index(self) -> int:
        """The position of this hypothesis in ``HYPOTHESES``."""
        return HYPOTHESES.index(self)

    def __str__(self) -> str:
        return " > ".join(f"{name} {_format_reward(self.reward(name))}" for name in self.ranking())


# Decreasing lexicographic order of the class tuples: index 0 is the truth and the taus against
# it are non-increasing (see the module docstring's table).
HYPOTHESES: tuple[Hypothesis, ...] = tuple(
    Hypothesis(p) for p in itertools.permutations(range(N_CLASSES - 1, -1, -1))
)
N_HYPOTHESES = len(HYPOTHESES)

TRUE_HYPOTHESIS = Hypothesis.from_rewards({"passenger": 6, "road_block": -1, "parked_car": -5})
SECOND_BEST = Hypothesis.from_rewards({"passenger": 6, "road_block": -5, "parked_car": -1})
WORST = Hypothesis.from_rewards({"passenger": -5, "road_block": -1, "parked_car": 6})
assert HYPOTHESES[0] == TRUE_HYPOTHESIS and HYPOTHESES[1] == SECOND_BEST
assert HYPOTHESES[-1] == WORST

# CLASS_TABLE[m, o] = class index hypothesis m gives object o; used for vectorised updates.
CLASS_TABLE: np.ndarray = np.array([h.classes for h in HYPOTHESES], dtype=np.intp)
CLASS_TABLE.setflags(write=False)


def hypothesis_index(h: Hypothesis) -> int:
    """The position of ``h`` in ``HYPOTHESES``."""
    return HYPOTHESES.index(h)


def kendall_tau(h: Hypothesis, truth: Hypothesis = TRUE_HYPOTHESIS) -> float:
    """Kendall's tau between the rankings of the 3 objects induced by two hypotheses.

    tau = (concordant pairs - discordant pairs) / 3 over the 3 object pairs. Rewards within a
    hypothesis are all different (no ties), so tau is one of 1, 1/3, -1/3, -1.
    """
    score = 0
    for i, j in itertools.combinations(range(N_OBJECTS), 2):
        a = CLASS_VALUES[h.classes[i]] - CLASS_VALUES[h.classes[j]]
        b = CLASS_VALUES[truth.classes[i]] - CLASS_VALUES[truth.classes[j]]
        score += 1 if (a > 0) == (b > 0) else -1
    return score / 3


def taus(truth: Hypothesis = TRUE_HYPOTHESIS) -> np.ndarray:
    """Kendall's tau of every hypothesis (in ``HYPOTHESES`` order) against ``truth``."""
    return np.array([kendall_tau(h, truth) for h in HYPOTHESES])
