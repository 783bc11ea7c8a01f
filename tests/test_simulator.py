"""The simulated participant: determinism, OpenFace-like output, timing and content of reactions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from app.bridges.timelines import episode_timeline
from reaction.align import event_windows
from reaction.features import FAU_NAMES, FeatureConfig, extract
from reaction.schema import AU_R_COLUMNS
from reaction.simulator import (
    ANNOTATIONS,
    ReactionModel,
    SimulatedParticipant,
    draw_participant,
    ideal_observer,
)
from reaction.timeline import Step, Timeline
from robotaxi.agents import MixedAgent
from robotaxi.env import RobotaxiEnv
from robotaxi.episode import rollout

R = {name: i for i, name in enumerate(AU_R_COLUMNS)}


@pytest.fixture(scope="module")
def timeline():
    env = RobotaxiEnv()
    return episode_timeline(rollout(env, MixedAgent(env.level), seed=7), clock_offset=1.2)


def test_same_seed_same_frames_other_seed_other_frames(timeline):
    a = SimulatedParticipant(seed=3).watch(timeline, seed=0).frames
    b = SimulatedParticipant(seed=3).watch(timeline, seed=0).frames
    c = SimulatedParticipant(seed=4).watch(timeline, seed=0).frames
    d = SimulatedParticipant(seed=3).watch(timeline, seed=1).frames
    assert np.array_equal(a.au_r, b.au_r, equal_nan=True)
    assert np.array_equal(a.pose, b.pose, equal_nan=True)
    assert not np.array_equal(a.au_r, c.au_r, equal_nan=True)
    assert not np.array_equal(a.au_r, d.au_r, equal_nan=True)  # another episode, other noise


def test_frames_look_like_openface_output(timeline):
    session = SimulatedParticipant(seed=5).watch(timeline)
    f = session.frames
    assert np.allclose(np.diff(f.timestamp), 1 / 30, atol=1e-6)  # 30 fps
    assert f.timestamp[0] == 0.0
    # the camera covers the whole episode on its clock
    assert f.timestamp[-1] >= timeline.end + timeline.clock_offset
    ok = f.success
    assert 0 < (~ok).sum() < 0.1 * len(f)  # some frames without a face, not many
    assert np.isnan(f.au_r[~ok]).all() and np.isnan(f.pose[~ok]).all()
    au_r, au_c, pose = f.au_r[ok], f.au_c[ok], f.pose[ok]
    assert au_r.min() >= 0 and au_r.max() <= 5
    assert np.array_equal(au_r, np.round(au_r, 2))  # OpenFace's 2 decimals
    assert set(np.unique(au_c)) == {0.0, 1.0}
    assert 300 < np.median(pose[:, 2]) < 900  # the head is half a metre or so from the camera
    assert np.abs(pose[:, 3:]).max() < 1.2  # rotations in radians, not degrees
    assert session.annotations.shape == (len(f), len(ANNOTATIONS))


def test_reactions_follow_events_with_the_configured_delays():
    model = dataclasses.replace(
        ReactionModel(),
        react_prob=(1.0, 1.0, 1.0),
        anticipation_prob=0.0,
        latency_log_sd=0.0,
        expressiveness_beta=(50.0, 1.0),
        barely_reacting_share=0.0,
        near_miss_react_prob=0.0,
        idle_smile_per_min=0.0,
        idle_brow_per_min=0.0,
    )
    steps = [Step(float(t)) for t in range(1, 30)]
    steps[9] = Step(10.0, 6.0, "passenger")
    steps[19] = Step(20.0, -5.0, "parked_car")
    tl = Timeline(steps, clock_offset=2.0)
    person = SimulatedParticipant(model, seed=1)
    session = person.watch(tl)
    latency = person.params.latency_median
    (pos, neg) = sorted((r for r in session.reactions if r.cause == "event"), key=lambda r: r.onset)
    assert pos.onset == pytest.approx(10.0 + latency) and neg.onset == pytest.approx(20 + latency)
    sentiment = session.annotations[:, ANNOTATIONS.index("positive")]
    first = np.argmax(sentiment > 0)
    # camera time = game time + offset
    assert session.frames.timestamp[first] == pytest.approx(10.0 + latency + 2.0, abs=1 / 30)
    negative = session.annotations[:, ANNOTATIONS.index("negative")]
    assert session.frames.timestamp[np.argmax(negative > 0)] == pytest.approx(
        22.0 + latency, abs=1 / 30
    )


def test_reaction_onsets_stay_within_the_studied_range(timeline):
    person = SimulatedParticipant(seed=2)
    events = timeline.events()
    for seed in range(5):
        for r in person.watch(timeline, seed=seed).reactions:
            if r.cause == "event":
                delay = r.onset - events[r.event].t
                assert -2.8 <= delay <= 3.6


def test_negative_and_positive_events_differ_in_kind_and_minus_one_and_five_in_degree():
    # population averages over many simulated participants: what the facts promise
    env = RobotaxiEnv()
    counts = {c: np.zeros(len(ANNOTATIONS)) for c in (0, 1, 2)}
    reacted = {c: [0, 0] for c in (0, 1, 2)}
    for k in range(30):
        tl = episode_timeline(rollout(env, MixedAgent(env.level), seed=k))
        labels = [e.label for e in tl.events()]
        session = SimulatedParticipant(seed=100 + k).watch(tl)
        by_event = {r.event: r for r in session.reactions if r.cause == "event"}
        for e, label in enumerate(labels):
            reacted[label][1] += 1
            if e in by_event:
                reacted[label][0] += 1
                for g in by_event[e].gestures:
                    counts[label][ANNOTATIONS.index(g)] += 1
    rate = {c: counts[c] / reacted[c][0] for c in counts}
    g = ANNOTATIONS.index
    for neg in (0, 1):
        assert rate[neg][g("eyebrow_frown")] > 3 * rate[2][g("eyebrow_frown")]
        assert rate[neg][g("head_shake")] > 3 * rate[2][g("head_shake")]
        assert rate[2][g("head_nod")] > 3 * rate[neg][g("head_nod")]
    # smiles: frequent everywhere, only weakly tied to the sign
    assert 1.2 < rate[2][g("smile")] / rate[0][g("smile")] < 3
    # -5 draws reactions more often than -1
    assert reacted[0][0] / reacted[0][1] > reacted[1][0] / reacted[1][1] + 0.1


def test_some_participants_barely_react():
    model = ReactionModel()
    people = [draw_participant(model, seed) for seed in range(200)]
    barely = [p for p in people if p.barely_reacts]
    assert 0.08 < len(barely) / len(people) < 0.25
    assert (
        max(p.expressiveness for p in barely) < 0.2 < np.median([p.expressiveness for p in people])
    )


def test_reactions_are_visible_in_the_features(timeline):
    # windows after +6 events carry more brow raise / smile, after -5 more frown: on average
    config = FeatureConfig()
    fau = {0: [], 2: []}
    for seed in range(6):
        session = SimulatedParticipant(seed=seed).watch(timeline)
        w = event_windows(
            extract(session.frames, config), timeline, timeline.clock_offset, anchors="onset"
        )
        for c in fau:
            fau[c].append(w.fau[w.label == c].max(axis=1))
    pos, neg = np.concatenate(fau[2]).mean(0), np.concatenate(fau[0]).mean(0)
    col = {n: i for i, n in enumerate(FAU_NAMES)}
    assert neg[col["AU04_r"]] > pos[col["AU04_r"]] + 0.1
    assert pos[col["AU02_r"]] > neg[col["AU02_r"]] + 0.05


def test_ideal_observer_is_informative_but_no_giveaway():
    out = ideal_observer(participants=40, events_per_class=20, seed=1)
    assert 0.45 < out["balanced_accuracy"] < 0.8


def test_model_round_trips_and_refuses_unknown_parameters():
    m = ReactionModel()
    assert ReactionModel.from_dict(m.to_dict()) == m
    with pytest.raises(ValueError, match="unknown reaction model parameter"):
        ReactionModel.from_dict({"smile_rate": 3})


@pytest.mark.parametrize(
    ("change", "problem"),
    [
        ({"fps": 0}, "'fps' must be a number within 1-240"),
        ({"fps": 1e9}, "'fps' must be a number within 1-240"),
        ({"react_prob": (0.5, 0.5, 1.5)}, "'react_prob' must be numbers within 0-1"),
        ({"blink_per_min": float("inf")}, "'blink_per_min' must be a"),
        ({"duration_range": (3.0, 1.0)}, "'duration_range' is a range (low, high)"),
        ({"intensity_jitter": (1.0, 1.0)}, "'intensity_jitter' is a range"),
        ({"onset_range": (0.5, 3.0)}, "'onset_range' must run from before the event"),
        ({"gestures_negative": {"smile": 0.5}}, "must map each of smile"),
        ({"gestures_positive": {**ReactionModel().gestures_positive, "pout": 2}}, "['pout']"),
    ],
)
def test_model_parameters_are_range_checked(change, problem):
    # values that would hang the generator, exhaust memory or leave OpenFace's ranges
    with pytest.raises(ValueError) as info:
        ReactionModel(**change)
    assert problem in str(info.value)
    with pytest.raises(ValueError) as info:
        ReactionModel.from_dict(
            {k: list(v) if isinstance(v, tuple) else v for k, v in change.items()}
        )
    assert problem in str(info.value)


# --- parameters of other populations (each at its default leaves today's draws alone) ------


def _crash_timeline() -> Timeline:
    steps = [Step(float(t)) for t in range(1, 60)]
    for t in (10, 20, 30, 40, 50):
        steps[t - 1] = Step(float(t), -5.0, "parked_car")
    return Timeline(steps, clock_offset=1.0)


def test_amused_participants_smile_at_crashes():
    model = dataclasses.replace(
        ReactionModel(),
        amused_share=1.0,
        amused_prob=(1.0, 0.0, 0.0),
        react_prob=(1.0, 1.0, 1.0),
        expressiveness_beta=(50.0, 1.0),
        barely_reacting_share=0.0,
    )
    tl = _crash_timeline()
    person = SimulatedParticipant(model, seed=4)
    assert person.params.amused and person.params.to_dict()["amused"] is True
    session = person.watch(tl)
    crashes = [r for r in session.reactions if r.cause == "event"]
    assert len(crashes) == 5
    assert all("smile" in r.gestures and r.sentiment == "positive" for r in crashes)
    # the annotators would see a smiling, positive face after the crash
    ann = session.annotations
    assert ann[:, ANNOTATIONS.index("positive")].any()
    assert not ann[:, ANNOTATIONS.index("negative")].any()
    # nobody is amused in the default population, and participant.json does not say so
    plain = SimulatedParticipant(dataclasses.replace(model, amused_share=0.0), seed=4)
    assert not plain.params.amused and "amused" not in plain.params.to_dict()
    assert all(r.sentiment == "negative" for r in plain.watch(tl).reactions if r.cause == "event")


def test_the_amused_share_is_the_share_of_amused_participants():
    model = ReactionModel(amused_share=0.3)
    amused = sum(draw_participant(model, seed).amused for seed in range(400))
    assert 0.22 < amused / 400 < 0.38


def test_new_parameters_at_their_defaults_change_no_draw():
    # an amused share, a latency spread and garbage on lost frames, all at their defaults,
    # must give the frames and participants of the model without them (the same stream)
    base = ReactionModel()
    explicit = ReactionModel(amused_share=0.0, latency_person_log_sd=0.25, lost_frame_garbage=False)
    a = SimulatedParticipant(base, seed=9)
    b = SimulatedParticipant(explicit, seed=9)
    assert a.params == b.params
    tl = _crash_timeline()
    fa, fb = a.watch(tl).frames, b.watch(tl).frames
    assert np.array_equal(fa.au_r, fb.au_r, equal_nan=True)
    # a participant's amusement is drawn from a stream of its own: the rest stays the same
    c = draw_participant(dataclasses.replace(base, amused_share=0.999), 9)
    assert c.amused and dataclasses.replace(c, amused=False) == a.params


def test_lost_frames_can_carry_garbage_that_every_reader_ignores(tmp_path):
    from reaction.openface import read_openface, write_openface

    model = ReactionModel(lost_frame_garbage=True, face_lost_per_min=6.0)
    tl = _crash_timeline()
    frames = SimulatedParticipant(model, seed=2).watch(tl).frames
    lost = ~frames.success
    assert lost.sum() > 30
    values = np.concatenate([frames.pose, frames.au_r, frames.au_c], axis=1)
    assert np.isfinite(values).all()  # no blanks: zeros or junk
    assert (np.abs(frames.pose[lost, 0]) > 1e5).any()  # a head kilometres away
    assert (frames.au_r[lost] > 5).any() and (frames.pose[lost] == 0).all(axis=1).any()
    # the features do not see them: the same as with the lost frames blanked
    blank = dataclasses.replace(
        frames,
        pose=np.where(lost[:, None], np.nan, frames.pose),
        au_r=np.where(lost[:, None], np.nan, frames.au_r),
        au_c=np.where(lost[:, None], np.nan, frames.au_c),
    )
    config = FeatureConfig()
    got, want = extract(frames, config), extract(blank, config)
    for name in ("fau", "head", "face"):
        assert np.isfinite(getattr(got, name)).all()
        assert np.array_equal(getattr(got, name), getattr(want, name)), name
    # and the file round trip reads them as lost
    write_openface(frames, tmp_path / "f.csv")
    back = read_openface(tmp_path / "f.csv")
    assert np.array_equal(back.success, frames.success) and np.isnan(back.pose[lost]).all()
    # without the parameter lost frames stay blank, as before
    plain = SimulatedParticipant(ReactionModel(face_lost_per_min=6.0), seed=2).watch(tl).frames
    assert np.isnan(plain.pose[~plain.success]).all()


def test_the_ideal_observer_knows_who_is_amused():
    # all classes alike but for the amused: every reaction to -5 and -1 is amusement (a smile
    # for sure, else positive habits), reactions to +6 are the usual positive ones. The ideal
    # observer then reads a smile as -5 or -1 (tied) and a face without a smile as +6; an
    # observer that ignored the amusement would read both as +6.
    model = ReactionModel(
        amused_share=1.0,
        amused_prob=(1.0, 1.0, 0.0),
        react_prob=(0.8, 0.8, 0.8),
        intensity=(0.8, 0.8, 0.8),
    )
    out = ideal_observer(model, participants=40, events_per_class=30, seed=2)
    assert abs(out["recall_-5"] - out["recall_-1"]) < 0.05  # indistinguishable
    assert out["recall_-5"] > 0.35 and out["recall_-5"] > out["recall_+6"]
    # nobody amused: the negative habits give -5 and -1 away against +6
    plain = ideal_observer(
        dataclasses.replace(model, amused_share=0.0), participants=40, events_per_class=30, seed=2
    )
    assert plain["balanced_accuracy"] > out["balanced_accuracy"] + 0.05


@pytest.mark.parametrize(
    ("change", "problem"),
    [
        ({"amused_share": 1.5}, "'amused_share' must be a number within 0-1"),
        ({"amused_prob": (0.5, -0.1, 0.0)}, "'amused_prob' must be numbers within 0-1"),
        ({"latency_person_log_sd": -1.0}, "'latency_person_log_sd' must be a number"),
        ({"lost_frame_garbage": 1}, "'lost_frame_garbage' must be true or false"),
    ],
)
def test_new_parameters_are_checked(change, problem):
    with pytest.raises(ValueError, match=problem.replace("(", r"\(")):
        ReactionModel(**change)
    with pytest.raises(ValueError):
        ReactionModel.from_dict(
            {k: list(v) if isinstance(v, tuple) else v for k, v in change.items()}
        )
