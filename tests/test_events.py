"""The one per-event path: live (frame by frame) = offline (whole episode), event by event."""

from __future__ import annotations

import numpy as np
import pytest

from app.bridges.evaluation import event_predictions, inference_threads
from reaction.dataset import Dataset
from reaction.events import (
    EventNotReadyError,
    EventScorer,
    PendingEvent,
    anchor_frames,
    camera_span,
)
from reaction.features import StreamingExtractor, extract
from reaction.mapping import load_model
from reaction.training import EpisodeData


@pytest.fixture(scope="module")
def model():
    with inference_threads():  # as evaluation runs it: tiny batches, one thread
        yield load_model()  # the packaged default mapping


@pytest.fixture(scope="module")
def episodes(tiny_dataset, model):
    """A simulated episode: its frames, and its batch features as evaluation loads them."""
    refs = Dataset.open(tiny_dataset).episodes()[:1]
    out = []
    for ref in refs:
        frames = ref.frames()
        data = EpisodeData(
            (ref.participant, ref.name), extract(frames, model.features), ref.timeline(), None
        )
        out.append((frames, data))
    return out


def live_scores(model, frames, timeline, order_seed=0, keep_frames=900):
    """What a live agent does: push frames one at a time; after each, score every pending
    event whose windows have all arrived (pending events are polled in a shuffled order, so
    nothing can depend on the order events are looked at); at the end, close and score the
    rest."""
    extractor = StreamingExtractor(model.features, keep_frames=keep_frames)
    scorer = EventScorer(model)
    offset = timeline.clock_offset
    events = timeline.events()
    pending = list(range(len(events)))
    rng = np.random.default_rng(order_seed)
    scores, scored_at = {}, {}
    for frame in frames.frames():
        extractor.push(frame)
        rng.shuffle(pending)
        for e in list(pending):
            if scorer.ready(events[e], offset, extractor):
                scores[e] = scorer.score(events[e], offset, extractor)
                scored_at[e] = extractor.frames_seen
                pending.remove(e)
    extractor.close()
    for e in pending:
        scores[e] = scorer.score(events[e], offset, extractor)
        scored_at[e] = extractor.frames_seen
    return [scores[e] for e in range(len(events))], [scored_at[e] for e in range(len(events))]


def test_live_frame_by_frame_gives_every_event_the_batch_evaluation_probabilities(model, episodes):
    for frames, episode in episodes:
        batch = event_predictions(model, episode)
        scores, _ = live_scores(model, frames, episode.timeline)
        usable = [s for s in scores if s.usable]
        assert len(usable) == len(batch.objects) > 20
        assert len(scores) - len(usable) == batch.skipped
        live = np.array([s.probs for s in usable])
        np.testing.assert_allclose(live, batch.probs, rtol=0, atol=1e-12)
        assert [s.object for s in usable] == batch.objects
        assert [s.label for s in usable] == batch.labels.tolist()
        assert [s.windows for s in usable] == batch.windows
        # the probabilities are a distribution in the class order -5, -1, +6
        np.testing.assert_allclose(live.sum(axis=1), 1.0)


def test_the_path_gives_the_same_numbers_on_a_batch_source_and_a_closed_stream(model, episodes):
    frames, episode = episodes[0]
    batch = extract(frames, model.features)
    stream = StreamingExtractor(model.features, keep_frames=len(frames))
    for frame in frames.frames():
        stream.push(frame)
    stream.close()
    scorer = EventScorer(model, anchors="onset")
    offset = episode.timeline.clock_offset
    for event in episode.timeline.events():
        a, b = scorer.score(event, offset, batch), scorer.score(event, offset, stream)
        assert a.anchors == b.anchors and a.dropped == b.dropped and a.times == b.times
        assert a.windows <= 1  # onset: one window per event
        if a.usable:
            np.testing.assert_array_equal(a.probs, b.probs)


def test_an_event_waits_for_the_frames_after_it_by_timestamp(model, episodes):
    frames, episode = episodes[0]
    offset = episode.timeline.clock_offset
    event = episode.timeline.events()[3]
    scorer = EventScorer(model)
    extractor = StreamingExtractor(model.features)
    _, end = camera_span(event, offset)
    ts = frames.timestamp
    # every frame before the step's end has arrived: the anchors are still unknown
    for i in np.flatnonzero(ts < end):
        extractor.push(frames.slice(i, i + 1).frames().__next__())
    assert scorer.anchor_frames(event, offset, extractor) is None
    assert not scorer.ready(event, offset, extractor)
    with pytest.raises(EventNotReadyError):
        scorer.score(event, offset, extractor)
    # the first frame at the step's end fixes them; the windows still need l pooled frames
    batch = extract(frames, model.features)
    expected = anchor_frames(batch, event, offset)
    n = extractor.frames_seen
    extractor.push(next(frames.slice(n, n + 1).frames()))
    assert scorer.anchor_frames(event, offset, extractor) == expected
    needed = expected[-1] + int(model.features.window_ends[-1]) + 1
    while extractor.frames_seen < needed:
        assert not scorer.ready(event, offset, extractor)
        n = extractor.frames_seen
        extractor.push(next(frames.slice(n, n + 1).frames()))
    assert scorer.ready(event, offset, extractor)
    live = scorer.score(event, offset, extractor)
    np.testing.assert_allclose(live.probs, scorer.score(event, offset, batch).probs, atol=1e-12)


def test_a_pending_event_without_a_label_is_scored_and_events_are_independent(model, episodes):
    _, episode = episodes[0]
    batch = episode.features.with_window(model.features.k, model.features.l)
    offset = episode.timeline.clock_offset
    scorer = EventScorer(model)
    events = episode.timeline.events()
    # scoring one event alone gives what it gets among the others, in any order
    for event in reversed(events[:5]):
        alone = scorer.score(PendingEvent(event.t, event.end, event.object), offset, batch)
        assert alone.label is None
        full = scorer.score(event, offset, batch)
        assert full.label == event.label
        if full.usable:
            np.testing.assert_array_equal(alone.probs, full.probs)


def test_frames_evicted_before_scoring_are_reported_not_misread(model, episodes):
    frames, episode = episodes[0]
    offset = episode.timeline.clock_offset
    scorer = EventScorer(model)
    extractor = StreamingExtractor(model.features, keep_frames=100)
    for frame in frames.frames():
        extractor.push(frame)
    extractor.close()
    first = episode.timeline.events()[0]
    score = scorer.score(first, offset, extractor)
    assert not score.usable and score.dropped["evicted"] == 1
    assert scorer.ready(first, offset, extractor)


def test_no_frames_for_an_event_and_a_feature_mismatch(model, episodes):
    _, episode = episodes[0]
    scorer = EventScorer(model)
    event = episode.timeline.events()[0]
    batch = episode.features.with_window(model.features.k, model.features.l)
    late = PendingEvent(1e6, 1e6 + 1.0, "passenger")  # long after the recording
    score = scorer.score(late, 0.0, batch)
    assert not score.usable and score.dropped["no_frames"] == 1
    other = EpisodeData(episode.key, batch.with_window(2, 3), episode.timeline, None)
    with pytest.raises(ValueError, match="features do not match"):
        scorer.score(event, episode.timeline.clock_offset, other.features)
