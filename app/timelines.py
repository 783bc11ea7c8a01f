"""From a Robotaxi episode to the timeline a participant watched (robotaxi -> reaction)."""

from __future__ import annotations

import numpy as np

from reaction.timeline import NearMiss, Step, Timeline
from robotaxi.episode import Episode
from robotaxi.rules import State

STEP_PERIOD = 0.79
"""Seconds per step in the stage-1 replays of recorded episodes (thesis)."""
PICKUP_PERIOD = 1.17
"""Seconds a pickup step stayed on screen in those replays."""


def near_misses(episode: Episode) -> list[tuple[int, str]]:
    """(step, object) where the taxi comes right next to an object and then does not take it:
    the moments a viewer may react to without any reward."""
    out = []
    before: set = set()
    for i, state in enumerate(episode.states[1:], start=1):
        nxt = episode.steps[i].state.head if i < len(episode.steps) else None
        close = {c for c in _neighbours(state) if c in state.objects}
        for cell in close - before:
            if cell != nxt:
                out.append((i, state.objects[cell].key))
        before = close
    return out


def _neighbours(state: State):
    x, y = state.head
    return ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1))


def episode_timeline(
    episode: Episode,
    step_period: float = STEP_PERIOD,
    pickup_period: float = PICKUP_PERIOD,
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
