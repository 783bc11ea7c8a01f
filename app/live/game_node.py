"""The game node: runs the Robotaxi episode on the game clock, publishes steps, events and the
end, applies the agent's actions and answers the game-clock queryable.

Lifecycle: load the level and open the window (so a bad level or a missing display is an
error before anything starts), open the bus, declare the liveliness token ``alive/game`` and
the ``game/clock`` queryable, wait until the ``--wait-for`` nodes' liveliness tokens exist and
something subscribes to the steps, then start the game clock (game time 0 = ``Step(0)``) and
run the episode as :class:`app.live.game_loop.GameLoop` says: step ``k`` at its due game
time, scheduled on those absolute times so that delays never accumulate (a step whose time
has passed runs at once). Each step goes out as what only the participant sees
(``screen/step``: reward, earnings) and then what everyone may know (``game/step``). After
the last step, one period later, the last step's event (if any) and ``End(reason="done")``;
on SIGTERM/SIGINT (or the window closed) ``End(reason="stopped")``. Exit 0 either way; 2 for
a known error (the nodes never came).

``--lockstep``: the session runs on game time alone. A step whose action has not arrived
when it is due waits for it (up to ``--lockstep-timeout`` real seconds) with the game clock
held, and every step is stamped with its due time: what happens then depends on the seed and
the options only, never on the machine's speed. A step that still falls back breaks that
promise; the summary says how many did.

The clock queryable does not reply before the episode starts (there is no game time yet): a
frame source gets no answer and asks again.

Run alone (e.g. on another machine): ``empathic node game --session ID ...``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import queue
import sys
import threading
import time
from collections import Counter
from typing import Any

from app.argtypes import POSITIVE_INT, float_in
from app.errors import EXIT_OK, CommandError
from app.live.bus import LINGER_S, Publishers, bus_config_from_args, open_session
from app.live.clock import SessionClock
from app.live.game_loop import LATE, GameLoop
from app.live.protocol import (
    Clock,
    Decoder,
    End,
    Keys,
    Message,
    check_session_id,
    drops_line,
    encode,
)
from app.live.signals import install_stop_signals
from robotaxi.level import builtin_levels, load_level
from robotaxi.timing import STAGE1_PICKUP_PERIOD, STAGE1_STEP_PERIOD, STUDY_STEP_PERIOD

"""Seconds per step in the studies (session time; real time is this / --time-scale)."""

INBOX_SIZE = 4096
"""Action payloads held between two looks of the game loop; beyond it a flood is dropped."""

_SLICE = 0.02  # real seconds the loop sleeps at most between looks at its inbox and signals
_FPS = 30


def node_list(text: str) -> tuple[str, ...]:
    """``--wait-for``: node names separated by commas (``none``: wait for nobody)."""
    if text.strip().lower() in ("", "none"):
        return ()
    names = tuple(n.strip() for n in text.split(","))
    for n in names:
        try:
            check_session_id(n)  # a node name is one key chunk, as a session id is
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{n!r} is not a node name (letters, digits, '_', '-', '.'; or 'none')"
            ) from None
    return tuple(dict.fromkeys(names))


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The game node's own options (the common ones come from the CLI)."""
    p.add_argument(
        "--level",
        default="8x8-blank",
        help=f"built-in level ({', '.join(builtin_levels())}) or a level JSON file",
    )
    p.add_argument(
        "--steps",
        type=POSITIVE_INT,
        default=None,
        metavar="N",
        help="steps in the episode (default: the level's limit; at most that)",
    )
    p.add_argument(
        "--step-period",
        type=float_in(0.0, 60.0, lo_open=True),
        default=STUDY_STEP_PERIOD,
        metavar="SECONDS",
        help=f"game seconds per step (default {STUDY_STEP_PERIOD}, the studies' pace); the real"
        " period is this / --time-scale",
    )
    p.add_argument(
        "--pickup-period",
        type=float_in(0.0, 60.0, lo_open=True),
        default=None,
        metavar="SECONDS",
        help="game seconds a step that took an object stays on screen (default: --step-period;"
        f" the stage-1 replays ran at --step-period {STAGE1_STEP_PERIOD:g} --pickup-period"
        f" {STAGE1_PICKUP_PERIOD:g})",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="run on game time alone: a step waits for its action (and the agent for the"
        " frame source's frames), so the same seed gives the same session at any speed",
    )
    p.add_argument(
        "--lockstep-timeout",
        type=float_in(0.0, 3600.0, lo_open=True),
        default=30.0,
        metavar="SECONDS",
        help="with --lockstep: real seconds a step waits for its action before the car keeps"
        " its direction (default 30)",
    )
    p.add_argument(
        "--deadline",
        type=float_in(0.0, 1.0, lo_open=True),
        default=1.0,
        metavar="FRACTION",
        help="an action for step k+1 counts if it arrives within FRACTION of a period after"
        " step k (default 1.0: by the time step k+1 is due); else the car keeps its direction"
        " (not with --lockstep: there the step waits)",
    )
    p.add_argument(
        "--headless",
        action="store_true",
        help="no window (otherwise the game is shown as in robotaxi watch)",
    )
    p.add_argument(
        "--wait-for",
        type=node_list,
        default=("agent",),
        metavar="NODES",
        help="start once these nodes (comma-separated) are alive (default agent; none: at once)",
    )
    p.add_argument(
        "--start-timeout",
        type=float_in(0.0, 3600.0, lo_open=True),
        default=60.0,
        metavar="SECONDS",
        help="give up (exit 2) if the --wait-for nodes are not alive within this many real"
        " seconds (default 60)",
    )


class _Window:
    """The game in a pygame window, drawn as ``robotaxi watch`` draws it (fitted to the
    display). Each step's outcome is drawn at once when it is published - the moment its
    ``game_t`` stamps - rather than animated towards it."""

    def __init__(self, level: Any, steps: int, title: str) -> None:
        import pygame

        from robotaxi.game import DisplayError, ViewConfig, open_window, start_display
        from robotaxi.view import Renderer, fit_cell_px

        self._pygame = pygame
        config = ViewConfig(headless=False, title=title)
        try:
            available = start_display(config)
            cell_px = fit_cell_px(level.width, level.height, config.cell_px, available)
            self.renderer = Renderer(level, config.skin, cell_px, step_limit=steps)
            self.screen = open_window(config, self.renderer.size)
        except DisplayError as e:
            pygame.display.quit()
            problem = str(e).split(": run with --headless")[0]
            raise CommandError(
                "display", f"{problem}: run the game node with --headless (no window)"
            ) from None
        self.effects: tuple[Any, ...] = ()
        self.closed = False

    def show(self, state: Any, earnings: float, picked: Any = None, reward: float = 0.0) -> None:
        from robotaxi.view import PickupEffect

        if picked is not None:
            self.effects = (*self.effects, PickupEffect(picked, state.head, reward))
        self.state, self.earnings = state, earnings
        self.tick()

    def tick(self) -> bool:
        """Read the window's events and redraw; False once it was closed (or ESC)."""
        from robotaxi.view import advance_effects

        pg = self._pygame
        for event in pg.event.get():
            if event.type == pg.QUIT or (event.type == pg.KEYDOWN and event.key == pg.K_ESCAPE):
                self.closed = True
        if not self.closed and hasattr(self, "state"):
            self.renderer.draw(self.screen, self.state, self.earnings, effects=self.effects)
            pg.display.flip()
            self.effects = advance_effects(self.effects)
        return not self.closed

    def close(self) -> None:
        self._pygame.display.quit()


class _Node:
    """The running node: bus objects, the inbox of actions and the stop flag."""

    def __init__(self, args: argparse.Namespace, loop: GameLoop, window: _Window | None):
        self.args, self.loop, self.window = args, loop, window
        self.keys = Keys(args.session)
        self.decoder = Decoder(args.session)
        self.stop = threading.Event()
        self.clock: SessionClock | None = None  # set when the episode starts
        self.inbox: queue.Queue[tuple[bytes, float]] = queue.Queue(INBOX_SIZE)
        self.overflow = 0  # written by zenoh's callback thread only
        self.session: Any = None
        self.pubs: Publishers | None = None
        self._declared: list[Any] = []
        self.held: list[float] = []  # lockstep: real seconds each late action was waited for
        self.unanswered = 0  # lockstep: steps (or the end) that went on without their answer

    # -- zenoh callbacks (zenoh's threads: keep them short, never raise) --
    def _on_action(self, sample: Any) -> None:
        clock = self.clock
        arrived = clock.now() if clock is not None else -math.inf
        try:
            self.inbox.put_nowait((sample.payload.to_bytes(), arrived))
        except queue.Full:
            self.overflow += 1

    def _on_clock_query(self, query: Any) -> None:
        clock = self.clock
        if clock is None:
            return  # no game time before the start: no reply, the asker tries again
        with contextlib.suppress(Exception):
            query.reply(self.keys.clock, encode(Clock(game_t=clock.now()), self.keys.session))

    # -- bus --
    def open(self) -> None:
        self.session = open_session(bus_config_from_args(self.args))
        self.pubs = Publishers(self.session)
        for key in (self.keys.screen, self.keys.step, self.keys.event, self.keys.end):
            self.pubs.publisher(key, express=True)  # declared early: subscribers can match
        self._declared += [
            self.session.declare_subscriber(self.keys.action, self._on_action),
            self.session.declare_queryable(self.keys.clock, self._on_clock_query),
            self.session.liveliness().declare_token(self.keys.alive("game")),
        ]

    def close(self) -> None:
        if self.session is not None:
            time.sleep(LINGER_S)  # the end must leave before the session goes
        if self.pubs is not None:
            self.pubs.close()
        for d in reversed(self._declared):
            with contextlib.suppress(Exception):
                d.undeclare()
        self._declared.clear()
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
            self.session = None
        if self.window is not None:
            self.window.close()

    def put(self, key: str, msg: Message | None) -> None:
        if msg is not None and self.pubs is not None:
            self.pubs.put(key, encode(msg, self.keys.session), express=True)

    # -- waiting --
    def alive_nodes(self) -> set[str]:
        replies = self.session.liveliness().get(self.keys.alive_all, timeout=1.0)
        return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}

    def wait_for_nodes(self) -> bool:
        """Until the ``--wait-for`` nodes are alive and the steps have a subscriber; False
        if stopped first; CommandError after ``--start-timeout``."""
        wanted = set(self.args.wait_for)
        if not wanted:
            return not self.stop.is_set()
        step_pub = self.pubs.publisher(self.keys.step)  # type: ignore[union-attr]
        give_up = time.monotonic() + self.args.start_timeout
        missing = sorted(wanted)
        while not self.stop.is_set():
            missing = sorted(wanted - self.alive_nodes())
            if not missing and step_pub.matching_status.matching:
                return True
            if self.window is not None and not self.window.tick():
                self.stop.set()
                break
            if time.monotonic() >= give_up:
                what = (
                    f"node(s) {', '.join(missing)} did not come up"
                    if missing
                    else "no node subscribed to the steps"
                )
                self.put(self.keys.end, End(steps=0, game_t=0.0, reason="start timeout"))
                raise CommandError(
                    "--wait-for",
                    f"{what} within {self.args.start_timeout:g} s (liveliness"
                    f" {self.keys.alive_all}, session {self.keys.session!r}); start them with"
                    " the same --session and bus options, or run with --wait-for none",
                )
            time.sleep(0.05)
        return False

    # -- the episode --
    def drain(self, wait: float = 0.0) -> None:
        """Decode and offer every action received so far (waiting up to ``wait`` real seconds
        for the first one)."""
        while True:
            try:
                payload, arrived = self.inbox.get(timeout=wait) if wait else self.inbox.get_nowait()
            except queue.Empty:
                return
            wait = 0.0
            action = self.decoder.decode("action", payload)
            if action is not None:
                self.loop.offer(action, arrived)

    def wait_until(self, t: float) -> bool:
        """Until the game clock reads ``t``, looking at the inbox, the window and the stop
        flag in between; False if stopped first."""
        clock = self.clock
        assert clock is not None
        slice_ = _SLICE if self.window is None else 1.0 / _FPS
        while True:
            self.drain()
            if self.stop.is_set():
                return False
            if self.window is not None and not self.window.tick():
                self.stop.set()
                return False
            left = clock.real_seconds(t - clock.now())
            if left <= 0:
                return True
            time.sleep(min(left, slice_))

    def wait_for_action(self, due: float) -> bool:
        """Lockstep: hold the game clock at ``due`` until the next step's action has come (or,
        after the last step, its answer: the agent decided it before the end can overtake
        it) or ``--lockstep-timeout`` has passed; False if stopped first."""
        if self._answered():
            return True
        began = time.monotonic()
        give_up = began + self.args.lockstep_timeout
        while not self._answered() and time.monotonic() < give_up:
            if self.stop.is_set():
                return False
            if self.window is not None and not self.window.tick():
                self.stop.set()
                return False
            self.drain(wait=_SLICE if self.window is None else 1.0 / _FPS)
        self.held.append(time.monotonic() - began)
        if not self._answered():
            self.unanswered += 1  # the step goes on (or the end goes out) without it
        assert self.clock is not None
        self.clock.set(due)  # the time waited never happened in the game
        return True

    def _answered(self) -> bool:
        return self.loop.final_answered if self.loop.done else self.loop.has_action

    def publish_step(self, out: Any) -> None:
        """A step: the participant's side first (a simulated participant joins the two), then
        what the agent may know, then the previous step's event."""
        self.put(self.keys.screen, self.loop.screen())
        self.put(self.keys.step, out.step)
        self.put(self.keys.event, out.event)

    def run_episode(self) -> End:
        loop = self.loop
        self.clock = SessionClock(self.args.time_scale)
        start = loop.start(0.0, time.time())
        self.put(self.keys.screen, loop.screen())
        self.put(self.keys.step, start)
        if self.window is not None:
            self.window.show(loop.state, 0.0)
        while not loop.done:
            due = loop.next_due
            if not self.wait_until(due):
                return self._stopped()
            self.drain()  # what came in during the last slice
            if loop.lockstep and not self.wait_for_action(due):
                return self._stopped()
            game_t = due if loop.lockstep else self.clock.now()
            out = loop.advance(game_t, time.time())
            self.publish_step(out)
            if self.window is not None:
                r = out.result
                self.window.show(r.state, loop.earnings, r.picked, r.reward)
        # The last step lasts one period too: then its event has ended.
        due = loop.due(loop.steps + 1)
        if not self.wait_until(due):
            return self._stopped()
        self.drain()
        if loop.lockstep and not self.wait_for_action(due):
            return self._stopped()
        event, end = loop.finish(due if loop.lockstep else self.clock.now())
        self.put(self.keys.event, event)
        self.put(self.keys.end, end)
        return end

    def _stopped(self) -> End:
        game_t = self.clock.now() if self.clock is not None else 0.0
        end = self.loop.stop(game_t)
        self.put(self.keys.end, end)
        return end

    def drops(self) -> dict[str, int]:
        """Every payload dropped, by topic and reason: the decoder's, the inbox's and the
        actions the loop refused (their verdicts are in :meth:`summary` as well)."""
        counts = Counter(self.decoder.summary())
        counts.update({f"action: {why}": n for why, n in self.loop.refused.items()})
        if self.overflow:
            counts["action: inbox full"] = self.overflow
        return dict(counts)

    def summary(self) -> str:
        c, loop = self.loop.counts, self.loop
        ignored = c["duplicate"] + c["other step"]
        held = ""
        if loop.lockstep:
            longest = max(self.held, default=0.0)
            held = f", lockstep: held {len(self.held)} steps (longest {longest:.3f} s real)"
            if self.unanswered:
                held += (
                    f"; {self.unanswered} steps went on without their answer: this session is"
                    " not reproducible"
                )
        return (
            f"game: {loop.k} steps ({loop.ended.reason if loop.ended else 'not started'}),"
            f" earnings {loop.earnings:+g}, {c['fallback']} fallbacks, {c[LATE]} late actions,"
            f" {ignored} ignored actions, {self.decoder.total_dropped() + self.overflow}"
            f" dropped payloads{held}"
        )


def run(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Run the game node until the episode ends or a signal stops it (exit 0).

    ``stop``: an event that stops the node as SIGTERM does (for running it in a thread)."""
    level = load_level(args.level)
    steps = level.step_limit if args.steps is None else args.steps
    if steps > level.step_limit:
        raise CommandError(
            "--steps", f"{steps} is more than level {level.name!r}'s limit of {level.step_limit}"
        )
    loop = GameLoop(
        level, steps, args.step_period, args.seed, args.deadline,
        pickup_period=args.pickup_period, lockstep=args.lockstep,
    )  # fmt: skip
    window = None if args.headless else _Window(level, steps, f"Robotaxi - {args.session}")
    if window is not None:
        window.show(loop.state, 0.0)  # the start state, while the other nodes come up
    node = _Node(args, loop, window)
    if stop is not None:
        node.stop = stop
    restore = install_stop_signals(node.stop.set)
    try:
        node.open()
        if node.wait_for_nodes():
            node.run_episode()
        else:
            node._stopped()
    finally:
        try:
            print(drops_line("game", node.drops()), file=sys.stderr, flush=True)
            print(node.summary(), flush=True)
        finally:
            node.close()
            restore()
    return EXIT_OK
