"""The agent node: learns the reward ranking from the frames on the bus, and acts.

It subscribes to the game's steps and end (never to the participant's side, ``screen/*``:
the rewards are not the agent's to know), and to the frame source's frames, clock offset and
syncs; it publishes an ``Action`` for every ``Step`` (the next step's), a ``Prediction`` for
every scored reward event and a ``BeliefState`` after every step (and, in real time, after
every belief update; see docs/protocol.md). The learning and the decisions are
:class:`app.live.learner.OnlineLearner`; this module only wires it to zenoh.

In a lockstep session (``Step.lockstep``) the answer to step ``k`` waits until the frame
source's ``Sync`` for step ``k`` and every frame it counts have arrived (at most
``--sync-timeout`` real seconds; not at all while the frame source is gone), so the decision
uses exactly the updates whose windows closed by then, at any speed. A decision taken without
its sync is counted: that session is not reproducible.

Threads: zenoh's callbacks only put the raw payloads into a queue; the thread that calls
:func:`run` is the one worker, which decodes, owns the learner and publishes, so nothing races.
Steps (whose answer has a deadline) and liveliness changes jump the queue; everything else
keeps its arrival order, so ``End`` comes after the frames that arrived before it.

The reaction node's liveliness is watched: when it goes (killed, machine gone) the gap is
logged on stderr and the agent keeps acting on its current belief; when it comes back, the
length of the gap in steps is logged. On ``End`` the node waits a short grace for the frames
the last events' windows still need, scores what is left, publishes the final belief and exits
0; SIGTERM/SIGINT do the same without the grace.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import itertools
import queue
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any, TextIO

from app.argtypes import float_in
from app.errors import EXIT_VERDICT
from app.live.bus import LINGER_S, BusConfig, Publishers, bus_config_from_args, open_session
from app.live.learner import POLICIES, OnlineLearner
from app.live.prior import read_prior
from app.live.protocol import BeliefState, Keys, Prediction, Step, Sync, drops_line, encode
from app.live.signals import install_stop_signals
from reaction.events import ANCHOR_RULES

NAME = "agent"
SUBSCRIBED: tuple[str, ...] = ("step", "frames", "offset", "sync", "end")
DEFAULT_END_GRACE = 3.0  # game seconds: the frames after the last step that its window needs
DEFAULT_SYNC_TIMEOUT = 10.0  # real seconds a lockstep decision waits for the frame source
DEFAULT_LIKELIHOOD_WEIGHT = 1.0
NOT_A_STATE = "does not fit the level"
_POLL_S = 0.1  # how often the worker looks at the stop flag while the queue is empty


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The agent's own options (the CLI adds --session, the bus options, --time-scale, --seed)."""
    g = p.add_argument_group("agent")
    g.add_argument(
        "--model",
        default="default",
        metavar="default|PATH",
        help="the reaction mapping (default: the packaged one)",
    )
    g.add_argument(
        "--prior",
        default="uniform",
        metavar="uniform|FILE",
        help="the belief's prior: uniform, or a JSON file holding 6 probabilities in"
        ' belief.HYPOTHESES order or an object such as {"kind": "second_best", "p": 0.9}'
        " (default uniform)",
    )
    g.add_argument(
        "--policy",
        choices=POLICIES,
        default="map",
        help="plan with the MAP ranking (ties broken fairly) or a Thompson sample (default map)",
    )
    g.add_argument(
        "--likelihood-weight",
        type=float_in(0.0, 10.0),
        default=DEFAULT_LIKELIHOOD_WEIGHT,
        metavar="W",
        help="each event moves the belief by W times its log-likelihood (default"
        f" {DEFAULT_LIKELIHOOD_WEIGHT:g}); below 1 tempers it: one person's events are not"
        " independent, and untempered the belief grows over-confident",
    )
    g.add_argument(
        "--level", default="8x8-blank", help="the game's level: must match the game node's"
    )
    g.add_argument(
        "--anchors",
        choices=ANCHOR_RULES,
        default="step",
        help="windows per event: every pooled frame of its step, or its onset only (default step)",
    )
    g.add_argument(
        "--end-grace",
        type=float_in(0, 60),  # longer would hold a finished session open for nothing
        default=DEFAULT_END_GRACE,
        metavar="SECONDS",
        help="after End, wait this long (game time) for the frames the last events need"
        f" (default {DEFAULT_END_GRACE:g})",
    )
    g.add_argument(
        "--sync-timeout",
        type=float_in(0, 3600, lo_open=True),
        default=DEFAULT_SYNC_TIMEOUT,
        metavar="SECONDS",
        help="in a lockstep session, real seconds a decision waits for the frame source's"
        f" frames before it is taken without them (default {DEFAULT_SYNC_TIMEOUT:g})",
    )
    g.add_argument(
        "--record-inputs",
        type=Path,
        default=None,
        metavar="FILE",
        help="write every message the agent consumed to FILE, in the order it consumed them"
        " (what `empathic replay` needs to reproduce the session's beliefs exactly); FILE"
        " must be new (or --force)",
    )
    g.add_argument("--force", action="store_true", help="replace an existing --record-inputs FILE")


def run(args: argparse.Namespace) -> int:
    """Run the agent until the game's End (or SIGTERM/SIGINT); 0 on a clean end."""
    from reaction.mapping import load_model  # torch: imported when the node runs

    # Everything that can be refused is checked before the session opens.
    record = getattr(args, "record_inputs", None)
    if record is not None:
        from app.outputs import check_output
        from robotaxi.level import level_file

        inputs = [level_file(args.level), None if args.prior == "uniform" else Path(args.prior)]
        from reaction.mapping import is_default_name

        inputs.append(None if is_default_name(args.model) else Path(args.model))
        check_output(record, inputs=inputs, force=getattr(args, "force", False), what="input log")
    model = load_model(args.model)
    prior = read_prior(args.prior)
    learner = OnlineLearner(
        model, args.level, prior, policy=args.policy, seed=args.seed, anchors=args.anchors,
        weight=getattr(args, "likelihood_weight", DEFAULT_LIKELIHOOD_WEIGHT),
    )  # fmt: skip
    node = AgentNode(
        learner,
        Keys(args.session),
        bus_config_from_args(args),
        time_scale=getattr(args, "time_scale", 1.0) or 1.0,
        end_grace=getattr(args, "end_grace", DEFAULT_END_GRACE),
        sync_timeout=getattr(args, "sync_timeout", DEFAULT_SYNC_TIMEOUT),
    )
    import gc

    import torch

    torch.set_num_threads(1)  # one event's few windows gain nothing from more threads
    # The model and torch are loaded for good: move them out of the collector's sight, so a
    # full collection mid-session scans only what the session allocates (such pauses were
    # the outliers of the event -> belief latency).
    gc.collect()
    gc.freeze()
    if getattr(args, "record_inputs", None) is None:
        return node.run()
    from app.live.input_log import InputLog

    node.inputs = InputLog(args.record_inputs, replace=getattr(args, "force", False))
    try:
        return node.run()
    except BaseException:
        if node.inputs.count == 0:  # the bus never opened: leave no empty log behind
            node.inputs.close()
            with contextlib.suppress(OSError):
                Path(args.record_inputs).unlink()
        raise
    finally:
        node.inputs.close()


class AgentNode:
    """The agent's zenoh wiring around an :class:`OnlineLearner` (see the module docstring).

    ``run()`` blocks until End or :meth:`stop`; ``decoder`` counts what was dropped, ``sent``
    what was published. Signal handlers are installed only when run on the main thread.
    """

    def __init__(
        self,
        learner: OnlineLearner,
        keys: Keys,
        bus: BusConfig,
        *,
        time_scale: float = 1.0,
        end_grace: float = DEFAULT_END_GRACE,
        sync_timeout: float = DEFAULT_SYNC_TIMEOUT,
        log: TextIO | None = None,
    ) -> None:
        from app.live.protocol import Decoder

        self.learner, self.keys, self.bus = learner, keys, bus
        self.time_scale = float(time_scale)
        self.end_grace = float(end_grace)
        self.sync_timeout = float(sync_timeout)
        self.log = log if log is not None else sys.stderr
        # a step that is no state of the level is refused before it takes its number: the
        # real step of that number still counts
        self.decoder = Decoder(keys.session, checks={"step": self._step_fits})
        self.sent: Counter[str] = Counter()
        self.step: int = 0  # the last step seen
        self.steps_seen = 0
        self.reaction_alive: bool | None = None  # None: never seen
        self.gaps: list[tuple[int, int | None]] = []  # (step gone, steps without it)
        self._gap_start: int | None = None  # the step the reaction node went at
        self._gap_steps = 0  # steps since then
        self._queue: queue.PriorityQueue[tuple[int, int, str, Any]] = queue.PriorityQueue()
        self._seq = itertools.count()
        self._stop = threading.Event()
        self._ended: float | None = None  # monotonic time End was taken in
        self._end: Any = None  # an End that came before the last step it counts (two keys)
        self._end_since = 0.0
        self._last_step = False  # the episode's last step has been seen
        self.inputs: Any = None  # (topic, payload) -> None: records what the worker consumed
        # lockstep: the step whose answer waits for the frame source, and since when
        self._waiting: tuple[Step, float] | None = None
        self._sync: Sync | None = None  # the frame source's newest sync
        self._frames_in: Counter[int] = Counter()  # frames received, by frame source run
        self._syncs_seen = False  # the frame source speaks lockstep
        self.unsynced = 0  # lockstep decisions taken without their sync
        self._no_syncs = False  # the frame source let a whole timeout pass without a sync
        self._lockstep = False  # the newest step's lockstep flag

    # --- callbacks (zenoh's threads): enqueue only -------------------------------------------

    def _enqueue(self, kind: str, payload: Any) -> None:
        urgent = kind in ("step", "alive", "wake")  # deadlines, the gap's log, a stop
        self._queue.put((0 if urgent else 1, next(self._seq), kind, payload))

    def _subscriber(self, kind: str):
        def callback(sample: Any) -> None:
            self._enqueue(kind, sample.payload.to_bytes())

        return callback

    def _on_liveliness(self, sample: Any) -> None:
        import zenoh

        self._enqueue("alive", sample.kind == zenoh.SampleKind.PUT)

    def stop(self) -> None:
        """Ask the worker to finish (from any thread or a signal handler)."""
        self._stop.set()
        self._enqueue("wake", None)

    # --- the worker ------------------------------------------------------------------------

    def run(self) -> int:
        restore = install_stop_signals(self.stop)
        session = open_session(self.bus)
        handles: list[Any] = []
        pubs = Publishers(session)
        try:
            for kind in SUBSCRIBED:
                key = getattr(self.keys, kind)
                handles.append(session.declare_subscriber(key, self._subscriber(kind)))
            handles.append(
                session.liveliness().declare_subscriber(
                    self.keys.alive("reaction"), self._on_liveliness, history=True
                )
            )
            # Declared last: whoever sees the token can count on the subscriptions.
            handles.append(session.liveliness().declare_token(self.keys.alive(NAME)))
            self._loop(pubs)
            for p in self.learner.close():
                self._publish_prediction(pubs, p)
            self._publish_belief(pubs)
            # zenoh has no flush: closing at once can lose the last messages still queued
            time.sleep(LINGER_S)
        finally:
            for h in reversed(handles):
                with contextlib.suppress(Exception):
                    h.undeclare()
            pubs.close()
            with contextlib.suppress(Exception):
                session.close()
            restore()
            print(self.summary(), file=self.log, flush=True)
            print(drops_line(NAME, self.decoder.summary()), file=self.log, flush=True)
        failed = self.verdict()
        if failed is not None:
            print(f"{NAME}: the session taught nothing: {failed}", file=self.log, flush=True)
            return EXIT_VERDICT
        return 0

    def verdict(self) -> str | None:
        """Why a session that ran to its end taught the agent nothing (None: it learnt, or
        it did not end). A session whose frames never reached the agent - a frame source on
        another hub, a blocked port - runs to the end and looks like any other; this names it,
        and the node exits 1."""
        if self._ended is None:
            return None
        st = self.learner.stats()
        if not sum(self._frames_in.values()):
            return (
                "no frame arrived (is the frame source connected to the same session and hub?"
                f" {st['events']} events went unscored)"
            )
        if st["events"] and not st["usable"]:
            return f"none of the {st['events']} reward events could be scored"
        return None

    def _loop(self, pubs: Publishers) -> None:
        while not self._stop.is_set():
            if self._waiting is not None:
                self._decide_if_ready(pubs)
            if self._end is not None and time.monotonic() - self._end_since >= self.sync_timeout:
                self._take_end(pubs)  # its last step never came: end with what there is
            if self._ended is not None and self._waiting is None and self._end_over():
                return
            try:
                _, _, kind, payload = self._queue.get(timeout=_POLL_S)
            except queue.Empty:
                continue
            if kind == "wake":
                continue
            if kind == "alive":
                self._on_reaction(bool(payload))
                continue
            msg = self.decoder.decode(kind, payload)
            if msg is None:
                continue
            if self.inputs is not None and kind != "end":  # in the order consumed: exact
                self.inputs(kind, payload)  # replay needs it (the end: once taken in)
            if kind == "step":
                self._on_step(pubs, msg)
            elif kind == "end":
                if self._ended is None and self._end is None:
                    # messages on two keys may arrive in either order: the end waits for the
                    # last step it counts, whose event ends with it
                    self._end, self._end_since = (msg, payload), time.monotonic()
                    if self.step >= msg.steps:
                        self._take_end(pubs)
            elif kind == "sync":
                self._sync, self._syncs_seen = msg, True
            elif kind == "frames":
                self._frames_in[msg.source] += len(msg)  # a restarted source counts afresh
                self._publish_predictions(pubs, self.learner.on_frames(msg))
            else:
                self._publish_predictions(pubs, self.learner.on_offset(msg))

    def _take_end(self, pubs: Publishers) -> None:
        (end, payload), self._end = self._end, None
        self._ended = time.monotonic()
        if self.inputs is not None:
            self.inputs("end", payload)
        self._publish_predictions(pubs, self.learner.on_end(end))

    def _end_over(self) -> bool:
        """After End: done once no event waits for frames, or the grace has passed; in a
        lockstep session once the frame source's final sync and its frames have come."""
        waited = time.monotonic() - (self._ended or 0.0)
        if self._lockstep and self._expect_syncs():
            done = self._sync is not None and self._sync.final and self._synced()
            return done or waited >= self.sync_timeout
        return self.learner.pending == 0 or waited >= self.end_grace / self.time_scale

    def _expect_syncs(self) -> bool:
        """Whether to wait for the frame source: it is not gone, and it has sent a sync or
        may still (it has not let a whole timeout pass without one)."""
        return self.reaction_alive is not False and not self._no_syncs

    def _synced(self) -> bool:
        sync = self._sync
        return sync is not None and self._frames_in[sync.source] >= sync.frames

    def _on_step(self, pubs: Publishers, msg: Any) -> None:
        self.step = max(self.step, msg.step)
        self.steps_seen += 1
        self._last_step = self._last_step or msg.last
        self._lockstep = msg.lockstep
        if self.reaction_alive is False and self._gap_start is not None:
            self._gap_steps += 1
        self._publish_predictions(pubs, self.learner.on_step(msg))
        if self._end is not None and msg.step >= self._end[0].steps:
            self._take_end(pubs)
        if msg.lockstep:
            self._waiting = (msg, time.monotonic())
            self._decide_if_ready(pubs)
        else:
            self._decide(pubs, msg)

    def _decide_if_ready(self, pubs: Publishers) -> None:
        """Lockstep: answer the waiting step once the frame source has answered it too (its
        sync for that step and every frame it counts), it is gone, or the timeout passed."""
        assert self._waiting is not None
        step, since = self._waiting
        sync = self._sync
        answered = sync is not None and sync.step >= step.step and self._synced()
        if self._expect_syncs() and not answered:
            if time.monotonic() - since < self.sync_timeout:
                return
            self.unsynced += 1
            if not self._syncs_seen:
                self._no_syncs = True
                print(
                    f"{NAME}: the game runs lockstep but no frame source sent a sync within"
                    f" {self.sync_timeout:g} s; deciding without waiting: this session is not"
                    " reproducible",
                    file=self.log,
                    flush=True,
                )
        elif not self._expect_syncs() and self.reaction_alive is False:
            self.unsynced += 1  # the frame source is gone: decide on the current belief
        self._waiting = None
        if self.inputs is not None:
            self.inputs("decide", b'{"step":%d}' % step.step)
        self._decide(pubs, step)

    def _step_fits(self, step: Step) -> str | None:
        error = self.learner.step_error(step)
        if error is None:
            return None
        if not any(r == NOT_A_STATE for _, r in self.decoder.dropped):
            print(f"{NAME}: {error} (is --level the game's?)", file=self.log, flush=True)
        return NOT_A_STATE

    def _decide(self, pubs: Publishers, msg: Any) -> None:
        try:
            action = self.learner.decide(msg)
        except ValueError as e:  # the game's StepStateError (checked on decoding already)
            self.decoder.drop("step", NOT_A_STATE)
            print(f"{NAME}: {e} (is --level the game's?)", file=self.log, flush=True)
            return
        pubs.put(self.keys.action, encode(action, self.keys.session), express=True)
        self.sent["action"] += 1
        self._publish_belief(pubs)

    def _publish_predictions(self, pubs: Publishers, predictions: list[Prediction]) -> None:
        for p in predictions:
            self._publish_prediction(pubs, p)
        # In lockstep the belief goes out with each decision only: what it holds then does
        # not depend on when the frames arrived.
        if any(p.probs is not None for p in predictions) and not self._lockstep:
            self._publish_belief(pubs)

    def _publish_prediction(self, pubs: Publishers, p: Prediction) -> None:
        p = dataclasses.replace(p, seq=self.sent["prediction"])  # receivers drop a stale seq
        pubs.put(self.keys.prediction, encode(p, self.keys.session))
        self.sent["prediction"] += 1

    def _publish_belief(self, pubs: Publishers) -> BeliefState:
        state = dataclasses.replace(self.learner.snapshot(self.step), seq=self.sent["belief"])
        pubs.put(self.keys.belief, encode(state, self.keys.session))
        self.sent["belief"] += 1
        return state

    def _on_reaction(self, alive: bool) -> None:
        if alive == self.reaction_alive:
            return
        if not alive and (self._ended is not None or self._last_step):
            return  # the episode is over and every node leaves: no gap
        if not alive:
            self._gap_start, self._gap_steps = self.step, 0
            print(
                f"{NAME}: the reaction node is gone at step {self.step}; acting on the current"
                " belief meanwhile",
                file=self.log,
                flush=True,
            )
        elif self._gap_start is not None:
            self.gaps.append((self._gap_start, self._gap_steps))
            print(
                f"{NAME}: the reaction node is back at step {self.step} after a gap of"
                f" {self._gap_steps} steps without frames",
                file=self.log,
                flush=True,
            )
            self._gap_start = None
        self.reaction_alive = alive

    def summary(self) -> str:
        """The one line logged on exit."""
        st = self.learner.stats()
        gaps = list(self.gaps)
        if self._gap_start is not None:
            gaps.append((self._gap_start, self._gap_steps))

        def ms(x: float | None) -> str:
            return "-" if x is None else f"{x:.1f} ms"

        drops = self.decoder.summary()
        if self._lockstep:
            timing = f" lockstep, {self.unsynced} decisions without their sync;"
        else:
            timing = (
                f" {st['late']} updates late (by up to {st['late_max_steps']} steps,"
                f" {st['late_max_s']:.2f} s game time);"
            )
        return (
            f"{NAME}: {self.steps_seen} steps, {self.sent['action']} actions;"
            f" {st['events']} events, {st['usable']} scored, {st['unusable']} unusable;{timing}"
            f" event->belief latency p50 {ms(st['latency_p50_ms'])} p99 {ms(st['latency_p99_ms'])};"
            f" decision p99 {ms(st['decide_p99_ms'])};"
            f" reaction gaps {len(gaps)} ({sum(n or 0 for _, n in gaps)} steps);"
            f" dropped {self.decoder.total_dropped()}"
            + (f" ({', '.join(f'{k} x{v}' for k, v in drops.items())})" if drops else "")
        )
