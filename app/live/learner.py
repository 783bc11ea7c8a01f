"""The agent's online learning as pure logic: frames and reward events in, belief and actions out.

No zenoh, no threads and no I/O here: :mod:`app.live.agent_node` feeds the messages it receives
into an :class:`OnlineLearner` from one thread and publishes what it returns, so the rules are
tested directly.

The agent learns from faces only: what it reads of the game is the steps (the state, the
action taken, what was hit) and the end; the rewards are on the participant's side of the
protocol and never reach it. A reward event is the step that hit an object, shown from its
``game_t`` until the next step's (or the end's).

Alignment is by timestamps only. Frames are pushed into a :class:`StreamingExtractor`
(camera clock); a reward event (game clock) waits in a queue until
:meth:`EventScorer.ready` says that every frame its windows need has arrived, given the
camera-game clock offset, and is then scored by the one per-event path
(:class:`reaction.events.EventScorer`) - the numbers offline evaluation gets - and its class
probabilities update the belief. Which events are ready is re-checked after every few frames
pushed, so nothing depends on how frames were chunked into messages or on whether an event
arrived before or after its frames.

An update is late when a decision was taken without it although its windows had closed: its
last frame (game time, plus the lag the frame source declares) was before the step decided
on. A lockstep session (the node waits for the frame source's sync) has none; in real time
each prediction says how many decisions it missed and by how much game time.

Nothing blocks forever: an event whose frames were evicted from the extractor's buffer, or
whose step has no frame (the frame source was down), is scored at once as unusable (a
:class:`Prediction` with ``probs`` None; the belief is unchanged), and :meth:`close` scores
what is left when the stream ends. A frame source that restarts with a new camera clock (its
timestamps jump back) starts a new extractor: events of the old clock are scored with the
frames it delivered, later events wait for the new source's offset.

Acting: at every step the ranking to plan for is ``belief.choose_ranking`` (the MAP, ties
broken uniformly at random and kept while still tied) or, with ``policy="thompson"``, a sample
of the posterior; the first one comes from the prior, never from the truth. One
``numpy.random.SeedSequence([seed, AGENT_SALT])`` is spawned into independent streams for the
tie-breaking, the Thompson draws and the reported MAP, so no stream's use changes another's
draws. The salt keeps them apart from the game's, which a session seeds with the same ``seed``
(``robotaxi.episode_seeds`` spawns ``SeedSequence(seed)`` itself).
"""

from __future__ import annotations

import bisect
import math
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from app.bridges.rankings import ranking_agent, set_agent_hypothesis
from app.live.protocol import Action, BeliefState, End, Offset, Prediction, Step
from belief import Belief, choose_ranking, hypothesis_index
from reaction.events import (
    DROP_REASONS,
    Anchors,
    EventScorer,
    PendingEvent,
    check_anchors,
    frames_needed,
)
from reaction.features import StreamingExtractor
from reaction.schema import Frame
from robotaxi.level import Level, load_level

if TYPE_CHECKING:  # the model is only used here: keep torch out of this module's import
    from reaction.mapping import MappingModel
    from robotaxi.agents import RankingAgent
    from robotaxi.rules import State

Policy = Literal["map", "thompson"]
POLICIES: tuple[str, ...] = ("map", "thompson")

DEFAULT_KEEP_FRAMES = 3000
"""Raw frames the extractor keeps (100 s at 30 fps, ~2 MB): far more than one event's windows
span, so an event is scored before its frames are evicted even when a frame source sends a
full message (1024 frames) at once."""

CHECK_EVERY = 16
"""Frames pushed between two readiness checks within one message: an event is scored soon
after its last frame arrives, and long before that frame could be evicted."""

RESTART_JUMP = 1.0
"""A frame this many camera seconds (or more) older than the newest one means the frame source
restarted with a new clock; a smaller step back is an out-of-order frame, dropped."""

NO_OFFSET = "no_offset"
"""Drop reason of an event scored at the end of the stream before any clock offset was known."""

_LATENCY_KEEP = 100_000  # latency samples kept for the summary (a long session stays bounded)


AGENT_SALT = 0xA6E27  # the agent's streams: never the game's children of the same seed


@dataclass
class _Queued:
    step: int
    object: str
    event: PendingEvent
    queued_at: float


class OnlineLearner:
    """The live agent's belief and decisions.

    ``model``: the reaction mapping (``reaction.mapping.load_model``); ``level``: the game's
    level (a :class:`~robotaxi.level.Level` or its name); ``prior``: a :class:`~belief.Belief`
    or 6 probabilities in ``belief.HYPOTHESES`` order (None: uniform); ``policy``: ``"map"`` or
    ``"thompson"``; ``seed``: the root of every random choice (None: fresh entropy);
    ``anchors``: the per-event anchor rule (``"step"`` or ``"onset"``); ``weight``: the
    likelihood weight of each update. ``state_from_step`` rebuilds the game state from a
    ``Step`` message (default: :func:`app.live.game_loop.state_from_step`); ``clock`` is the
    monotonic clock latencies are measured with, ``wall`` the Unix clock that stamps actions.
    """

    def __init__(
        self,
        model: MappingModel,
        level: Level | str,
        prior: Belief | Sequence[float] | np.ndarray | None = None,
        policy: Policy = "map",
        seed: int | None = 0,
        anchors: Anchors = "step",
        *,
        weight: float = 1.0,
        keep_frames: int = DEFAULT_KEEP_FRAMES,
        state_from_step: Callable[[Level, Step], State] | None = None,
        clock: Callable[[], float] = time.perf_counter,
        wall: Callable[[], float] = time.time,
    ) -> None:
        if policy not in POLICIES:
            raise ValueError(f"policy must be 'map' or 'thompson', got {policy!r}")
        check_anchors(anchors)
        if not (isinstance(weight, int | float) and math.isfinite(weight) and weight >= 0):
            raise ValueError(f"weight must be a finite number >= 0, got {weight!r}")
        if state_from_step is None:
            from app.live.game_loop import state_from_step  # the game's own conversion
        self.model = model
        self.level = load_level(level) if isinstance(level, str) else level
        if prior is None:
            self.belief = Belief.uniform()
        elif isinstance(prior, Belief):
            self.belief = prior.copy()
        else:
            self.belief = Belief.from_prior(prior)
        self.policy: Policy = policy
        self.anchors: Anchors = anchors
        self.weight = float(weight)
        self.keep_frames = int(keep_frames)
        self._state_from_step = state_from_step
        self._clock, self._wall = clock, wall

        tie_seq, thompson_seq, map_seq = np.random.SeedSequence([seed, AGENT_SALT]).spawn(3)
        self._tie_rng = np.random.default_rng(tie_seq)
        self._thompson_rng = np.random.default_rng(thompson_seq)
        self._map_rng = np.random.default_rng(map_seq)

        self._scorer = EventScorer(model, anchors)
        self._extractor = self._new_extractor()
        self._push_t: deque[float] = deque(maxlen=self.keep_frames)  # when each was pushed
        self._last_t: float | None = None  # camera time of the newest frame pushed
        self._offset: Offset | None = None
        self._next_offset: Offset | None = None  # measured on a new camera clock
        self._offset_at = -math.inf
        self._pending: list[_Queued] = []
        self._last_seen: Step | None = None  # the newest step: its event ends with the next
        self._lag = 0.0  # what the frame source says its frames trail its clock by
        self._decided_t: list[float] = []  # game_t of each step decided on, in order
        self._decided_steps: list[int] = []
        self._closed = False
        self._ended_at = -math.inf  # when the current extractor's stream ended

        self._agent: RankingAgent | None = None
        self._ranking: int | None = None  # the hypothesis the last action planned with
        self._map: int | None = None  # the MAP last reported (kept while tied)
        self._last_action: Action | None = None
        self.updates = 0  # belief updates (usable events)
        self.counts: Counter[str] = Counter()
        self.latencies_ms: deque[float] = deque(maxlen=_LATENCY_KEEP)
        self.decide_ms: deque[float] = deque(maxlen=_LATENCY_KEEP)
        self.late: list[tuple[int, float]] = []  # (decisions missed, game seconds) per late one

    # --- inputs ----------------------------------------------------------------------------

    @property
    def pending(self) -> int:
        """Events queued, waiting for frames (or for the clock offset)."""
        return len(self._pending)

    @property
    def offset(self) -> float | None:
        """The camera-game clock offset in use (None until one is known)."""
        return None if self._offset is None else self._offset.offset

    @property
    def closed(self) -> bool:
        return self._closed

    def on_frames(self, frames: Sequence[Frame]) -> list[Prediction]:
        """Push frames (camera clock, in order) and score every event that became ready."""
        if self._closed:
            self.counts["frames after close"] += len(frames)
            return []
        out: list[Prediction] = []
        since_check = 0
        for frame in frames:
            t = float(frame.timestamp)
            if self._last_t is not None and t <= self._last_t:
                if t > self._last_t - RESTART_JUMP:
                    self.counts["frames out of order"] += 1
                    continue
                out += self._restart(t)
            self._extractor.push(frame)
            self._push_t.append(self._clock())
            self._last_t = t
            self.counts["frames"] += 1
            since_check += 1
            if since_check >= CHECK_EVERY:
                out += self._score_ready()
                since_check = 0
        if since_check:
            out += self._score_ready()
        return out

    def on_step(self, msg: Step) -> list[Prediction]:
        """A game step: if the step before it hit an object, that reward event is complete
        (it ends now) and is queued; it is scored once the frames its windows need have
        arrived (at once if they have, or if the stream has ended). Steps that are not newer
        than the last one seen are ignored (counted)."""
        last = self._last_seen
        if last is not None and msg.step <= last.step:
            self.counts["steps again"] += 1
            return []
        self._last_seen = msg
        if last is None or last.object is None:
            return []
        return self._queue_event(last, msg.game_t)

    def on_end(self, msg: End) -> list[Prediction]:
        """The game's end: the last step's event, if it hit an object, ends now."""
        last = self._last_seen
        if last is None or last.object is None or msg.game_t <= last.game_t:
            return []
        self._last_seen = None  # nothing more ends with a later step
        return self._queue_event(last, msg.game_t)

    def _queue_event(self, step: Step, end: float) -> list[Prediction]:
        self.counts["events"] += 1
        assert step.object is not None
        event = PendingEvent(t=step.game_t, end=end, object=step.object)
        self._pending.append(_Queued(step.step, step.object, event, self._clock()))
        if self._closed:
            return self._score_all()
        return self._score_ready()

    def on_offset(self, msg: Offset) -> list[Prediction]:
        """The frame source's camera-minus-game clock offset; the latest one is used. Events
        wait until an offset is known. An offset measured on another camera clock (a restarted
        source: taken at a camera time well before the newest frame, and far from the offset in
        use) is held until that source's frames arrive."""
        self.counts["offsets"] += 1
        current, last_t = self._offset, self._last_t
        if (
            current is not None
            and last_t is not None
            and msg.camera_t < last_t - RESTART_JUMP
            and abs(msg.offset - current.offset) > RESTART_JUMP
        ):
            self._next_offset = msg
            self.counts["offsets for a new clock"] += 1
            return []
        self._offset = msg
        self._lag = msg.lag
        self._offset_at = self._clock()
        if self._closed:
            return []
        return self._score_ready()

    def close(self) -> list[Prediction]:
        """The stream has ended: score every event still queued with the frames there are
        (windows not covered are dropped; with no offset known the event is unusable)."""
        if not self._closed:
            self._closed = True
            self._ended_at = self._clock()
            self._extractor.close()
        return self._score_all()

    # --- acting ----------------------------------------------------------------------------

    def next_ranking(self) -> int:
        """The belief index to plan the next step for (draws from this learner's streams)."""
        if self.policy == "thompson":
            return hypothesis_index(self.belief.sample(self._thompson_rng))
        return choose_ranking(self.belief, self._tie_rng, self._ranking)

    def step_error(self, step: Step) -> str | None:
        """Why ``step`` is not a state of this learner's level, or None if it is one."""
        try:
            self._state_from_step(self.level, step)
        except ValueError as e:  # the game's StepStateError
            return str(e)
        return None

    def decide(self, step: Step) -> Action:
        """The action for step ``step.step + 1``, planned on the state the message describes
        with the ranking :meth:`next_ranking` picks. The same step asked again gets the same
        answer (no new draw). Raises the game's ``StepStateError`` (a ValueError) when the
        message does not fit the level; nothing changes then."""
        t0 = self._clock()
        last = self._last_action
        if last is not None and last.step == step.step + 1:
            self.counts["steps asked again"] += 1
            return last
        state = self._state_from_step(self.level, step)  # first: a bad step draws nothing
        ranking = self.next_ranking()
        if self._agent is None:
            self._agent = ranking_agent(self.level, ranking)
        else:
            set_agent_hypothesis(self._agent, ranking)
        action = int(self._agent.act(state))
        self._ranking = ranking
        self._last_action = Action(
            step=step.step + 1, action=action, ranking=ranking, decided_wall=float(self._wall())
        )
        if not self._decided_steps or step.step > self._decided_steps[-1]:
            self._decided_steps.append(step.step)
            self._decided_t.append(step.game_t)
        self.counts["decisions"] += 1
        self.decide_ms.append((self._clock() - t0) * 1e3)
        return self._last_action

    @property
    def ranking(self) -> int | None:
        """The hypothesis the last action was planned for (None before the first)."""
        return self._ranking

    def snapshot(self, step: int) -> BeliefState:
        """The belief now, reported after ``step``. ``map`` is a fair pick among the tied,
        kept while still tied (with ``policy="map"`` it is the ranking acted on whenever that
        one is tied for the MAP, so the two never disagree without reason)."""
        tied = self.belief.map_ties()
        if self.policy == "map" and self._ranking is not None and self._ranking in tied:
            self._map = self._ranking
        else:
            self._map = choose_ranking(self.belief, self._map_rng, self._map)
        ranking = self._map if self._ranking is None else self._ranking
        return BeliefState(
            step=int(step),
            events=self.updates,
            probs=tuple(float(p) for p in self.belief.probs),
            entropy=float(self.belief.entropy()),
            map=int(self._map),
            ranking=int(ranking),
            tied=tuple(int(i) for i in tied),
        )

    def stats(self) -> dict[str, Any]:
        """Counts and latency percentiles for the node's summary line."""
        lat = np.asarray(self.latencies_ms, dtype=float)
        dec = np.asarray(self.decide_ms, dtype=float)

        def pct(x: np.ndarray, q: float) -> float | None:
            return float(np.percentile(x, q)) if x.size else None

        late = np.array([n for n, _ in self.late], dtype=float)
        return {
            "late": len(self.late),
            "late_max_steps": int(late.max()) if late.size else 0,
            "late_max_s": max((s for _, s in self.late), default=0.0),
            "events": self.counts["events"],
            "scored": self.counts["scored"],
            "usable": self.updates,
            "unusable": self.counts["unusable"],
            "pending": self.pending,
            "decisions": self.counts["decisions"],
            "latency_p50_ms": pct(lat, 50),
            "latency_p99_ms": pct(lat, 99),
            "decide_p50_ms": pct(dec, 50),
            "decide_p99_ms": pct(dec, 99),
            "counts": dict(self.counts),
        }

    # --- internals -------------------------------------------------------------------------

    def _new_extractor(self) -> StreamingExtractor:
        return StreamingExtractor(self.model.features, keep_frames=self.keep_frames)

    def _restart(self, t: float) -> list[Prediction]:
        """The frame source came back with a new camera clock (a frame at ``t`` after one at
        ``self._last_t``): events of the old clock get what the old extractor holds; the
        offset is kept only if it was measured on the new clock."""
        self.counts["clock restarts"] += 1
        old_last = self._last_t
        self._extractor.close()
        self._ended_at = self._clock()
        out: list[Prediction] = []
        if self._offset is not None and old_last is not None:
            old = [q for q in self._pending if q.event.t + self._offset.offset <= old_last]
            out = [self._score(q) for q in self._ordered(old)]
        self._extractor = self._new_extractor()
        self._push_t.clear()
        self._last_t = None
        if self._next_offset is not None:  # the restarted source's, received before its frames
            self._offset, self._next_offset = self._next_offset, None
            self._offset_at = self._clock()
        elif self._offset is not None and self._offset.camera_t > t + RESTART_JUMP:
            # measured on the old clock (at a camera time the new one has not reached): wait
            # for the new source's
            self._offset = None
        return out

    @staticmethod
    def _ordered(queued: list[_Queued]) -> list[_Queued]:
        return sorted(queued, key=lambda q: (q.event.t, q.step))

    def _score_ready(self) -> list[Prediction]:
        if self._offset is None or not self._pending:
            return []
        offset = self._offset.offset
        ready = [q for q in self._pending if self._scorer.ready(q.event, offset, self._extractor)]
        return [self._score(q) for q in self._ordered(ready)]

    def _score_all(self) -> list[Prediction]:
        return [self._score(q) for q in self._ordered(list(self._pending))]

    def _ready_since(self, q: _Queued) -> float:
        """When everything the event needed had arrived: the event, the offset and the last
        frame its windows need (with no window to wait for, the newest frame; with frames
        that never came, the moment the stream ended)."""
        ext = self._extractor
        frames = None
        if self._offset is not None:
            frames = self._scorer.anchor_frames(q.event, self._offset.offset, ext)
        needed = frames_needed(ext, frames) if frames else ext.frames_seen
        if needed > ext.frames_seen or needed == 0:
            arrived = self._ended_at if ext.complete else self._clock()
        else:
            arrived = self._push_time(needed - 1)
        return max(q.queued_at, self._offset_at, arrived)

    def _push_time(self, index: int) -> float:
        """When absolute frame ``index`` was pushed (the oldest time kept, if it is older)."""
        first = self._extractor.frames_seen - len(self._push_t)
        return self._push_t[min(max(index - first, 0), len(self._push_t) - 1)]

    def _closed_at(self, q: _Queued) -> float | None:
        """Game time at which the event's windows closed: their last frame, plus the lag the
        frame source declares (None without an offset or a window)."""
        if self._offset is None:
            return None
        ext = self._extractor
        frames = self._scorer.anchor_frames(q.event, self._offset.offset, ext)
        stamp = ext.timestamp_of(frames_needed(ext, frames) - 1) if frames else None
        return None if stamp is None else stamp - self._offset.offset + self._lag

    def _lateness(self, closed: float | None) -> tuple[int, float]:
        """Decisions taken since the windows closed, and the game time since then."""
        if closed is None or not self._decided_t:
            return 0, 0.0
        missed = len(self._decided_t) - bisect.bisect_left(self._decided_t, closed)
        return (missed, self._decided_t[-1] - closed) if missed else (0, 0.0)

    def _score(self, q: _Queued) -> Prediction:
        self._pending.remove(q)
        since = self._ready_since(q)
        late_steps, late_s = self._lateness(self._closed_at(q))
        if self._offset is None:
            probs, windows, dropped = None, 0, {NO_OFFSET: 1}
        else:
            score = self._scorer.score(q.event, self._offset.offset, self._extractor)
            probs, windows = score.probs, score.windows
            dropped = {k: int(v) for k, v in score.dropped.items() if v}
        self.counts["scored"] += 1
        if probs is None:
            self.counts["unusable"] += 1
            for reason in dropped:
                if reason in DROP_REASONS or reason == NO_OFFSET:
                    self.counts[f"unusable: {reason}"] += 1
        else:
            self.belief.update(q.event.object, probs, self.weight)
            self.updates += 1
        latency = max(0.0, (self._clock() - since) * 1e3)
        self.latencies_ms.append(latency)
        if late_steps and probs is not None:
            self.late.append((late_steps, late_s))
        return Prediction(
            step=q.step,
            object=q.object,
            probs=None if probs is None else tuple(float(p) for p in probs),  # type: ignore[arg-type]
            windows=int(windows),
            dropped=dropped,
            late_steps=int(late_steps) if probs is not None else 0,
            late_s=float(late_s) if probs is not None else 0.0,
            wall_latency_ms=float(latency),
        )
