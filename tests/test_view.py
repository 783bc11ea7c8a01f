"""The pygame view and game loop, run headless (SDL's dummy video driver)."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pygame
import pytest

from robotaxi import game
from robotaxi.agents import HumanAgent, PlannerAgent, RandomAgent, mixed_mode_rewards
from robotaxi.env import RobotaxiEnv
from robotaxi.episode import Episode
from robotaxi.level import Heading, ObjectType, load_level
from robotaxi.rules import KEEP, LEFT, RIGHT, State
from robotaxi.view import (
    ASPHALT,
    BAR_NEGATIVE,
    BAR_POSITIVE,
    BAR_TRACK,
    BAR_ZERO,
    EFFECT_FRAMES,
    HEADLIGHT,
    SKINS,
    WALL_COLOURS,
    PickupEffect,
    Renderer,
    advance_effects,
    compute_layout,
    earnings_bar,
    format_dollars,
    interpolate_angle,
    reward_colour,
)

CELL = 40  # small cells keep screenshots cheap
SEED = 3


@pytest.fixture(autouse=True)
def _headless_sdl(monkeypatch: pytest.MonkeyPatch) -> None:
    # SDL reads these when the display is initialised: never open a real window in tests.
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv("SDL_AUDIODRIVER", "dummy")


def config(**kw) -> game.ViewConfig:
    return game.ViewConfig(**{"headless": True, "step_period": 0.0, "cell_px": CELL, **kw})


def pixels(path: Path) -> np.ndarray:
    """(width, height, 3) array of a PNG, indexed [x, y]."""
    return pygame.surfarray.array3d(pygame.image.load(str(path)))


def colours(px: np.ndarray, rect: pygame.Rect) -> set[tuple[int, int, int]]:
    region = px[rect.left : rect.right, rect.top : rect.bottom].reshape(-1, 3)
    return {tuple(int(v) for v in c) for c in np.unique(region, axis=0)}


def centre_region(rect: pygame.Rect, frac: float = 0.3) -> pygame.Rect:
    r = pygame.Rect(0, 0, round(rect.w * frac), round(rect.h * frac))
    r.center = rect.center
    return r


def run_shots(folder: Path, skin: str, favoured: ObjectType, steps: int) -> Episode:
    env = RobotaxiEnv()
    agent = PlannerAgent(env.level, mixed_mode_rewards(favoured))
    return game.run_episode(
        env, agent, config(skin=skin, screenshots=folder), seed=SEED, max_steps=steps
    )


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Episode]]:
    """Three headless runs with screenshots: one seeking passengers, one seeking parked cars
    (so the bar goes red), and the first again with another skin."""
    runs = {
        "amber": ("amber", ObjectType.PASSENGER),
        "crash": ("amber", ObjectType.PARKED_CAR),
        "ruby": ("ruby", ObjectType.PASSENGER),
    }
    out = {}
    for name, (skin, favoured) in runs.items():
        folder = tmp_path_factory.mktemp(name)
        out[name] = (folder, run_shots(folder, skin, favoured, steps=25))
    return out


# --- pure helpers --------------------------------------------------------------------------
def test_earnings_bar_length_and_colour() -> None:
    assert earnings_bar(0, 0, 200) == (0, BAR_ZERO)
    assert earnings_bar(3, 6, 200) == (15, BAR_POSITIVE)
    assert earnings_bar(-3, -1, 200) == (15, BAR_NEGATIVE)  # length is 5 px per |dollar|
    assert earnings_bar(12, 0, 200) == (60, BAR_ZERO)  # colour follows the last reward only
    assert earnings_bar(1000, -5, 200) == (200, BAR_NEGATIVE)  # capped to the panel
    assert earnings_bar(1.5, 2, 200)[0] == 8
    assert reward_colour(0.5) == BAR_POSITIVE and reward_colour(-0.5) == BAR_NEGATIVE


def test_format_dollars() -> None:
    assert format_dollars(6, plus=True) == "+$6"
    assert format_dollars(-1, plus=True) == "-$1"
    assert format_dollars(-3) == "-$3"
    assert format_dollars(0) == "$0"
    assert format_dollars(2.5) == "$2.50"


def test_effects_age_and_fade() -> None:
    e = PickupEffect(ObjectType.PASSENGER, (2, 2), 6.0)
    assert e.fade == 1.0
    (older,) = advance_effects([e], 5)
    assert older.age_frames == 5 and 0 < older.fade < 1
    assert advance_effects([e], EFFECT_FRAMES) == ()  # gone after ~20 frames
    assert e.age_frames == 0  # effects are values: ageing makes new ones


def test_layout_and_turning() -> None:
    lay = compute_layout(8, 8, 80)
    assert lay.grid_w == 640 and lay.panel_x == 640 and lay.size[0] > 640
    assert lay.cell_rect((3, 2)) == pygame.Rect(240, 160, 80, 80)
    assert lay.bar_rect().right <= lay.size[0]
    small = compute_layout(8, 8, 20)
    assert small.size[1] >= small.step_y + 20  # the panel still fits with tiny cells
    assert interpolate_angle(0, 90, 0.5) == 45
    assert interpolate_angle(0, 270, 0.5) == 315  # N to W turns left, the short way
    assert interpolate_angle(270, 0, 1.0) == 0


def test_taxi_follows_progress_and_heading() -> None:
    level = load_level("8x8-blank")
    r = Renderer(level, "jade", cell_px=CELL)
    surface = pygame.Surface(r.size)
    before = State(0, (3, 3), (3, 4), Heading.N, {})
    after = State(1, (4, 3), (3, 3), Heading.E, {})
    body = SKINS["jade"].body
    r.draw(surface, after, 0, 0, previous=before, progress=0.0)
    px = pygame.surfarray.array3d(surface)
    assert body in colours(px, r.cell_rect((3, 3))) and body not in colours(px, r.cell_rect((4, 3)))
    r.draw(surface, after, 0, 0, previous=before, progress=1.0)
    px = pygame.surfarray.array3d(surface)
    assert body in colours(px, r.cell_rect((4, 3))) and body not in colours(px, r.cell_rect((3, 3)))
    # The headlights are at the front: the right half of the cell when heading east.
    rect = r.cell_rect((4, 3))
    right = pygame.Rect(rect.centerx, rect.top, rect.w // 2, rect.h)
    left = pygame.Rect(rect.left, rect.top, rect.w // 2, rect.h)
    assert HEADLIGHT in colours(px, right) and HEADLIGHT not in colours(px, left)


# --- headless runs with screenshots --------------------------------------------------------
def test_screenshots_are_written(shots) -> None:
    folder, ep = shots["amber"]
    names = sorted(p.name for p in folder.glob("*.png"))
    assert len(ep) == 25 and ep.info["ended"] == "max_steps"
    assert names == [f"step_{t:04d}.png" for t in range(len(ep) + 1)]
    assert pygame.image.load(str(folder / "step_0000.png")).get_size() == (
        Renderer(ep.level, cell_px=CELL).size
    )


def test_grid_pixels(shots) -> None:
    folder, ep = shots["amber"]
    r = Renderer(ep.level, "amber", cell_px=CELL)
    start = ep.states[0]
    px = pixels(folder / "step_0000.png")
    for cell in [(0, 0), (7, 3), (2, 7)]:  # walls: trees on grass
        assert ep.level.is_wall(cell)
        assert colours(px, centre_region(r.cell_rect(cell))) <= WALL_COLOURS
    assert colours(px, r.cell_rect((0, 0))) == WALL_COLOURS  # the whole tree, not only grass
    empty = next(c for c in ep.level.road_cells if c not in start.objects and c != start.head)
    assert colours(px, centre_region(r.cell_rect(empty))) == {ASPHALT}


def test_taxi_pixels_and_skins(shots) -> None:
    folder, ep = shots["amber"]
    ruby_folder, ruby_ep = shots["ruby"]
    r = Renderer(ep.level, cell_px=CELL)
    amber, ruby = SKINS["amber"].body, SKINS["ruby"].body
    for t, state in enumerate(ep.states):
        if t > 0 and ep.steps[t - 1].picked is not None:
            continue  # a fresh pickup effect is drawn over the taxi
        rect = r.cell_rect(state.head)
        assert amber in colours(pixels(folder / f"step_{t:04d}.png"), rect), t
    # The skin changes the look only: same episode, different pixels at the taxi.
    assert ruby_ep.actions == ep.actions
    rect = r.cell_rect(ep.states[0].head)
    a, b = pixels(folder / "step_0000.png"), pixels(ruby_folder / "step_0000.png")
    assert ruby in colours(b, rect) and ruby not in colours(a, rect)
    assert not np.array_equal(a[rect.left : rect.right, rect.top : rect.bottom],
                              b[rect.left : rect.right, rect.top : rect.bottom])  # fmt: skip
    assert a.shape == b.shape


def test_earnings_bar_pixels(shots) -> None:
    seen = set()
    for name in ("amber", "crash"):
        folder, ep = shots[name]
        lay = Renderer(ep.level, cell_px=CELL).layout
        bar = lay.bar_rect()
        probe = (bar.left + 1, bar.centery)
        for t in range(1, len(ep) + 1):
            earnings, last = sum(ep.rewards[:t]), ep.rewards[t - 1]
            colour = tuple(int(v) for v in pixels(folder / f"step_{t:04d}.png")[probe])
            expected = reward_colour(last) if earnings != 0 else BAR_TRACK
            assert colour == expected, (name, t, earnings, last)
            seen.add(expected)
            length, _ = earnings_bar(earnings, last, lay.bar_max_px)
            if 2 < length < lay.bar_max_px - 2:  # the bar ends where 5 px/dollar says
                end = pixels(folder / f"step_{t:04d}.png")[bar.left + length + 1, bar.centery]
                assert tuple(int(v) for v in end) == BAR_TRACK
    assert {BAR_POSITIVE, BAR_ZERO, BAR_NEGATIVE} <= seen  # the runs exercised all three


# --- the loop ------------------------------------------------------------------------------
def test_arrow_keys_drive_the_human_agent() -> None:
    # Each key is posted right after a step, so it is read during that step's animation and
    # used by the next decision. From (4, 3) heading north on the open 8x8 grid:
    keys = [pygame.K_LEFT, pygame.K_DOWN, pygame.K_UP, pygame.K_RIGHT, None, pygame.K_UP]
    env, human = RobotaxiEnv(), HumanAgent()

    def on_step(result, wall_time: float) -> None:
        i = result.state.t - 1
        if i < len(keys) and keys[i] is not None:
            pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=keys[i]))

    ep = game.run_episode(
        env, human, config(step_period=0.02), seed=0, on_step=on_step, max_steps=7
    )
    # no key -> keep; W -> left; S -> left; N is opposite of S -> keep; E -> left; keep; N -> left
    assert ep.actions == [KEEP, LEFT, LEFT, KEEP, LEFT, KEEP, LEFT]
    headings = [s.heading for s in ep.states[1:]]
    assert headings == [Heading.N, Heading.W, Heading.S, Heading.S, Heading.E, Heading.E, Heading.N]
    assert not any(s.bounced for s in ep.steps)


def test_keys_reach_a_separate_human() -> None:
    # A watching agent plus a human: the keys go to ``human`` even when it is not the driver.
    human = HumanAgent()

    class Copilot:
        def reset(self, seed=None) -> None:
            pass

        def act(self, state: State) -> int:
            return human.act(state)

    def on_step(result, wall_time: float) -> None:
        pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_RIGHT))

    ep = game.run_episode(
        RobotaxiEnv(), Copilot(), config(), seed=0, on_step=on_step, human=human, max_steps=2
    )
    assert ep.actions == [KEEP, RIGHT]


@pytest.mark.parametrize(
    "event",
    [
        pygame.event.Event(pygame.KEYDOWN, key=pygame.K_ESCAPE),
        pygame.event.Event(pygame.QUIT),
    ],
    ids=["escape", "quit"],
)
@pytest.mark.parametrize("period", [0.0, 0.01])
def test_escape_or_close_ends_early(event: pygame.event.Event, period: float) -> None:
    def on_step(result, wall_time: float) -> None:
        if result.state.t == 3:
            pygame.event.post(event)

    ep = game.run_episode(
        RobotaxiEnv(), RandomAgent(), config(step_period=period), seed=1, on_step=on_step
    )
    assert len(ep) == 3 and ep.info["ended"] == "quit"
    assert not pygame.display.get_init()
    # The display can be opened again in the same process.
    again = game.run_episode(RobotaxiEnv(), RandomAgent(), config(), seed=1, max_steps=2)
    assert len(again) == 2


def test_runs_to_the_step_limit() -> None:
    env = RobotaxiEnv(load_level("8x8-blank").replace(step_limit=6))
    seen: list[int] = []
    ep = game.run_episode(
        env, RandomAgent(), config(), seed=2, on_step=lambda r, w: seen.append(r.state.t)
    )
    assert len(ep) == 6 and ep.steps[-1].truncated and ep.info["ended"] == "truncated"
    assert seen == [1, 2, 3, 4, 5, 6] and len(ep.info["step_wall_times"]) == 6
    assert ep.info["seed"] == 2 and ep.info["agent"] == "RandomAgent"


def test_steps_keep_real_time() -> None:
    period, n = 0.04, 6
    ep = game.run_episode(RobotaxiEnv(), RandomAgent(), config(step_period=period), max_steps=n)
    times = ep.info["step_wall_times"]
    # Scheduled from the start, not from the previous step: the span is (n - 1) periods.
    assert times[-1] - times[0] == pytest.approx((n - 1) * period, abs=0.03)
    assert all(b - a > period / 2 for a, b in itertools.pairwise(times))


def test_schedule_helpers() -> None:
    assert game.step_time(10.0, 3, 0.75) == 12.25
    assert game.frame_progress(10.3, 10.0, 0.6) == pytest.approx(0.5)
    assert game.frame_progress(11.0, 10.0, 0.6) == 1.0 and game.frame_progress(9, 10, 0.6) == 0.0
    assert game.frame_progress(10.0, 10.0, 0.0) == 1.0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="DISPLAY check is Linux-only")
def test_window_mode_without_display_says_headless(monkeypatch: pytest.MonkeyPatch) -> None:
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(game, "_dummy_set_by_us", False)
    with pytest.raises(RuntimeError, match="--headless"):
        game.open_display(game.ViewConfig(headless=False))
