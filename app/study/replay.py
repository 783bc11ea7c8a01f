"""Headless replay of recorded reaction streams through the per-event path and the belief.

Two ways through, chosen by what was recorded:

- **A live session's agent inputs** (``empathic online --store``, or the session folder's
  ``agent_inputs.bin``): the messages the agent node consumed, in the order it consumed them,
  are fed to a new :class:`app.live.learner.OnlineLearner` built with the session's model,
  prior, policy, anchors and seed, exactly as :class:`app.live.agent_node.AgentNode` feeds
  its own (a decision and a belief snapshot per step, a snapshot after every usable event,
  ``close`` and a last snapshot at the end). The learner's choices depend only on its inputs
  and their order (its clocks time latencies, nothing else), so the replay publishes the same
  beliefs, to the last bit, as the session did. The order is the agent's own: another process
  (the recorder) receives the same messages in another interleaving, and the belief's ties,
  Thompson draws and chosen actions depend on which event was scored before which step.
- **A recorded episode whose actions were not the agent's** (a dataset episode, an OpenFace
  CSV with its timeline, a collected store episode): there is no decision to reproduce, so by
  default each reward event is scored with :class:`reaction.events.EventScorer` on the whole
  recording's features and the belief is updated event by event - exactly the numbers
  ``empathic evaluate`` gets (``engine="batch"``). ``engine="stream"`` instead pushes the
  frames and events through an ``OnlineLearner`` at the moments a live agent would have
  received them (the live code path, slower; the same probabilities, see the tests).

Pure logic here, except the small readers and writers (the agent input log's reader - its
format and writer are :mod:`app.live.input_log` -, report files, the rerun recording, the
real-time publisher), which the command wires.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from app.live.input_log import (
    INPUTS_FILE,
    INPUTS_HEADER,
    INPUTS_MAGIC,
    INPUTS_VERSION,
    RECORD,
    TOPIC_OF_CODE,
)
from app.live.prior import read_prior
from app.live.protocol import VERSION as PROTOCOL_VERSION
from belief import HYPOTHESES, Belief, Hypothesis, choose_ranking, kendall_tau
from reaction.events import DROP_REASONS, Anchors, EventScorer, check_anchors
from reaction.schema import FrameStream
from reaction.timeline import Step as TimelineStep
from reaction.timeline import Timeline, reward_class

if TYPE_CHECKING:
    from reaction.mapping import MappingModel


class ReplayError(ValueError):
    """A source that cannot be replayed; ``str`` is ``"<file>: <what>"``."""


# --- the agent's input log (written by app.live.input_log) ----------------------------------


def messages_protocol(messages: Sequence[tuple[str, bytes, float]]) -> int | None:
    """The live protocol's version of a session's messages (that of its first JSON one), or
    None when there is none to tell."""
    for topic, payload, _ in messages:
        if topic in ("frames", "decide"):
            continue
        try:
            v = json.loads(payload.decode("utf-8")).get("v")
        except (UnicodeDecodeError, ValueError, AttributeError):
            continue
        return v if isinstance(v, int) and not isinstance(v, bool) else None
    return None


def read_input_log(path: str | Path) -> list[tuple[str, bytes, float]]:
    """The messages of an agent input log as ``(topic, payload, wall)``. A record cut short
    at the end (the agent was killed mid-write) is left out; anything else that does not fit
    the layout is a ReplayError naming the file."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except IsADirectoryError:
        raise ReplayError(f"{p}: is a folder, not an agent input log") from None
    except OSError as e:
        raise ReplayError(f"{p}: cannot be read ({e.strerror or e})") from None
    if len(data) < INPUTS_HEADER.size:
        raise ReplayError(f"{p}: not an agent input log (too short)")
    magic, version = INPUTS_HEADER.unpack_from(data)
    if magic != INPUTS_MAGIC:
        raise ReplayError(f"{p}: not an agent input log (no {INPUTS_MAGIC.decode()} header)")
    if version != INPUTS_VERSION:
        old = " (recorded before the live protocol's version 2)" if version < INPUTS_VERSION else ""
        raise ReplayError(
            f"{p}: agent input log version {version}{old}; this reads {INPUTS_VERSION}"
        )
    out, at = [], INPUTS_HEADER.size
    while at + RECORD.size <= len(data):
        code, n, wall = RECORD.unpack_from(data, at)
        if code not in TOPIC_OF_CODE or not math.isfinite(wall):
            raise ReplayError(f"{p}: byte {at}: not a message record (corrupt log)")
        if at + RECORD.size + n > len(data):
            break  # the last record, cut short
        start = at + RECORD.size
        out.append((TOPIC_OF_CODE[code], data[start : start + n], wall))
        at = start + n
    return out


# --- results ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class EventResult:
    """One reward event as the replay scored it."""

    step: int
    t: float  # game clock
    object: str | None
    reward: float | None  # None where the agent never saw it (an online session)
    probs: tuple[float, float, float] | None  # None: no usable window
    windows: int
    dropped: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class BeliefPoint:
    """The belief after ``step`` with ``events`` updates. ``map``: the MAP hypothesis reported
    (an online replay: the agent's own pick; a recorded episode: a seeded uniform pick among
    the tied that keeps the previous pick while it stays tied, as an acting agent would - the
    lowest index would hand every tie to the truth; every tied one is in ``tied``); ``tau``:
    Kendall's tau of the MAP against the truth (ties: their mean, as ``empathic evaluate``),
    None when the truth is unknown."""

    step: int
    events: int
    probs: tuple[float, ...]
    entropy: float
    map: int
    tied: tuple[int, ...]
    tau: float | None


@dataclass
class EpisodeReplay:
    """What one episode's replay found."""

    label: str  # e.g. "P01/episode_1", "session 3 episode 0"
    source: str
    mode: str  # "agent" (exact replay of the live agent) or "batch"/"stream" (a recording)
    events: list[EventResult]
    trajectory: list[BeliefPoint]
    truth: int | None  # the true hypothesis index, if known
    steps: int
    score: float  # the return
    duration: float  # game seconds the episode lasted
    frames: int
    info: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0  # wall time the replay took

    @property
    def final(self) -> BeliefPoint:
        return self.trajectory[-1]

    @property
    def speedup(self) -> float | None:
        return self.duration / self.seconds if self.seconds > 0 else None

    def summary(self) -> dict[str, Any]:
        f = self.final
        usable = [e for e in self.events if e.probs is not None]
        return {
            "label": self.label,
            "source": self.source,
            "mode": self.mode,
            "steps": self.steps,
            "return": self.score,
            "duration_s": self.duration,
            "frames": self.frames,
            "events": len(self.events),
            "usable_events": len(usable),
            "final_probs": list(f.probs),
            "entropy": f.entropy,
            "map": f.map,
            "map_ranking": str(HYPOTHESES[f.map]),
            "tied": list(f.tied),
            "tau": f.tau,
            "truth": None if self.truth is None else str(HYPOTHESES[self.truth]),
            "replay_s": self.seconds,
            "speedup": self.speedup,
            **({"info": self.info} if self.info else {}),
        }


def _tau(belief: Belief, truth: Hypothesis | None) -> float | None:
    return None if truth is None else belief.tau(truth, ties="mean")


def _point(
    step: int,
    events: int,
    belief: Belief,
    truth: Hypothesis | None,
    rng: np.random.Generator,
    previous: BeliefPoint | None,
) -> BeliefPoint:
    tied = belief.map_ties()
    pick = choose_ranking(belief, rng, None if previous is None else previous.map)
    return BeliefPoint(
        step=int(step),
        events=int(events),
        probs=tuple(float(p) for p in belief.probs),
        entropy=float(belief.entropy()),
        map=int(pick),
        tied=tuple(int(i) for i in tied),
        tau=_tau(belief, truth),
    )


def timeline_truth(timeline: Timeline) -> Hypothesis | None:
    """The true ranking of a recorded episode, read from its reward events as ``empathic
    evaluate`` reads it; None when they cannot tell it."""
    from app.bridges.evaluation import EvaluationError, episode_truth

    events = timeline.events()
    try:
        return episode_truth([e.object for e in events], [e.label for e in events])
    except EvaluationError:
        return None


# --- a recorded episode ----------------------------------------------------------------------


@dataclass(frozen=True)
class Recording:
    """A recorded episode: the frames (camera clock) and what was on screen (game clock)."""

    label: str
    source: str
    frames: FrameStream
    timeline: Timeline


def _prior_belief(prior: Belief | Sequence[float] | None) -> Belief:
    if prior is None:
        return Belief.uniform()
    if isinstance(prior, Belief):
        return prior.copy()
    return Belief.from_prior(prior)


def replay_recording(
    rec: Recording,
    model: MappingModel,
    prior: Belief | Sequence[float] | None = None,
    *,
    anchors: Anchors = "step",
    weight: float = 1.0,
    engine: str = "batch",
    seed: int | np.random.SeedSequence = 0,
) -> EpisodeReplay:
    """Score every reward event of a recorded episode and update the belief event by event.

    ``engine="batch"``: :class:`EventScorer` on the whole recording's features (the path of
    ``empathic evaluate``); ``"stream"``: the frames, the clock offset and each event (sent
    once its step has ended, as the game does) through an :class:`OnlineLearner`. ``seed``
    breaks MAP ties (see :class:`BeliefPoint`)."""
    check_anchors(anchors)
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    t0 = time.perf_counter()
    truth = timeline_truth(rec.timeline)
    events = rec.timeline.events()
    if engine == "batch":
        results = _score_batch(rec, model, anchors)
    else:
        results = _score_stream(rec, model, anchors)
    belief = _prior_belief(prior)
    rng = np.random.default_rng(seed)
    trajectory = [_point(0, 0, belief, truth, rng, None)]
    n = 0
    by_step = {e.step: e for e in events}
    for r in results:
        if r.probs is not None:
            belief.update(r.object, r.probs, weight)
            n += 1
            trajectory.append(_point(r.step + 1, n, belief, truth, rng, trajectory[-1]))
    steps = len(rec.timeline.steps)
    if trajectory[-1].step != steps:
        trajectory.append(_point(steps, n, belief, truth, rng, trajectory[-1]))
    ordered = sorted(results, key=lambda r: by_step[r.step].t if r.step in by_step else r.t)
    return EpisodeReplay(
        label=rec.label,
        source=rec.source,
        mode=engine,
        events=ordered,
        trajectory=trajectory,
        truth=None if truth is None else truth.index,
        steps=steps,
        score=rec.timeline.score,
        duration=rec.timeline.end - rec.timeline.start,
        frames=len(rec.frames),
        info={"clock_offset": rec.timeline.clock_offset},
        seconds=time.perf_counter() - t0,
    )


ENGINES: tuple[str, ...] = ("batch", "stream")


def _score_batch(rec: Recording, model: MappingModel, anchors: Anchors) -> list[EventResult]:
    from reaction.features import extract

    scorer = EventScorer(model, anchors)
    source = extract(rec.frames, model.features).with_window(model.features.k, model.features.l)
    offset = rec.timeline.clock_offset
    out = []
    for e in rec.timeline.events():
        s = scorer.score(e, offset, source)
        out.append(
            EventResult(
                step=e.step,
                t=e.t,
                object=e.object,
                reward=e.reward,
                probs=None if s.probs is None else tuple(float(p) for p in s.probs),  # type: ignore[arg-type]
                windows=s.windows,
                dropped={k: int(v) for k, v in s.dropped.items() if v},
            )
        )
    return out


STREAM_CHUNK = 3
"""Frames per message in the stream engine (the live reaction node's usual size)."""


def timeline_messages(timeline: Timeline) -> tuple[list[Any], Any]:
    """The game's ``Step`` messages of a recorded timeline (what an agent reads of it: the
    times and the objects taken; no state: these are for scoring, not for acting) and its
    ``End``."""
    from app.live.protocol import End, Step

    def step(k: int, t: float, obj: str | None) -> Step:
        return Step(
            step=k, game_t=t, wall=0.0, action=0, object=obj, fallback=False, car=(1, 1),
            heading=0, objects=(), last=k == len(timeline.steps),
        )  # fmt: skip

    steps = [step(0, timeline.start, None)]
    steps += [step(i + 1, s.t, s.object) for i, s in enumerate(timeline.steps)]
    return steps, End(steps=len(timeline.steps), game_t=timeline.end, reason="done")


def _score_stream(rec: Recording, model: MappingModel, anchors: Anchors) -> list[EventResult]:
    from app.live.learner import OnlineLearner
    from app.live.protocol import Offset

    learner = OnlineLearner(model, "8x8-blank", None, anchors=anchors, seed=0)
    offset = rec.timeline.clock_offset
    frames = list(rec.frames.frames())
    first = frames[0].timestamp if frames else 0.0
    predictions = learner.on_offset(Offset(offset, 0.0, first))
    # the game publishes a step when its outcome appears: at camera time game_t + offset
    steps, end = timeline_messages(rec.timeline)
    k = 0
    for i in range(0, len(frames), STREAM_CHUNK):
        chunk = frames[i : i + STREAM_CHUNK]
        while k < len(steps) and steps[k].game_t + offset <= chunk[0].timestamp:
            predictions += learner.on_step(steps[k])
            k += 1
        predictions += learner.on_frames(chunk)
    for s in steps[k:]:
        predictions += learner.on_step(s)
    predictions += learner.on_end(end) + learner.close()
    info = {e.step: e for e in rec.timeline.events()}
    out = []
    for p in predictions:
        e = info[p.step - 1]
        out.append(EventResult(e.step, e.t, e.object, e.reward, p.probs, p.windows, p.dropped))
    return out


# --- a live session's agent, exactly ---------------------------------------------------------


@dataclass(frozen=True)
class AgentSettings:
    """What the live agent was built with (``empathic node agent``'s options), enough to
    build the same learner again. ``prior``: 6 probabilities (HYPOTHESES order)."""

    model: str = "default"
    prior: tuple[float, ...] | None = None
    policy: str = "map"
    level: str = "8x8-blank"
    anchors: str = "step"
    seed: int | None = 0
    weight: float = 1.0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["prior"] = None if self.prior is None else list(self.prior)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "settings") -> AgentSettings:
        if not isinstance(d, dict):
            raise ReplayError(f"{source}: the agent's settings must be an object")
        known = {f for f in cls.__dataclass_fields__}
        kw = {k: v for k, v in d.items() if k in known}
        try:
            kw = _checked_settings(kw)
            s = cls(**kw)
            check_anchors(s.anchors)
        except (TypeError, ValueError) as e:
            raise ReplayError(f"{source}: the agent's settings: {e}") from None
        return s


MAX_SEED = 2**63 - 1


def _checked_settings(kw: dict[str, Any]) -> dict[str, Any]:
    """Every field of AgentSettings as the live agent would have accepted it (a stored
    session's config is data: damage or a hand edit must not reach the learner)."""
    from belief import N_HYPOTHESES, check_distribution

    def number(x: Any) -> bool:
        return not isinstance(x, bool) and isinstance(x, int | float) and math.isfinite(x)

    out = dict(kw)
    for name in ("model", "level", "anchors"):
        if name in out and (not isinstance(out[name], str) or not out[name].strip()):
            raise ValueError(f"{name} must be a non-empty text, got {out[name]!r}")
    if "policy" in out and out["policy"] not in ("map", "thompson"):
        raise ValueError(f"policy must be 'map' or 'thompson', got {out['policy']!r}")
    if out.get("prior") is not None:
        prior = out["prior"]
        if not isinstance(prior, list | tuple) or len(prior) != N_HYPOTHESES:
            raise ValueError(f"prior must be a list of {N_HYPOTHESES} probabilities")
        if not all(number(p) for p in prior):
            raise ValueError(f"prior must hold finite numbers, got {list(prior)!r}")
        out["prior"] = tuple(float(p) for p in check_distribution(prior, N_HYPOTHESES, "prior"))
    if "seed" in out and out["seed"] is not None:
        seed = out["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
            raise ValueError(f"seed must be an integer from 0 to {MAX_SEED}, got {seed!r}")
    if "weight" in out and (not number(out["weight"]) or out["weight"] < 0):
        raise ValueError(f"weight must be a finite number >= 0, got {out['weight']!r}")
    return out


def replay_agent(
    messages: Iterable[tuple[str, bytes, float]],
    model: MappingModel,
    settings: AgentSettings,
    *,
    label: str = "online",
    source: str = "",
    prior: Belief | Sequence[float] | None = None,
    score: float = 0.0,
) -> EpisodeReplay:
    """Feed a live agent's consumed messages, in its order, to a new learner the way
    ``AgentNode`` does (a lockstep step is answered where the log's ``decide`` says); the
    beliefs it publishes are the trajectory. ``prior`` overrides the session's (then the
    replay answers "what if", and no longer reproduces the session). ``score``: the session's
    return, which the agent never saw (the store or the session folder has it)."""
    from app.live.learner import OnlineLearner
    from app.live.protocol import Decoder
    from app.live.recorder import true_hypothesis
    from robotaxi.level import load_level

    t0 = time.perf_counter()
    level = load_level(settings.level)
    truth = true_hypothesis(level.rewards)
    learner = OnlineLearner(
        model,
        level,
        settings.prior if prior is None else prior,
        policy=settings.policy,  # type: ignore[arg-type]
        seed=settings.seed,
        anchors=settings.anchors,  # type: ignore[arg-type]
        weight=settings.weight,
    )
    decoder = Decoder()
    trajectory: list[BeliefPoint] = []
    results: dict[int, EventResult] = {}
    step_t: dict[int, float] = {}  # game_t of every step: an event's time is its step's
    state = {"step": 0}
    last_step = None
    frames = 0

    def publish() -> None:
        b = learner.snapshot(state["step"])
        tau = None if truth is None else kendall_tau(HYPOTHESES[b.map], truth)
        trajectory.append(BeliefPoint(b.step, b.events, b.probs, b.entropy, b.map, b.tied, tau))

    def take(predictions: list) -> None:
        for p in predictions:
            t = step_t.get(p.step, math.nan)
            results[p.step] = EventResult(
                p.step,
                t,
                p.object,
                None,
                p.probs,
                p.windows,
                dict(p.dropped),
            )

    waiting = None  # a lockstep step, answered where the agent's log says it was
    for topic, payload, _wall in messages:
        if topic == "decide":
            if waiting is not None:
                with contextlib.suppress(ValueError):  # as the node: a bad step is dropped
                    learner.decide(waiting)
                    publish()
                waiting = None
            continue
        msg = decoder.decode(topic, payload)
        if msg is None:
            continue
        if topic == "step":
            state["step"] = max(state["step"], msg.step)
            last_step = msg
            step_t.setdefault(msg.step, msg.game_t)
            take(learner.on_step(msg))
            if msg.lockstep:
                waiting = msg
                continue
            try:
                learner.decide(msg)
            except ValueError:  # as the node: a step that does not fit the level is dropped
                continue
            publish()
        elif topic == "sync":
            continue
        else:
            if topic == "end":
                predictions = learner.on_end(msg)
            elif topic == "frames":
                frames += len(msg)
                predictions = learner.on_frames(msg)
            else:
                predictions = learner.on_offset(msg)
            take(predictions)
            lockstep = last_step is not None and last_step.lockstep
            if any(p.probs is not None for p in predictions) and not lockstep:
                publish()
    take(learner.close())
    publish()
    events = [results[k] for k in sorted(results)]
    return EpisodeReplay(
        label=label,
        source=source,
        mode="agent",
        events=events,
        trajectory=trajectory,
        truth=None if truth is None else truth.index,
        steps=0 if last_step is None else last_step.step,
        score=float(score),
        duration=0.0 if last_step is None else float(last_step.game_t),
        frames=frames,
        info={
            "policy": settings.policy,
            "seed": settings.seed,
            "learner": learner.stats()["counts"],
        },
        seconds=time.perf_counter() - t0,
    )


# --- loading sources -------------------------------------------------------------------------


def dataset_recordings(
    root: str | Path, participant: str | None = None, episode: str | None = None
) -> list[Recording]:
    """The episodes of a stage-1 dataset (all, one participant's, or one episode)."""
    from reaction.dataset import Dataset

    ds = Dataset.open(root)  # DatasetError names the problem
    if participant is not None:
        ds.participant(participant)  # DatasetError: no such participant
    refs = ds.episodes(participant)
    if episode is not None:
        refs = [r for r in refs if r.name == episode]
        if not refs:
            who = f"participant {participant!r}" if participant else "any participant"
            raise ReplayError(f"{root}: {who} has no episode {episode!r}")
    if not refs:
        raise ReplayError(f"{root}: no episode to replay")
    return [
        Recording(f"{r.participant}/{r.name}", str(r.path), r.frames(), r.timeline()) for r in refs
    ]


def csv_recording(frames_csv: str | Path, timeline: str | Path) -> Recording:
    """An OpenFace CSV with the timeline of what was on screen (docs/dataset.md)."""
    from reaction.openface import read_openface

    stream = read_openface(frames_csv)  # OpenFaceError names the file and line
    if not len(stream):
        raise ReplayError(f"{frames_csv}: no frames")
    return Recording(Path(frames_csv).stem, str(frames_csv), stream, Timeline.load(timeline))


def session_folder_settings(folder: Path) -> AgentSettings:
    """The agent's settings of a live session folder (its config.json)."""
    from reaction.jsonfile import read_json

    config = read_json(folder / "config.json", "session config")
    agent = (config.get("node_options") or {}).get("agent") if isinstance(config, dict) else None
    if not isinstance(agent, dict):
        raise ReplayError(f"{folder / 'config.json'}: no agent options (not a live session?)")
    return settings_from_agent_options(agent, folder / "config.json")


def settings_from_agent_options(agent: dict[str, Any], source: str | Path) -> AgentSettings:
    """:class:`AgentSettings` from the agent node's parsed options (its prior read as the
    agent reads it: a prior file must still be there, or be passed as ``--prior``)."""
    prior = read_prior(str(agent.get("prior", "uniform")))
    return AgentSettings.from_dict(
        {
            "model": agent.get("model", "default"),
            "prior": [float(p) for p in prior],
            "policy": agent.get("policy") or "map",
            "level": agent.get("level", "8x8-blank"),
            "anchors": agent.get("anchors", "step"),
            "seed": agent.get("seed", 0),
            "weight": agent.get("likelihood_weight", 1.0),
        },
        str(source),
    )


def store_recording(store: Any, episode: dict[str, Any], label: str) -> Recording:
    """A collected store episode as a recording: its frames, and a timeline from its steps
    (game clock) with the episode's clock offset (the last one measured, if none was set)."""
    eid = int(episode["id"])
    steps = store.steps(eid)
    if not steps:
        raise ReplayError(f"{store.path}: episode {eid} has no step")
    offset = episode.get("clock_offset")
    if offset is None:
        offsets = store.offsets(eid)
        if not offsets:
            raise ReplayError(f"{store.path}: episode {eid} has no clock offset")
        offset = offsets[-1]["offset"]
    timeline = Timeline(
        [
            TimelineStep(
                t=float(s["game_t"]),
                reward=float(s["reward"]),
                object=s.get("obj") or s.get("object") or None,
            )
            for s in steps
            if int(s["step"]) > 0
        ],
        clock_offset=float(offset),
        info={"store_episode": eid},
    )
    return Recording(
        label, f"{store.path}#{episode.get('session_id', '')}", store.frames(eid), timeline
    )


# --- the report ------------------------------------------------------------------------------

REPORT_FILE = "replay.json"
BELIEFS_FILE = "beliefs.csv"
EVENTS_FILE = "events.csv"
BELIEFS_COLUMNS: tuple[str, ...] = (
    "episode", "step", "events", "map", "tied", "tau", "entropy",
    *(f"p{i}" for i in range(len(HYPOTHESES))),
)  # fmt: skip
EVENTS_COLUMNS: tuple[str, ...] = (
    "episode", "step", "t", "object", "reward", "windows", "q_neg5", "q_neg1", "q_pos6", "dropped",
)  # fmt: skip


def _num(v: float | None) -> str:
    return "" if v is None else repr(float(v))


def report_json(replays: Sequence[EpisodeReplay], config: dict[str, Any]) -> str:
    """``replay.json``: the configuration and per episode its summary, trajectory and events."""
    episodes = []
    for r in replays:
        episodes.append(
            {
                **r.summary(),
                "trajectory": [asdict(p) for p in r.trajectory],
                "scored_events": [asdict(e) for e in r.events],
            }
        )
    doc = {
        "format": "empathic-replay/1",
        "config": config,
        "hypotheses": [f"h{i}: {h}" for i, h in enumerate(HYPOTHESES)],
        "episodes": episodes,
    }
    return json.dumps(doc, indent=1, allow_nan=False, default=_jsonable) + "\n"


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, np.generic):
        return v.item()
    return str(v)


def beliefs_csv(replays: Sequence[EpisodeReplay]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(BELIEFS_COLUMNS)
    for r in replays:
        for p in r.trajectory:
            w.writerow(
                [r.label, p.step, p.events, p.map, " ".join(map(str, p.tied)), _num(p.tau),
                 repr(p.entropy), *(repr(x) for x in p.probs)]
            )  # fmt: skip
    return buf.getvalue()


def events_csv(replays: Sequence[EpisodeReplay]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(EVENTS_COLUMNS)
    for r in replays:
        for e in r.events:
            q = list(e.probs) if e.probs is not None else [None, None, None]
            dropped = " ".join(f"{k}={v}" for k, v in sorted(e.dropped.items()))
            w.writerow(
                [r.label, e.step, "" if math.isnan(e.t) else repr(e.t), e.object or "",
                 "" if e.reward is None else repr(e.reward), e.windows, *(_num(x) for x in q),
                 dropped]
            )  # fmt: skip
    return buf.getvalue()


def rrd_name(label: str) -> str:
    """The .rrd file of an episode: its label made a safe file name."""
    safe = "".join(c if c.isalnum() or c in "-_." else "-" for c in label).strip("-.")
    return f"{safe or 'episode'}.rrd"


def write_rrd(path: Path, replay: EpisodeReplay, recording: Recording | None = None) -> None:
    """The episode's rerun recording, through the live session's own logging
    (:class:`app.live.viz.SessionViz`): the belief bars and series, entropy, return and tau per
    belief point on the ``step`` timeline (``wall``: the game clock from the Unix epoch), and
    for a recording the feature traces and the reward events."""
    from app.live.viz import FEATURES, SessionViz

    viz = SessionViz(rrd_name(replay.label)[:-4] or "replay", path)
    try:
        step_t: dict[int, float] = {}
        score: dict[int, float] = {}
        if recording is not None:
            total = 0.0
            for i, s in enumerate(recording.timeline.steps, start=1):
                total += s.reward
                step_t[i], score[i] = s.t, total
        for p in replay.trajectory:
            viz.log_step(
                {
                    "step": p.step,
                    "wall": step_t.get(p.step, float(p.step)),
                    "probs": list(p.probs),
                    "entropy": p.entropy,
                    "earnings": score.get(p.step, replay.score if p is replay.final else 0.0),
                    "tau": p.tau,
                }
            )
        if recording is not None:
            times = np.array([recording.timeline.start] + [s.t for s in recording.timeline.steps])
            game_t = recording.frames.timestamp - recording.timeline.clock_offset
            steps = np.clip(np.searchsorted(times, game_t, side="right") - 1, 0, None)
            from reaction.schema import AU_R_COLUMNS, POSE_COLUMNS

            values = {}
            for name in FEATURES:
                group, cols = (
                    ("pose", POSE_COLUMNS) if name in POSE_COLUMNS else ("au_r", AU_R_COLUMNS)
                )
                v = getattr(recording.frames, group)[:, cols.index(name)].astype(np.float64)
                values[name] = np.where(recording.frames.success, v, np.nan)
            for lo in range(0, len(game_t), 1024):
                hi = lo + 1024
                viz.log_features(
                    steps[lo:hi], game_t[lo:hi], {k: v[lo:hi] for k, v in values.items()}
                )
            for e in recording.timeline.events():
                viz.log_event(
                    e.step + 1, e.t, f"step {e.step + 1}: {e.object} {e.reward:+g}", e.reward
                )
    finally:
        viz.close()


# --- the stream over zenoh, at the recorded pace ------------------------------------------------


def publish_realtime(
    frames: FrameStream,
    offset: float,
    session: str,
    bus: Any,
    *,
    time_scale: float = 1.0,
    batch: float = 0.1,
    stop: Any = None,
) -> int:
    """Re-publish a recorded stream as a frame source: ``alive/reaction``, the recorded clock
    offset on ``camera/offset`` (again every second of the stream) and the frames on
    ``camera/frames`` at their recorded pace (``time_scale`` times faster), in messages of
    ``batch`` camera seconds (docs/protocol.md). Returns the frames published. ``stop``: a
    callable that ends it early when true."""
    from app.live.bus import Publishers, open_session
    from app.live.protocol import (
        MAX_FRAMES_PER_MESSAGE,
        Keys,
        Offset,
        encode,
        encode_frames,
        new_source_id,
    )

    keys = Keys(session)
    run_id = new_source_id()  # this replay is a frame source run of its own
    all_frames = list(frames.frames())
    if not all_frames:
        return 0
    zs = open_session(bus)
    pubs = Publishers(zs)
    token = None
    sent = 0
    try:
        pubs.publisher(keys.frames)
        pubs.publisher(keys.offset, express=True)
        token = zs.liveliness().declare_token(keys.alive("reaction"))
        first = all_frames[0].timestamp
        start = time.monotonic()
        next_offset = first
        i = 0
        while i < len(all_frames):
            if stop is not None and stop():
                break
            now = first + (time.monotonic() - start) * time_scale  # camera clock replayed
            if now >= next_offset:
                msg = Offset(offset, 0.0, now, source=run_id)
                pubs.put(keys.offset, encode(msg, session), express=True)
                next_offset = now + 1.0
            j = i
            while (
                j < len(all_frames)
                and all_frames[j].timestamp <= now
                and j - i < MAX_FRAMES_PER_MESSAGE
            ):
                j += 1
            if j > i:
                pubs.put(keys.frames, encode_frames(all_frames[i:j], session, run_id))
                sent += j - i
                i = j
            else:
                time.sleep(min(batch / time_scale, 0.05))
        time.sleep(0.2)  # zenoh has no flush: let the last messages leave
    finally:
        if token is not None:
            token.undeclare()
        pubs.close()
        zs.close()
    return sent


def iter_chunks(seq: Sequence[Any], n: int) -> Iterator[Sequence[Any]]:
    for i in range(0, len(seq), n):
        yield seq[i : i + n]


__all__ = [
    "DROP_REASONS",
    "PROTOCOL_VERSION",
    "AgentSettings",
    "BeliefPoint",
    "EpisodeReplay",
    "EventResult",
    "Recording",
    "ReplayError",
    "csv_recording",
    "dataset_recordings",
    "messages_protocol",
    "read_input_log",
    "replay_agent",
    "replay_recording",
    "reward_class",
]


# --- an online session into the store -------------------------------------------------------


def store_online_session(
    store: Any,
    pid: str,
    messages: Sequence[tuple[str, bytes, float]],
    config: dict[str, Any],
    *,
    level: str,
    seed: int | None,
    source: str,
    screens: dict[int, tuple[float, float]] | None = None,
    status: str = "done",
) -> tuple[int, int]:
    """Record a live session into the store from its agent's consumed messages: a session of
    kind "online" with one episode holding the raw messages (in the agent's order, for exact
    replay) and, decoded from them, the steps, reward events, frames and clock offsets. The
    agent never saw the rewards: ``screens`` gives each step's ``(reward, earnings)`` as the
    participant's screen showed them (the session's steps.csv). Returns ``(session id,
    episode id)``."""
    from app.live.protocol import Decoder
    from app.study import store as store_module

    kinds = getattr(store_module, "EPISODE_KINDS", ())
    kind = "online" if "online" in kinds else "mixed"  # the learning agent's own episode
    sid = store.start_session(pid, "online", config)
    eid = store.start_episode(
        sid, 0, name="online", kind=kind, seed=seed, level=level, skin=None, source=source,
        paid=False,
    )  # fmt: skip
    decoder = Decoder()
    screens = screens or {}
    last, earnings = None, 0.0
    offset = None
    for topic, payload, wall in messages:
        store.add_message(eid, topic, payload, wall)
        if topic == "decide":
            continue
        msg = decoder.decode(topic, payload)
        if msg is None:
            continue
        if topic == "step":
            last = msg
            reward, earnings = screens.get(msg.step, (0.0, earnings))
            state = {
                "car": list(msg.car), "heading": msg.heading,
                "objects": [list(o) for o in msg.objects], "fallback": msg.fallback,
                "earnings": earnings, "wall": msg.wall, "last": msg.last,
            }  # fmt: skip
            store.add_step(eid, msg.step, msg.game_t, str(msg.action), reward, msg.object, state)
            if msg.object is not None and reward != 0:
                store.add_event(eid, msg.step, msg.game_t, msg.object, reward, reward_class(reward))
        elif topic == "frames" and msg:
            store.add_frames(eid, msg)
        elif topic == "offset":
            store.add_offset(eid, msg.offset, msg.rtt, msg.camera_t)
            offset = msg.offset
    if offset is not None:
        store.set_clock_offset(eid, offset)
    store.finish_episode(eid, steps=0 if last is None else last.step, earnings=earnings)
    store.finish_session(sid, status)
    return sid, eid


# --- `empathic online --store`: the checks before, the import after --------------------------

SIMULATED_SOURCES: tuple[str, ...] = ("sim", "flat", "replay")
"""Frame sources that film nobody: their participant may be registered on the fly."""


def default_online_participant(source_kind: str) -> str | None:
    """``--participant``'s default: "sim" for a simulated source; a real face needs an id."""
    return "sim" if source_kind in SIMULATED_SOURCES else None


def check_online_store(
    path: Path,
    pid: str | None,
    source_kind: str,
    *,
    out: Path | None = None,
    inputs: Iterable[Path | None] = (),
) -> str:
    """Before an online session with ``--store``: the store is a file of its own (not a
    symlink, not inside the session folder ``out``, not an input), it opens (or is created)
    and reads back whole, and the participant may be recorded. A participant not in the
    store is registered only for a simulated source (nobody's face); a real one must have
    consented first (``empathic collect``). A store this check created and then refused is
    removed again. Returns the participant id; raises StoreError/CommandError."""

    from app.errors import CommandError
    from app.study.store import Store, check_pid

    if pid is None:
        raise CommandError("--participant", f"--source {source_kind} films a person: name them")
    check_pid(pid, "--participant")
    p = Path(path)
    if p.is_symlink():
        raise CommandError(p, "the store is a symbolic link; refusing to write through it")
    if out is not None and p.resolve().is_relative_to(Path(out).resolve()):
        raise CommandError(p, f"the store lies inside the session folder {out}; choose another")
    for src in inputs:
        if src is not None and p.resolve() == Path(src).resolve():
            raise CommandError(p, f"the store is also an input ({src}); choose another path")
    created = not p.exists()
    # The whole file is read once now (damage found before the session, not after it), with
    # the store's own check where it has one.
    try:
        with Store.open(p, check=True) as store:
            participant = store.participant(pid)
            if participant is None and source_kind not in SIMULATED_SOURCES:
                raise CommandError(
                    p, f"participant {pid!r} is not in the store: record their consent first"
                )
            if participant is not None and not participant["consent_data"]:
                raise CommandError(p, f"participant {pid!r} has not consented to data use")
            if participant is None:
                store.add_participant(
                    pid, consent_data=True, consent_video=False, meta={"simulated": True}
                )
    except BaseException:
        if created:  # ours: leave nothing behind
            for extra in ("", "-wal", "-shm", "-journal"):
                with contextlib.suppress(OSError):
                    Path(f"{p}{extra}").unlink()
        raise
    return pid


def finish_online_store(
    path: Path, pid: str, out: Path, *, interrupted: bool
) -> tuple[int, int] | None:
    """After an online session with ``--store``: its agent's input log into the store (see
    :func:`store_online_session`), with the session's config.json. None when the agent
    logged nothing."""
    from app.study.store import Store
    from reaction.jsonfile import read_json

    config = read_json(out / "config.json", "session config")
    log = out / INPUTS_FILE
    if not log.exists():
        return None
    messages = read_input_log(log)
    if not messages:
        return None
    agent = (config.get("node_options") or {}).get("agent") or {}
    settings = settings_from_agent_options(agent, out / "config.json")
    stored = {**config, "agent": settings.to_dict(), "session_folder": out.name}
    with Store.open(path) as store:
        return store_online_session(
            store, pid, messages, stored, level=settings.level, seed=settings.seed,
            source=str((config.get("options") or {}).get("source", "")),
            screens=read_screens(out / "steps.csv"), status="aborted" if interrupted else "done",
        )  # fmt: skip


def read_screens(steps_csv: Path) -> dict[int, tuple[float, float]]:
    """Each step's ``(reward, earnings)`` from a session's steps.csv (what the participant's
    screen showed; empty where the file is missing or a row is unreadable)."""
    out: dict[int, tuple[float, float]] = {}
    try:
        with open(steps_csv, newline="", encoding="utf-8") as f:
            for row in csv.DictReader(f):
                with contextlib.suppress(KeyError, TypeError, ValueError):
                    reward, earnings = float(row["reward"]), float(row["earnings"])
                    if math.isfinite(reward) and math.isfinite(earnings):
                        out[int(row["step"])] = (reward, earnings)
    except OSError:
        pass
    return out
