"""From a Robotaxi episode to the timeline a participant watched (robotaxi -> reaction)."""

from __future__ import annotations

import numpy as np

from reaction.timeline import NearMiss, Step, Timeline
from robotaxi.episode import Episode
from robotaxi.timing import STAGE1_PICKUP_PERIOD, STAGE1_STEP_PERIOD


class NearMisses:
    """Near misses, step by step: the moments the taxi comes right next to an object (one of
    the four cells beside its head) and then does not take it - what a viewer may react to
    without any reward. Whether it took the object is known one step later, so :meth:`add`
    returns the previous step's near misses, and :meth:`finish` the last step's.

    Cells are ``(x, y)``; ``objects`` maps a cell to its object's name. The start state is not
    a step: the first step given is the start (step 0), whose near misses are never counted.
    One detector serves the offline timeline (:func:`near_misses`) and the live reaction
    node, so a live participant sees the near misses a recorded one did."""

    def __init__(self) -> None:
        self._before: set[tuple[int, int]] = set()
        self._pending: tuple[int, list[tuple[tuple[int, int], str]]] | None = None

    def add(
        self, step: int, head: tuple[int, int], objects: dict[tuple[int, int], str]
    ) -> list[tuple[int, str]]:
        """Step ``step``'s state; returns ``(step, object)`` of the previous step's misses."""
        out = self._resolve(head)
        if step == 0:
            return out
        x, y = head
        close = {c for c in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)) if c in objects}
        new = sorted(close - self._before)  # sorted: the order keys each miss's draws
        self._pending = (step, [(c, objects[c]) for c in new])
        self._before = close
        return out

    def finish(self) -> list[tuple[int, str]]:
        """The last step's near misses (nothing comes after it)."""
        return self._resolve(None)

    def _resolve(self, head: tuple[int, int] | None) -> list[tuple[int, str]]:
        if self._pending is None:
            return []
        step, cells = self._pending
        self._pending = None
        return [(step, name) for cell, name in cells if cell != head]


def near_misses(episode: Episode) -> list[tuple[int, str]]:
    """``(step, object)`` of every near miss of an episode (see :class:`NearMisses`)."""
    detector, out = NearMisses(), []
    for i, state in enumerate(episode.states):
        objects = {cell: t.key for cell, t in state.objects.items()}
        out += detector.add(i, state.head, objects)
    return out + detector.finish()


def episode_timeline(
    episode: Episode,
    step_period: float = STAGE1_STEP_PERIOD,
    pickup_period: float = STAGE1_PICKUP_PERIOD,
    clock_offset: float = 0.0,
    jitter: float = 0.0,
    seed: int | None = None,
) -> Timeline:
    """The timeline of an episode replayed at the studies' pace: each step's outcome appears
    ``step_period`` after the previous one, or ``pickup_period`` after a pickup (the pickup
    effect stays on screen longer). ``jitter`` adds uniform timing noise of that many seconds."""
    rng = np.random.default_rng(seed)
    t = 0.0
    steps = []
    previous_pickup = False
    for result in episode.steps:
        t += (pickup_period if previous_pickup else step_period) + (
            rng.uniform(-jitter, jitter) if jitter else 0.0
        )
        steps.append(Step(
            t=round(t, 6), reward=float(result.reward),
            object=result.picked.key if result.picked is not None else None,
            action=int(result.action), bounced=bool(result.bounced),
        ))  # fmt: skip
        previous_pickup = result.picked is not None
    misses = [NearMiss(steps[i - 1].t, obj) for i, obj in near_misses(episode)]
    info = {k: v for k, v in episode.info.items() if isinstance(v, str | int | float | bool)}
    info.update(level=episode.level.name, steps=len(episode), score=episode.score)
    return Timeline(steps, start=0.0, clock_offset=clock_offset, near_misses=misses, info=info)
