"""The online learner (no zenoh): live scoring = offline scoring, fair first rankings, Thompson
draws that follow the posterior, and events that never block."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from app.bridges.evaluation import event_predictions, inference_threads
from app.live.game_loop import GameLoop
from app.live.learner import NO_OFFSET, OnlineLearner
from app.live.protocol import End, Offset, Step
from app.study.replay import timeline_messages
from belief import HYPOTHESES, SECOND_BEST, Belief, hypothesis_index, prior_probs
from reaction.dataset import Dataset
from reaction.events import EventScorer
from reaction.features import extract
from reaction.mapping import load_model
from reaction.schema import FrameStream
from reaction.training import EpisodeData
from robotaxi.level import load_level

LEVEL = "8x8-blank"


@pytest.fixture(scope="module")
def model():
    with inference_threads():  # as the agent node runs it: one thread
        yield load_model()


@pytest.fixture(scope="module")
def episode(tiny_dataset):
    """A simulated participant watching an episode: (frames, timeline)."""
    ref = Dataset.open(tiny_dataset).episodes()[0]
    return ref.frames(), ref.timeline()


def step_messages(timeline) -> list[Step]:
    """The game's step messages for a timeline (what the agent reads: times and objects)."""
    return timeline_messages(timeline)[0]


def end_message(timeline) -> End:
    return timeline_messages(timeline)[1]


def event_steps(timeline) -> list[int]:
    """The step numbers of the timeline's reward events (what predictions are keyed by)."""
    return [e.step + 1 for e in timeline.events()]


def announce(learner, timeline, upto: int | None = None) -> list:
    """Every step (and the end) of a timeline at once, or the steps up to ``upto``."""
    steps = step_messages(timeline)
    preds = []
    for s in steps if upto is None else steps[: upto + 1]:
        preds += learner.on_step(s)
    if upto is None:
        preds += learner.on_end(end_message(timeline))
    return preds


def offline(model, frames, timeline, anchors="step"):
    data = EpisodeData(("P", "e"), extract(frames, model.features), timeline, None)
    return event_predictions(model, data, anchors)


def feed(learner, timeline, frames, offset, seed=0, max_chunk=1024, offset_at=0):
    """Frames in random-sized chunks (1..max_chunk, a message's limit); each step when a live
    game would publish it, some of them late (and the ones after it with it: steps come in
    order), then the end; the offset after ``offset_at`` frames. Returns every prediction,
    then the close()'s."""
    rng = np.random.default_rng(seed)
    fl = list(frames.frames()) if isinstance(frames, FrameStream) else list(frames)
    queue = [*step_messages(timeline), end_message(timeline)]
    preds, i = [], 0
    if offset_at == 0 and offset is not None:
        preds += learner.on_offset(offset)
    shift = timeline.clock_offset

    def publish(msg) -> list:
        return learner.on_end(msg) if isinstance(msg, End) else learner.on_step(msg)

    before = -np.inf  # the previous chunk's start
    while i < len(fl):
        now = fl[i].timestamp
        # now and then the steps that came due during the last chunk come a chunk later
        upto = before if rng.random() < 0.2 else now
        while queue and queue[0].game_t + shift <= upto:
            preds += publish(queue.pop(0))
        before = now
        n = int(rng.integers(1, max_chunk + 1))
        if offset is not None and i < offset_at <= i + n:
            preds += learner.on_frames(fl[i:offset_at])
            preds += learner.on_offset(offset)
            preds += learner.on_frames(fl[offset_at : i + n])
        else:
            preds += learner.on_frames(fl[i : i + n])
        i += n
    for msg in queue:
        preds += publish(msg)
    return preds + learner.close()


def by_step(preds):
    out = {p.step: p for p in preds}
    assert len(out) == len(preds), "one prediction per event"
    return out


@pytest.mark.parametrize("seed,max_chunk", [(0, 1), (1, 7), (2, 300), (3, 1024)])
def test_live_chunks_give_the_offline_probabilities_and_belief(model, episode, seed, max_chunk):
    frames, timeline = episode
    batch = offline(model, frames, timeline)
    events = event_steps(timeline)
    learner = OnlineLearner(model, LEVEL, None, seed=0)
    # the offset arrives a while after the frames started: nothing may be lost meanwhile
    preds = by_step(feed(learner, timeline, frames, Offset(timeline.clock_offset, 0.001, 0.5),
                         seed=seed, max_chunk=max_chunk, offset_at=400))  # fmt: skip
    assert sorted(preds) == events and learner.pending == 0
    usable = [preds[k] for k in events if preds[k].probs is not None]
    assert len(usable) == len(batch.objects) > 20
    assert len(events) - len(usable) == batch.skipped
    np.testing.assert_allclose([p.probs for p in usable], batch.probs, rtol=0, atol=1e-12)
    assert [p.windows for p in usable] == batch.windows
    assert [p.object for p in usable] == batch.objects
    # the belief after all events is the offline belief (event by event from the prior)
    expected = Belief.uniform()
    for obj, p in zip(batch.objects, batch.probs, strict=True):
        expected.update(obj, p)
    np.testing.assert_allclose(learner.belief.log_probs, expected.log_probs, atol=1e-12)
    assert learner.updates == len(usable)
    snap = learner.snapshot(200)
    assert snap.events == len(usable) and snap.map in snap.tied
    np.testing.assert_allclose(snap.probs, expected.probs, atol=1e-12)
    assert all(p.wall_latency_ms >= 0 for p in preds.values())
    # no decision was taken here: nothing can have been late for one
    assert all(p.late_steps == 0 and p.late_s == 0 for p in preds.values())


def test_onset_anchors_match_offline_too(model, episode):
    frames, timeline = episode
    batch = offline(model, frames, timeline, anchors="onset")
    learner = OnlineLearner(model, LEVEL, None, anchors="onset")
    offset = Offset(timeline.clock_offset, 0.0, 0.0)
    preds = by_step(feed(learner, timeline, frames, offset, seed=5, max_chunk=50))
    usable = [p for _, p in sorted(preds.items()) if p.probs is not None]
    np.testing.assert_allclose([p.probs for p in usable], batch.probs, rtol=0, atol=1e-12)
    assert all(p.windows == 1 for p in usable)


def test_a_gap_in_the_frames_blocks_no_later_event(model, episode):
    """The frame source is down for a while: the events of the gap are unusable (belief
    unchanged), every later one is scored as offline scoring of the same frames scores it."""
    frames, timeline = episode
    offset = timeline.clock_offset
    events = timeline.events()
    ts = frames.timestamp
    lo = int(np.searchsorted(ts, events[5].t + offset - 1.0))
    hi = int(np.searchsorted(ts, events[9].end + offset + 1.0))
    gapped = FrameStream.concatenate([frames.slice(0, lo), frames.slice(hi, len(frames))])
    batch = offline(model, gapped, timeline)
    learner = OnlineLearner(model, LEVEL, None)
    preds = by_step(feed(learner, timeline, gapped, Offset(offset, 0.0, 0.0), seed=4, max_chunk=90))
    gap = [preds[e.step + 1] for e in events[6:9]]
    assert all(p.probs is None and p.windows == 0 for p in gap)
    assert all(p.dropped.get("no_frames") or p.dropped.get("not_covered") for p in gap)
    usable = [preds[e.step + 1] for e in events if preds[e.step + 1].probs is not None]
    np.testing.assert_allclose([p.probs for p in usable], batch.probs, rtol=0, atol=1e-12)
    # scored as the stream went, not all at the end: the gap's events resolved with the frames
    # after it (the close() at the end scores none of them)
    learner2 = OnlineLearner(model, LEVEL, None)
    learner2.on_offset(Offset(offset, 0.0, 0.0))
    announce(learner2, timeline, upto=events[11].step + 2)
    learner2.on_frames(list(gapped.slice(0, lo + 400).frames()))
    assert learner2.pending == 0


def batch_scores(model, frames, timeline, offset):
    """Every event's probabilities (None if unusable) by the batch per-event path, by step."""
    scorer, source = EventScorer(model), extract(frames, model.features)
    return {e.step + 1: scorer.score(e, offset, source).probs for e in timeline.events()}


def test_a_restarted_frame_source_with_a_new_clock(model, episode):
    """The reaction node is killed and restarted: its camera clock starts again near 0 and it
    measures a new offset. Events of the old clock are scored from the old frames, later ones
    (the gap's: unusable) from the new source's, each as batch scoring of those frames scores
    it; the new offset may come before or after the new frames."""
    frames, timeline = episode
    offset = timeline.clock_offset
    events = timeline.events()
    ts = frames.timestamp
    cut = int(np.searchsorted(ts, events[5].t + offset))
    back = int(np.searchsorted(ts, events[9].t + offset))
    first, second = frames.slice(0, cut), frames.slice(back, len(frames))
    shift = float(second.timestamp[0]) - 0.2  # the new camera clock reads 0.2 at its start
    second = dataclasses.replace(second, timestamp=second.timestamp - shift)
    new_offset = offset - shift
    old = batch_scores(model, first, timeline, offset)
    new = batch_scores(model, second, timeline, new_offset)
    for new_offset_first in (True, False):
        learner = OnlineLearner(model, LEVEL, None)
        learner.on_offset(Offset(offset, 0.001, float(ts[50])))
        preds = announce(learner, timeline)
        preds += learner.on_frames(list(first.frames()))
        if new_offset_first:  # measured before its first frame
            preds += learner.on_offset(Offset(new_offset, 0.001, 0.1))
        fl = list(second.frames())
        preds += learner.on_frames(fl[:100])
        if not new_offset_first:
            preds += learner.on_offset(Offset(new_offset, 0.001, 3.5))
        preds += learner.on_frames(fl[100:])
        preds = by_step(preds + learner.close())
        assert learner.counts["clock restarts"] == 1 and len(preds) == len(events)
        for e in events:
            expected = old if e.t + offset <= first.timestamp[-1] else new
            got = preds[e.step + 1].probs
            if expected[e.step + 1] is None:
                assert got is None, e.step
            else:
                np.testing.assert_allclose(got, expected[e.step + 1], rtol=0, atol=1e-12)
        assert all(preds[e.step + 1].probs is None for e in events[5:9])  # the gap
        assert sum(preds[e.step + 1].probs is not None for e in events[:5]) >= 2
        assert sum(preds[e.step + 1].probs is not None for e in events[9:]) > 20


def test_events_without_an_offset_wait_and_are_unusable_at_the_end(model, episode):
    frames, timeline = episode
    learner = OnlineLearner(model, LEVEL, None)
    events = event_steps(timeline)[:5]
    steps = step_messages(timeline)
    preds = announce(learner, timeline, upto=events[-1] + 1)
    preds += learner.on_frames(list(frames.slice(0, 2000).frames()))
    assert preds == [] and learner.pending == 5
    preds = learner.close()
    assert [p.step for p in preds] == events
    assert all(p.probs is None and p.dropped == {NO_OFFSET: 1} for p in preds)
    np.testing.assert_array_equal(learner.belief.probs, Belief.uniform().probs)
    # an event after the end is scored at once (when the step after it comes)
    learner.on_step(dataclasses.replace(steps[events[0]], step=998))
    late = learner.on_step(dataclasses.replace(steps[0], step=999, game_t=9999.0))
    assert len(late) == 1 and late[0].step == 998 and late[0].probs is None


def test_an_event_whose_frames_were_evicted_is_scored_at_once(model, episode):
    frames, timeline = episode
    learner = OnlineLearner(model, LEVEL, None, keep_frames=300)
    learner.on_offset(Offset(timeline.clock_offset, 0.0, 0.0))
    learner.on_frames(list(frames.slice(0, 3000).frames()))
    first = event_steps(timeline)[0]
    steps = step_messages(timeline)
    assert learner.on_step(steps[first]) == []  # its event ends with the next step
    (p,) = learner.on_step(steps[first + 1])
    assert p.step == first and p.probs is None and p.dropped == {"evicted": 1}
    assert learner.on_step(steps[first + 1]) == [] and learner.counts["steps again"] == 1


# --- acting --------------------------------------------------------------------------------


def game_steps(n=40, seed=3):
    """Step messages of a real game loop (keep direction every step)."""
    loop = GameLoop(load_level(LEVEL), steps=n, period=0.75, seed=seed)
    steps = [loop.start()]
    for k in range(1, n + 1):
        steps.append(loop.advance(loop.due(k)).step)
    return steps


def test_the_first_ranking_is_a_fair_pick_among_the_prior_ties(model):
    step0 = game_steps(1)[0]
    counts = np.zeros(len(HYPOTHESES), dtype=int)
    n = 600
    for seed in range(n):
        learner = OnlineLearner(model, LEVEL, None, seed=seed)
        action = learner.decide(step0)
        assert action.step == 1 and action.ranking == learner.ranking
        counts[action.ranking] += 1
    # each index 1/6: 100 expected, sd ~9.1; 60..140 is over 4 sd
    assert counts.min() >= 60 and counts.max() <= 140, counts
    # a prior with a clear MAP: that one, never the truth by default
    learner = OnlineLearner(model, LEVEL, prior_probs("second_best", 0.9), seed=0)
    assert learner.decide(step0).ranking == hypothesis_index(SECOND_BEST)


def test_map_is_sticky_while_tied_and_the_plan_is_the_ranking_agents(model):
    from app.bridges.rankings import ranking_agent
    from app.live.game_loop import state_from_step

    steps = game_steps(30)
    learner = OnlineLearner(model, LEVEL, None, seed=11)
    level = load_level(LEVEL)
    actions = [learner.decide(s) for s in steps]
    assert len({a.ranking for a in actions}) == 1  # a uniform belief stays tied: kept
    assert [a.step for a in actions] == [s.step + 1 for s in steps]
    agent = ranking_agent(level, actions[0].ranking)
    assert [a.action for a in actions] == [agent.act(state_from_step(level, s)) for s in steps]
    # the same step asked again: the same answer, no new draw
    assert learner.decide(steps[-1]) == actions[-1]
    # evidence that breaks the tie moves the agent to the MAP
    learner.belief.update("parked_car", [0.0, 0.0, 1.0])  # parked car +6: ranks it first
    top = learner.belief.map_ties()
    again = learner.decide(steps[5])
    assert again.ranking in top and learner.snapshot(5).map == again.ranking


def test_thompson_samples_follow_the_posterior(model):
    probs = np.array([0.4, 0.25, 0.15, 0.1, 0.06, 0.04])
    learner = OnlineLearner(model, LEVEL, probs, policy="thompson", seed=7)
    n = 6000
    draws = np.bincount([learner.next_ranking() for _ in range(n)], minlength=6)
    sd = np.sqrt(n * probs * (1 - probs))
    assert np.all(np.abs(draws - n * probs) < 4.5 * sd), draws
    # and decide() plans with the sample it drew
    step = game_steps(1)[0]
    rankings = {learner.decide(dataclasses.replace(step, step=k)).ranking for k in range(60)}
    assert len(rankings) > 2
    # independent seeds give independent draws; the same seed the same ones
    again = OnlineLearner(model, LEVEL, probs, policy="thompson", seed=7)
    other = OnlineLearner(model, LEVEL, probs, policy="thompson", seed=8)
    a = [again.next_ranking() for _ in range(50)]
    b = [other.next_ranking() for _ in range(50)]
    fresh = OnlineLearner(model, LEVEL, probs, policy="thompson", seed=7)
    assert a == [fresh.next_ranking() for _ in range(50)] and a != b


def test_decide_latency_is_reported(model, capsys):
    steps = game_steps(200, seed=5)
    learner = OnlineLearner(model, LEVEL, None, seed=0)
    for i, s in enumerate(steps):
        if i % 10 == 5:  # a belief update every few steps makes the agent replan
            learner.belief.update("passenger", [0.3, 0.3, 0.4])
        learner.decide(s)
    st = learner.stats()
    assert st["decisions"] == len(steps)
    with capsys.disabled():
        print(
            f"\n  decide(): p50 {st['decide_p50_ms']:.3f} ms, p99 {st['decide_p99_ms']:.3f} ms"
            f" over {len(steps)} steps"
        )


def test_bad_arguments_and_a_step_off_the_level(model):
    with pytest.raises(ValueError, match="policy"):
        OnlineLearner(model, LEVEL, None, policy="greedy")
    with pytest.raises(ValueError, match="anchors"):
        OnlineLearner(model, LEVEL, None, anchors="peak")
    learner = OnlineLearner(model, LEVEL, None)
    step = game_steps(1)[0]
    with pytest.raises(ValueError, match="step 0"):
        learner.decide(dataclasses.replace(step, car=(0, 0)))  # a wall
    assert learner.ranking is None and learner.counts["decisions"] == 0


def test_updates_that_miss_a_decision_are_counted_late(model, episode):
    """In real time a decision never waits: an update whose windows had closed before a step
    was decided, but whose frames came after, is late by the decisions it missed. A source
    that declares its lag is not late by design."""
    frames, timeline = episode
    offset = timeline.clock_offset
    fl = list(frames.frames())

    def session(delay: float, declared: float) -> list:
        learner = OnlineLearner(model, LEVEL, None, seed=0)
        learner.on_offset(Offset(offset, 0.0, 0.0, lag=declared))
        preds, i = [], 0
        for s in step_messages(timeline):
            j = i
            while j < len(fl) and fl[j].timestamp <= s.game_t + offset - delay:
                j += 1
            preds += learner.on_frames(fl[i:j]) + learner.on_step(s)
            i = j
            learner.decide(s)
        preds += learner.on_frames(fl[i:]) + learner.on_end(end_message(timeline))
        return [p for p in preds + learner.close() if p.probs is not None]

    prompt = session(0.0, 0.0)
    assert len(prompt) > 20 and all(p.late_steps == 0 and p.late_s == 0 for p in prompt)
    slow = session(3.0, 0.0)  # frames 3 s behind, undeclared: 2-5 steps of 0.79-1.17 s
    assert [p.probs for p in slow] == [p.probs for p in prompt]  # late, not lost
    # (the final step's event closes after the last decision: it cannot be late)
    before_end = [p for p in slow if p.step < len(timeline.steps)]
    late = [p.late_steps for p in before_end]
    assert min(late) >= 2 and max(late) <= 5 and all(0 < p.late_s <= 3.0 for p in before_end)
    declared = session(3.0, 3.0)  # the same frames from a source that says it lags 3 s
    assert sum(p.late_steps for p in declared) == 0
