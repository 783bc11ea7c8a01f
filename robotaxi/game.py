"""The game loop: shows an agent (or a person at the keyboard) driving the taxi in real time.

Timing: the start state is shown for one step period, then step k (k = 1, 2, ...) is decided
at ``t0 + k * step_period`` and its move is animated until the next step is due. Steps are
scheduled from ``t0``, not from the previous step, so a slow frame never makes the episode
drift. With ``step_period=0`` it runs as fast as possible with one frame per step.

Size: the view is ``cell_px * scale`` pixels a cell; in a window it is shrunk, if need be, to
fit the desktop (a 20x20 level at 80 px would be 1840x1600 pixels); headless it keeps that size.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pygame

from robotaxi.agents import Agent, HumanAgent
from robotaxi.env import RobotaxiEnv
from robotaxi.episode import Episode, episode_seeds
from robotaxi.level import Heading
from robotaxi.rules import State, StepResult
from robotaxi.timing import STUDY_STEP_PERIOD
from robotaxi.view import PickupEffect, Renderer, advance_effects, fit_cell_px

OnStep = Callable[[StepResult, float], None]
"""Called right after each env step with the result and the wall-clock time (time.time())."""

OnFrame = Callable[[pygame.Surface, State], None]
"""Called with the screen once the start state, and then each step's final frame, is drawn
(the frames ``screenshots`` saves). Copy the surface to keep it: it is drawn over next."""

WINDOW_MARGIN = (40, 100)
"""Pixels left free around a fitted window (window decorations, a task bar)."""

KEY_HEADINGS: dict[int, Heading] = {
    pygame.K_UP: Heading.N,
    pygame.K_RIGHT: Heading.E,
    pygame.K_DOWN: Heading.S,
    pygame.K_LEFT: Heading.W,
    pygame.K_w: Heading.N,
    pygame.K_d: Heading.E,
    pygame.K_s: Heading.S,
    pygame.K_a: Heading.W,
}
"""Arrow keys (and WASD) name absolute directions."""

FAST_EFFECT_AGE = 10
"""Frames an effect ages per step when there is no animation (step_period=0): it shows on
the step it happened and, fainter, on the next one."""


@dataclass
class ViewConfig:
    step_period: float = STUDY_STEP_PERIOD  # seconds per step (original GUI); 0 = no animation
    fps: int = 30
    headless: bool = False
    screenshots: Path | None = None  # folder for step_0000.png (start), step_0001.png, ...
    skin: str = "amber"
    cell_px: int = 80  # at scale 1
    scale: float = 1.0  # the wanted size; a window is still shrunk to fit the display
    title: str = "Robotaxi"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.step_period) and self.step_period >= 0):
            raise ValueError(f"step_period must be a finite number >= 0, got {self.step_period}")
        if self.fps < 1:
            raise ValueError(f"fps must be >= 1, got {self.fps}")
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale must be a finite number > 0, got {self.scale}")
        if self.screenshots is not None:
            self.screenshots = Path(self.screenshots)


# Whether open_display put the dummy drivers into the environment (so a later window-mode
# call in the same process can take them out again).
_dummy_set_by_us = False


def _has_display() -> bool:
    if not sys.platform.startswith("linux"):
        return True  # Windows and macOS always have a window system
    if os.environ.get("SDL_VIDEODRIVER"):
        return True  # the user chose a driver on purpose; let SDL try it
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class DisplayError(RuntimeError):
    """No window can be opened (no display, or SDL refused): the message says what to do."""


def start_display(config: ViewConfig, human: bool = False) -> tuple[int, int] | None:
    """Initialise SDL's video (its dummy driver when ``config.headless``); returns the size a
    window may take on the desktop (its size minus :data:`WINDOW_MARGIN`), or None headless.

    ``human``: the view is for a person driving (``play``), which needs a window to read the
    keys, so the advice on failure differs."""
    global _dummy_set_by_us
    if config.headless:
        if pygame.display.get_init() and pygame.display.get_driver() != "dummy":
            pygame.display.quit()
        # SDL reads these when the display is initialised, so they must be set before.
        os.environ["SDL_VIDEODRIVER"] = "dummy"
        os.environ["SDL_AUDIODRIVER"] = "dummy"
        _dummy_set_by_us = True
    else:
        if _dummy_set_by_us:
            if pygame.display.get_init():
                pygame.display.quit()
            os.environ.pop("SDL_VIDEODRIVER", None)
            os.environ.pop("SDL_AUDIODRIVER", None)
            _dummy_set_by_us = False
        if not _has_display():
            raise DisplayError(_no_window_advice("no display found (neither DISPLAY nor"
                                                 " WAYLAND_DISPLAY is set)", human))  # fmt: skip
    try:
        pygame.display.init()
    except pygame.error as e:
        pygame.display.quit()
        if config.headless:
            raise
        raise DisplayError(_no_window_advice(f"cannot open a window ({e})", human)) from None
    if config.headless or pygame.display.get_driver() in ("dummy", "offscreen"):
        return None
    sizes = pygame.display.get_desktop_sizes()
    if not sizes or min(sizes[0]) <= 0:
        return None
    return (sizes[0][0] - WINDOW_MARGIN[0], sizes[0][1] - WINDOW_MARGIN[1])


def _no_window_advice(problem: str, human: bool) -> str:
    if human:
        return (
            f"{problem}: play reads the arrow keys from its window, so it needs a display"
            " (run it in a desktop session, or with X forwarding); to see an agent drive"
            " without one: empathic robotaxi watch --headless"
        )
    return f"{problem}: run with --headless to render off-screen (the episode is then saved)"


def open_window(config: ViewConfig, size: tuple[int, int], human: bool = False) -> pygame.Surface:
    """Open the game window (or the off-screen surface) of ``size`` on a started display."""
    try:
        surface = pygame.display.set_mode(size)
    except pygame.error as e:
        pygame.display.quit()
        if config.headless:
            raise
        raise DisplayError(_no_window_advice(f"cannot open a window ({e})", human)) from None
    pygame.display.set_caption(config.title)
    pygame.font.init()
    return surface


def open_display(
    config: ViewConfig, size: tuple[int, int] = (880, 640), human: bool = False
) -> pygame.Surface:
    """:func:`start_display` then :func:`open_window` of ``size`` (not fitted)."""
    start_display(config, human)
    return open_window(config, size, human)


def save_png(surface: pygame.Surface, path: Path) -> None:
    """Write ``surface`` as a PNG at ``path`` atomically: a hidden temporary file beside it,
    renamed over it once complete (never left behind, never written through a symlink)."""
    buffer = io.BytesIO()
    pygame.image.save(surface, buffer, "png")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "xb") as f:
            f.write(buffer.getvalue())
        if path.is_symlink():
            raise FileExistsError(f"{path}: a symbolic link; not replaced")
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def step_time(t0: float, k: int, step_period: float) -> float:
    """When step k is due (the start state shows from t0; no drift, whatever frames cost)."""
    return t0 + k * step_period


def frame_progress(now: float, start: float, step_period: float) -> float:
    """How far the current move's animation is, in [0, 1]."""
    if step_period <= 0:
        return 1.0
    return min(1.0, max(0.0, (now - start) / step_period))


def screenshot_path(folder: Path, t: int) -> Path:
    return folder / f"step_{t:04d}.png"


class _Quit(Exception):
    """The window was closed or ESC pressed: stop the episode, keep what was played."""


def _handle_events(human: HumanAgent | None) -> None:
    for event in pygame.event.get():
        if event.type == pygame.QUIT:
            raise _Quit
        if event.type == pygame.KEYDOWN:
            if event.key == pygame.K_ESCAPE:
                raise _Quit
            if human is not None and event.key in KEY_HEADINGS:
                human.press(KEY_HEADINGS[event.key])


def run_episode(
    env: RobotaxiEnv,
    agent: Agent,
    config: ViewConfig,
    seed: int | None = None,
    on_step: OnStep | None = None,
    human: HumanAgent | None = None,
    max_steps: int | None = None,
    on_frame: OnFrame | None = None,
) -> Episode:
    """Play one episode on screen and return it (shorter if the player quit early).

    ``human`` receives the arrow keys; a HumanAgent passed as ``agent`` gets them too (play
    mode). The environment and the agent are seeded with the two independent seeds of
    :func:`robotaxi.episode.episode_seeds`, as :func:`robotaxi.episode.rollout` does, so a seed
    gives the same episode with or without a view. ``episode.info`` records the seeds, skin,
    agent, how the episode ended (``"truncated"``, ``"max_steps"`` or ``"quit"``) and the
    wall-clock time of each step.
    """
    if human is None and isinstance(agent, HumanAgent):
        human = agent
    if max_steps is not None and max_steps < 0:
        raise ValueError(f"max_steps must be >= 0, got {max_steps}")
    limit = env.level.step_limit if max_steps is None else min(max_steps, env.level.step_limit)
    if config.screenshots is not None:
        config.screenshots.mkdir(parents=True, exist_ok=True)
    env_seed, agent_seed = episode_seeds(seed)
    state = env.reset(env_seed)
    agent.reset(agent_seed)
    step_walls: list[float] = []
    available = start_display(config, human=human is not None)
    try:
        wanted = round(config.cell_px * config.scale)
        cell_px = fit_cell_px(env.level.width, env.level.height, wanted, available)
        renderer = Renderer(env.level, config.skin, cell_px, step_limit=limit)
        screen = open_window(config, renderer.size, human=human is not None)
    except BaseException:
        pygame.display.quit()
        raise
    episode = Episode.start(
        env.level, state, seed=seed, env_seed=env_seed, agent_seed=agent_seed,
        skin=renderer.skin.name, agent=type(agent).__name__, cell_px=cell_px,
        step_wall_times=step_walls,
    )  # fmt: skip
    earnings = 0.0
    effects: tuple[PickupEffect, ...] = ()
    period = config.step_period
    ended = "quit"

    def show(previous: State | None, progress: float) -> None:
        renderer.draw(screen, state, earnings, previous, progress, effects)
        pygame.display.flip()

    def finished_frame() -> None:
        # The frame a step ends on: the one screenshots and on_frame get.
        show(None, 1.0)
        if config.screenshots is not None:
            save_png(screen, screenshot_path(config.screenshots, state.t))
        if on_frame is not None:
            on_frame(screen, state)

    def animate(previous: State | None, start: float, end: float) -> None:
        # Frames at config.fps until the next step is due; keys are read on every frame.
        nonlocal effects
        frame = 1.0 / config.fps
        while True:
            _handle_events(human)
            now = time.perf_counter()
            if now >= end:
                return
            show(previous, frame_progress(now, start, period))
            effects = advance_effects(effects)
            time.sleep(max(0.0, min(now + frame, end) - time.perf_counter()))

    try:
        finished_frame()
        t0 = time.perf_counter()
        if period > 0:
            animate(None, t0, step_time(t0, 1, period))  # let the viewer see the start
        k = 0
        while max_steps is None or k < max_steps:
            _handle_events(human)
            k += 1
            action = agent.act(state)
            result = env.step(action)
            step_walls.append(time.time())
            episode.append(result)
            if on_step is not None:
                on_step(result, step_walls[-1])
            previous, state = state, result.state
            if period > 0:
                animate(previous, step_time(t0, k, period), step_time(t0, k + 1, period))
            else:
                effects = advance_effects(effects, FAST_EFFECT_AGE)
            # The car has arrived: the pickup shows now, and the earnings change with it.
            earnings += result.reward
            if result.picked is not None:
                effects = (*effects, PickupEffect(result.picked, state.head, result.reward))
            finished_frame()
            if result.truncated:
                ended = "truncated"
                break
        else:
            ended = "max_steps"
    except _Quit:
        ended = "quit"
    finally:
        pygame.display.quit()  # also empties the event queue; the next run opens a new one
    episode.info["ended"] = ended
    return episode
