"""The game node's episode as pure logic: due times, actions applied or fallen back, messages.

No zenoh, no clock and no window here: the node (:mod:`app.live.game_node`) reads the clock,
feeds actions in with their arrival times and publishes what :class:`GameLoop` returns, so the
timing rules are tested directly.

Timing (game clock, seconds since the episode's start): the start state is ``Step(0)`` at 0;
step ``k + 1`` is due one period after step ``k`` - ``period``, or ``pickup_period`` when step
``k`` took an object (the stage-1 replays held a pickup on screen longer) - and its outcome is
published then as ``Step(k + 1)``. The agent answers ``Step(k)`` with ``Action(step=k + 1)``;
that action counts if it arrived by ``deadline(k + 1)`` = step ``k``'s time plus
``deadline_fraction`` of its period (with the default fraction 1.0: by the time step ``k + 1``
is due). Otherwise the car keeps its direction (action 0) and the step is marked
``fallback``. In a ``lockstep`` episode there is no deadline: the node waits for the action
(bounded) and stamps every step with its due time, so game time is the same at any speed. A
reward step's ``Event`` is emitted with the next step (``end`` = the next step's ``game_t``),
or, for the last step, one period after it. What only the participant sees of a step (its
reward, the earnings) is :meth:`GameLoop.screen`, apart from the ``Step``.

Conversions between robotaxi's :class:`~robotaxi.rules.State` and the :class:`Step` message
(``step_from_state`` / ``state_from_step``) live here too, so the agent side rebuilds the very
state the game stepped from.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

from app.live.protocol import OBJECT_NAMES, Action, End, Event, Screen, Step
from robotaxi.env import RobotaxiEnv
from robotaxi.episode import episode_seeds
from robotaxi.level import OBJECT_TYPES, Heading, Level, ObjectType
from robotaxi.rules import KEEP, State, StepResult
from robotaxi.timing import STUDY_STEP_PERIOD

# The protocol numbers headings 0 north, 1 east, 2 south, 3 west. Spelt out rather than taken
# from ``int(Heading)`` so that a reordering of robotaxi's enum cannot silently change the wire.
HEADING_CODES: dict[Heading, int] = {Heading.N: 0, Heading.E: 1, Heading.S: 2, Heading.W: 3}
HEADINGS_BY_CODE: dict[int, Heading] = {c: h for h, c in HEADING_CODES.items()}

# Object names on the wire are the belief's names, matched to robotaxi's types by NAME.
OBJECT_CODES: dict[ObjectType, str] = {t: t.name.lower() for t in OBJECT_TYPES}
OBJECTS_BY_NAME: dict[str, ObjectType] = {n: t for t, n in OBJECT_CODES.items()}
assert set(OBJECTS_BY_NAME) == set(OBJECT_NAMES), "robotaxi's objects and the protocol differ"


class StepStateError(ValueError):
    """A Step message that does not describe a state of the given level (the reason, in words,
    starting with ``step N``)."""


def step_from_state(
    state: State,
    *,
    game_t: float,
    wall: float,
    action: int = KEEP,
    picked: ObjectType | None = None,
    fallback: bool = False,
    last: bool = False,
    lockstep: bool = False,
) -> Step:
    """The ``Step`` message for ``state`` (``state.t`` is the step number; 0 is the start).

    Cells go on the wire as ``[row, col]``, i.e. ``(y, x)`` of robotaxi's ``(x, y)`` cells;
    objects are sorted by cell so that equal states give equal payloads."""
    x, y = state.head
    objects = tuple(
        sorted((int(cy), int(cx), OBJECT_CODES[t]) for (cx, cy), t in state.objects.items())
    )
    return Step(
        step=int(state.t), game_t=float(game_t), wall=float(wall), action=int(action),
        object=None if picked is None else OBJECT_CODES[picked], fallback=bool(fallback),
        car=(int(y), int(x)), heading=HEADING_CODES[state.heading], objects=objects,
        last=bool(last), lockstep=bool(lockstep),
    )  # fmt: skip


def state_from_step(level: Level, msg: Step) -> State:
    """The robotaxi state a ``Step`` message describes, for planning the next action.

    Rebuilt exactly but for ``spawn_counters`` (when the next object respawns), which are not
    on the wire and which no planner reads: they are left at 0. The body (the cell the car came
    from) is the cell behind the car: every move, a bounce included, takes the car one cell in
    its new heading (at the start it is the level's start body, the same cell).

    Raises :class:`StepStateError` if the message does not fit ``level`` (the car or an object
    off the road, two objects on one cell, an object under the car)."""
    if msg.heading not in HEADINGS_BY_CODE:
        raise StepStateError(f"step {msg.step}: heading {msg.heading} is not 0..3")
    heading = HEADINGS_BY_CODE[msg.heading]
    row, col = msg.car
    head = (col, row)
    if level.is_wall(head):
        raise StepStateError(
            f"step {msg.step}: the car at row {row}, col {col} is not on a road of level"
            f" {level.name!r}"
        )
    dx, dy = heading.delta
    body = (head[0] - dx, head[1] - dy)
    objects: dict[tuple[int, int], ObjectType] = {}
    for r, c, name in msg.objects:
        cell = (c, r)
        if name not in OBJECTS_BY_NAME:
            raise StepStateError(f"step {msg.step}: unknown object {name!r}")
        if level.is_wall(cell) or cell == head or cell in objects:
            raise StepStateError(
                f"step {msg.step}: the {name} at row {r}, col {c} is off the road of level"
                f" {level.name!r}, under the car or on another object"
            )
        objects[cell] = OBJECTS_BY_NAME[name]
    return State(
        t=msg.step,
        head=head,
        body=body,
        heading=heading,
        objects=objects,
        spawn_counters=(0,) * len(OBJECT_TYPES),
    )


# --- the episode ---------------------------------------------------------------------------

ACCEPTED, LATE, DUPLICATE, OTHER_STEP = "accepted", "late", "duplicate", "other step"
FINAL = "final"
# Why an action was refused, finer than its verdict: the drop reasons of ``agent/action``.
TAKEN, AFTER_DEADLINE = "step already taken", "after its deadline"
SECOND, NOT_DECIDED = "second action for its step", "not the step being decided"


@dataclass(frozen=True)
class StepOutcome:
    """What :meth:`GameLoop.advance` did: the step's message, the previous step's event (if
    that was a reward step) and the env's result."""

    step: Step
    event: Event | None
    result: StepResult


class GameLoop:
    """One episode of ``steps`` steps at ``period`` seconds of game time a step
    (``pickup_period`` after a step that took an object; default ``period``).

    Usage: ``start()`` -> ``Step(0)``; then, until ``done``: offer each action received with
    its arrival time (``offer``), and at ``next_due`` call ``advance(game_t)`` -> step ``k``
    (``screen()`` is what the participant sees of it); finally ``finish(game_t)`` -> the last
    step's event and ``End``. ``counts`` tallies ``fallback``, ``late``, ``duplicate`` and
    ``other step`` actions. ``lockstep``: no deadline (see the module).
    """

    def __init__(
        self,
        level: Level,
        steps: int | None = None,
        period: float = STUDY_STEP_PERIOD,
        seed: int | None = None,
        deadline: float = 1.0,
        *,
        pickup_period: float | None = None,
        lockstep: bool = False,
    ) -> None:
        steps = level.step_limit if steps is None else steps
        if isinstance(steps, bool) or not isinstance(steps, int):
            raise ValueError(f"--steps must be an integer, got {steps!r}")
        if not 1 <= steps <= level.step_limit:
            raise ValueError(
                f"--steps must be in 1..{level.step_limit} (level {level.name!r}'s limit),"
                f" got {steps}"
            )
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"--step-period must be a finite number > 0, got {period}")
        pickup_period = period if pickup_period is None else pickup_period
        if not (math.isfinite(pickup_period) and pickup_period > 0):
            raise ValueError(f"--pickup-period must be a finite number > 0, got {pickup_period}")
        if not (math.isfinite(deadline) and 0 < deadline <= 1):
            raise ValueError(f"--deadline must be in (0, 1] (of the period), got {deadline}")
        self.level, self.steps, self.period, self.deadline_fraction = level, steps, period, deadline
        self.pickup_period, self.lockstep = float(pickup_period), bool(lockstep)
        self.seed = seed
        self.env_seed, _ = episode_seeds(seed)  # the agent's seed belongs to the agent node
        self.env = RobotaxiEnv(level)
        self.state = self.env.reset(self.env_seed)
        self.k = 0  # steps taken
        self.earnings = 0.0
        self.counts: Counter[str] = Counter()
        self.refused: Counter[str] = Counter()  # refused actions by reason (TAKEN, ...)
        self.last_refusal: str | None = None  # the reason of the last refused action
        self.started = False
        self.ended: End | None = None
        self.final_answered = False  # the agent answered the last step (see offer)
        self._action: Action | None = None  # accepted for step k + 1
        self._step_t: list[float] = []  # game_t of each published step (0 = the start)
        self._due: list[float] = [0.0]  # due time of each step taken (0 = the start)
        self._picked = False  # the last step taken took an object
        self._reward = 0.0  # what the last step taken paid
        self._reward_step: StepResult | None = None  # the last step, if it paid a reward

    # -- timing --
    def _period_after(self, k: int) -> float:
        """How long step ``k``'s outcome stays the newest (known once step ``k`` is taken)."""
        picked = self._picked if k == self.k else False
        return self.pickup_period if picked else self.period

    def due(self, k: int) -> float:
        """When step ``k`` is due (game time), absolute so that delays never accumulate:
        ``k * period``; with a longer ``pickup_period``, known for the steps taken and the
        next one only (it depends on what they take)."""
        if self.pickup_period == self.period:
            return k * self.period
        if k <= self.k:
            return self._due[k]
        if k == self.k + 1:
            return self._due[self.k] + self._period_after(self.k)
        raise ValueError(f"step {k}'s time depends on steps not taken yet (now at {self.k})")

    def deadline(self, k: int) -> float:
        """The latest arrival (game time) at which an action for step ``k`` still counts."""
        if self.lockstep:
            return math.inf
        return self.due(k - 1) + self.deadline_fraction * self._period_after(k - 1)

    @property
    def next_due(self) -> float:
        return self.due(self.k + 1)

    @property
    def has_action(self) -> bool:
        """Whether an action for the next step has been accepted."""
        return self._action is not None

    @property
    def done(self) -> bool:
        return self.k >= self.steps

    # -- messages --
    def start(self, game_t: float = 0.0, wall: float = 0.0) -> Step:
        """``Step(0)``: the start state, before any action."""
        if self.started:
            raise RuntimeError("the episode has started already")
        self.started = True
        self._step_t.append(float(game_t))
        return step_from_state(
            self.state, game_t=game_t, wall=wall, last=False, lockstep=self.lockstep
        )

    def screen(self) -> Screen:
        """What only the participant sees of the last step published: its reward and the
        earnings so far (the start: 0 and 0)."""
        if not self.started:
            raise RuntimeError("the episode has not started")
        return Screen(
            step=self.k, game_t=self._step_t[-1], reward=self._reward, earnings=self.earnings
        )

    def offer(self, action: Action, arrived: float) -> str:
        """Take an action received at game time ``arrived``; returns how it was classed:
        ``accepted`` (for the next step, by its deadline, the first one), ``late`` (after the
        deadline or for a step already taken), ``duplicate`` (a second one for the next step:
        the first stands) or ``other step`` (for a step after the next, or after the last
        step). The answer to the final ``Step`` is ``final``: nothing to apply, but a
        lockstep episode ends only once the agent has given it (:attr:`final_answered`).
        :attr:`refused` counts the refused ones by reason: ``step already taken``, ``after its
        deadline``, ``second action for its step`` (the final answer's too), ``not the step
        being decided``; a refused action changes nothing."""
        nxt = self.k + 1
        if self.done and action.step == self.steps + 1 and not self.final_answered:
            self.final_answered = True
            return FINAL
        if action.step > nxt or action.step > self.steps:
            verdict = OTHER_STEP  # beyond the next step (or the episode): not ours to judge
            final_again = self.done and action.step == self.steps + 1
            why = SECOND if final_again else NOT_DECIDED
        elif action.step < nxt:
            verdict, why = LATE, TAKEN
        elif arrived > self.deadline(nxt):
            verdict, why = LATE, AFTER_DEADLINE
        elif self._action is not None:
            verdict, why = DUPLICATE, SECOND
        else:
            self._action = action
            return ACCEPTED
        self.counts[verdict] += 1
        self.refused[why] += 1
        self.last_refusal = why
        return verdict

    def advance(self, game_t: float, wall: float = 0.0) -> StepOutcome:
        """Take the next step at ``game_t`` with the accepted action, or keep direction and
        mark it a fallback; also the previous step's event, which ends now."""
        if not self.started or self.done:
            raise RuntimeError("advance() needs a started episode with steps left")
        fallback = self._action is None
        action = KEEP if self._action is None else self._action.action
        if fallback:
            self.counts["fallback"] += 1
        self._action = None
        event = self._take_event(end=game_t)
        due = self.next_due
        result = self.env.step(action)
        self.k += 1
        self._due.append(due)
        self._picked = result.picked is not None
        self._reward = float(result.reward)
        self.state = result.state
        self.earnings += result.reward
        self._step_t.append(float(game_t))
        self._reward_step = result if result.reward != 0 else None
        msg = step_from_state(
            result.state, game_t=game_t, wall=wall, action=action, picked=result.picked,
            fallback=fallback, last=self.done, lockstep=self.lockstep,
        )  # fmt: skip
        return StepOutcome(msg, event, result)

    def finish(self, game_t: float) -> tuple[Event | None, End]:
        """After the last step: its event (``end`` = its time + one period) and ``End``."""
        if not self.done:
            raise RuntimeError("finish() after the last step; use stop() to end early")
        event = self._take_event(end=self._step_t[-1] + self._period_after(self.k))
        self.ended = End(steps=self.k, game_t=float(game_t), reason="done")
        return event, self.ended

    def stop(self, game_t: float, reason: str = "stopped") -> End:
        """End the episode early (a signal, the window closed)."""
        self.ended = End(steps=self.k, game_t=float(game_t), reason=reason)
        return self.ended

    def _take_event(self, end: float) -> Event | None:
        r, self._reward_step = self._reward_step, None
        if r is None or r.picked is None:
            return None
        t = self._step_t[-1]
        # A step published late (a loaded machine) still ends after it started.
        end = max(end, math.nextafter(t, math.inf))
        return Event(step=r.state.t, t=t, end=end, object=OBJECT_CODES[r.picked])
