"""Robotaxi as a Gymnasium environment (the optional ``[gym]`` extra): ``empathic/Robotaxi-v0``.

A thin face over :class:`robotaxi.env.RobotaxiEnv`: every rule (motion, bounce, pickups,
respawn, the step limit) is the wrapped environment's; this module only translates.

Registration: importing this module registers ``empathic/Robotaxi-v0``. Gymnasium 1.x has no
plugin discovery (its ``gymnasium.envs`` entry-point group was removed in 1.0), so either
``import robotaxi.gym`` first or name the module in the id, which Gymnasium imports for you::

    env = gymnasium.make("robotaxi.gym:empathic/Robotaxi-v0", render_mode="rgb_array")

Spaces:

- actions: ``Discrete(3)``, the game's relative actions (0 keep, 1 left, 2 right);
- observations: a ``Box`` of 0/1 ``uint8`` planes, shape ``(8, height, width)`` (channels
  first), named by :data:`CHANNELS`: walls, one plane per object type, then four planes for
  the car, one per heading, with a single 1 at the head's cell in the plane of its heading.
  The car's one-cell body is not a plane: it is always the cell behind the head. The respawn
  counters and the step count are not observed (the participants did not see them either).

``info`` carries what the studies log: ``t``, ``picked`` (object name or None), ``bounced``,
``spawned`` (``(name, x, y)`` tuples) and ``true_reward`` (the level's reward for the step,
whatever reward the agent is given).

Rewards: by default the level's table (``ranking`` reorders it, +6/-1/-5 best to worst). With
``rewards`` the agent is paid from another source instead: a mapping ``{object name: reward}``
or a callable ``name -> reward`` read at each pickup (so a belief that learns during the
episode pays its current value). ``app.bridges.gym_rewards`` builds both from a ``belief.Belief``.

Seeding: ``reset(seed=n)`` places the objects exactly as the project's episode ``n`` does
(:func:`robotaxi.episode.rollout`, ``empathic robotaxi watch --seed n``): the environment's
generator is seeded with the environment half of :func:`robotaxi.episode.episode_seeds`, and
that generator is ``self.np_random``. ``reset()`` without a seed continues it.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import gymnasium
import numpy as np
import pygame
from gymnasium import spaces

from robotaxi.agents import ranking_rewards
from robotaxi.env import RobotaxiEnv
from robotaxi.episode import episode_seeds
from robotaxi.game import FAST_EFFECT_AGE, DisplayError
from robotaxi.level import OBJECT_TYPES, Heading, Level, ObjectType, load_level
from robotaxi.rules import State, StepResult
from robotaxi.timing import STUDY_STEP_PERIOD
from robotaxi.view import PickupEffect, Renderer, advance_effects, fit_cell_px

ENV_ID = "empathic/Robotaxi-v0"

CHANNELS: tuple[str, ...] = (
    "wall",
    *(t.key for t in OBJECT_TYPES),
    *(f"car_{h.name}" for h in Heading),
)
"""The observation's planes in order; an object type's plane index is its ``ObjectType`` value."""

CAR_CHANNEL = 1 + len(OBJECT_TYPES)
"""Index of the first car plane (heading N); heading h is plane ``CAR_CHANNEL + h``."""


RewardSource = Mapping[str | ObjectType, float] | Callable[[str], float]
"""What pays the agent: ``{object name: reward}`` or a callable ``name -> reward``."""


def observation(level: Level, state: State) -> np.ndarray:
    """The observation of ``state``: ``(len(CHANNELS), height, width)`` uint8 planes of 0/1."""
    obs = np.zeros((len(CHANNELS), level.height, level.width), dtype=np.uint8)
    obs[0] = level.walls
    for (x, y), t in state.objects.items():
        obs[int(t), y, x] = 1
    obs[CAR_CHANNEL + int(state.heading), state.head[1], state.head[0]] = 1
    return obs


def _reward_function(rewards: RewardSource | None) -> Callable[[str], float] | None:
    if rewards is None or callable(rewards):
        return rewards
    if not isinstance(rewards, Mapping):
        raise ValueError(
            f"rewards must be a mapping {{object name: reward}} or a callable, got {rewards!r}"
        )
    table: dict[str, float] = {}
    for key, value in rewards.items():
        t = key if isinstance(key, ObjectType) else ObjectType.from_key(str(key))
        if isinstance(value, bool) or not np.isfinite(_as_float(value, t.key)):
            raise ValueError(f"the reward of {t.key} must be a finite number, got {value!r}")
        table[t.key] = float(value)
    missing = [t.key for t in OBJECT_TYPES if t.key not in table]
    if missing:
        raise ValueError(f"rewards lack object type(s) {missing}")
    return table.__getitem__


def _as_float(value: Any, name: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"the reward of {name} must be a finite number, got {value!r}") from None


def _level(
    level: Level | str,
    step_limit: int | None,
    respawn_delay: int | None,
    ranking: Sequence[str | ObjectType] | None,
) -> Level:
    base = load_level(level) if isinstance(level, str) else level
    changes: dict[str, Any] = {}
    if step_limit is not None:
        changes["step_limit"] = step_limit
    if respawn_delay is not None:
        changes["respawn_delay"] = respawn_delay
    if ranking is not None:
        order = tuple(t if isinstance(t, ObjectType) else ObjectType.from_key(t) for t in ranking)
        changes["rewards"] = ranking_rewards(order)  # type: ignore[arg-type]
    for key in ("step_limit", "respawn_delay"):
        value = changes.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
            raise ValueError(f"{key} must be an integer, got {value!r}")
    return base.replace(**changes) if changes else base


class RobotaxiGymEnv(gymnasium.Env[np.ndarray, np.int64]):
    """Robotaxi through Gymnasium's API; see the module docstring for spaces, info and seeds.

    ``level``: a built-in name or a level JSON path (or a Level); ``step_limit`` and
    ``respawn_delay`` override the level's; ``ranking``: object names best to worst, setting the
    level's (true) table to +6/-1/-5; ``rewards``: pay the agent from this instead (the true
    reward stays in ``info["true_reward"]``); ``render_mode``: ``"rgb_array"`` (off-screen, no
    display needed) or ``"human"`` (a window, one step per ``1 / render_fps`` seconds);
    ``cell_px`` and ``skin``: the view's cell size and taxi look.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["human", "rgb_array"],
        "render_fps": 1.0 / STUDY_STEP_PERIOD,
    }

    def __init__(
        self,
        level: Level | str = "8x8-blank",
        step_limit: int | None = None,
        respawn_delay: int | None = None,
        ranking: Sequence[str | ObjectType] | None = None,
        rewards: RewardSource | None = None,
        render_mode: str | None = None,
        cell_px: int = 80,
        skin: str = "amber",
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            modes = ", ".join(self.metadata["render_modes"])
            raise ValueError(f"render_mode must be None or one of {modes}, got {render_mode!r}")
        if isinstance(cell_px, bool) or not isinstance(cell_px, int) or not 8 <= cell_px <= 400:
            raise ValueError(f"cell_px must be an integer in 8..400, got {cell_px!r}")
        self._env = RobotaxiEnv(_level(level, step_limit, respawn_delay, ranking))
        self._pay = _reward_function(rewards)
        self.render_mode = render_mode
        self.action_space = spaces.Discrete(3)
        lvl = self._env.level
        self.observation_space = spaces.Box(
            0, 1, (len(CHANNELS), lvl.height, lvl.width), dtype=np.uint8
        )
        self._renderer = Renderer(lvl, skin, cell_px) if render_mode is not None else None
        self._window: pygame.Surface | None = None
        self._next_frame = 0.0
        self._earnings = 0.0
        self._effects: tuple[PickupEffect, ...] = ()

    @property
    def level(self) -> Level:
        return self._env.level

    @property
    def state(self) -> State:
        """The wrapped environment's current state (raises before the first reset)."""
        return self._env.state

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            # The project's episode seed n places objects from the environment half of
            # episode_seeds(n), so the same n gives the same episode here and in rollout().
            self._np_random = np.random.default_rng(episode_seeds(seed)[0])
        # One generator: the wrapped environment draws from np_random itself (reset() without
        # a seed keeps the generator it has).
        self._env.rng = self.np_random
        state = self._env.reset()
        self._earnings, self._effects = 0.0, ()
        if self._renderer is not None:
            self._renderer.reset()
        if self.render_mode == "human":
            self._show()  # the start, shown for one step period as in the game
            self._next_frame = time.perf_counter() + 1.0 / float(self.metadata["render_fps"])
        return observation(self.level, state), {"t": state.t}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"action must be 0 (keep), 1 (left) or 2 (right), got {action!r}")
        self._env.rng = self.np_random  # np_random may have been replaced since reset
        result = self._env.step(int(action))
        picked = result.picked.key if result.picked is not None else None
        if picked is None:
            reward = 0.0
        elif self._pay is None:
            reward = result.reward
        else:
            reward = float(self._pay(picked))
        self._track_view(result)
        if self.render_mode == "human":
            self._show(pace=True)
        info = {
            "t": result.state.t,
            "picked": picked,
            "bounced": result.bounced,
            "spawned": tuple((t.key, x, y) for t, (x, y) in result.spawned),
            "true_reward": result.reward,
        }
        # Robotaxi never ends early: only the step limit stops an episode (a truncation).
        return observation(self.level, result.state), reward, False, result.truncated, info

    def _track_view(self, result: StepResult) -> None:
        # What the game's screen shows after a step without animation (robotaxi.game).
        if self._renderer is None:
            return
        self._effects = advance_effects(self._effects, FAST_EFFECT_AGE)
        self._earnings += result.reward
        if result.picked is not None:
            effect = PickupEffect(result.picked, result.state.head, result.reward)
            self._effects = (*self._effects, effect)

    def render(self) -> np.ndarray | None:
        """``rgb_array``: the frame as ``(height, width, 3)`` uint8; ``human``: draws the window."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with no render_mode (pass one to make)")
            return None
        if self.render_mode == "human":
            self._show()
            return None
        assert self._renderer is not None
        surface = pygame.Surface(self._renderer.size)
        self._renderer.draw(surface, self.state, self._earnings, effects=self._effects)
        return np.ascontiguousarray(pygame.surfarray.array3d(surface).transpose(1, 0, 2))

    def _show(self, pace: bool = False) -> None:
        """Draw the window; with ``pace`` (a step) wait until the step is due, as the game does
        (one step per ``1 / render_fps`` seconds, counted from the previous step's frame)."""
        if self._window is None:
            self._window = self._open_window()
        assert self._renderer is not None
        period = 1.0 / float(self.metadata["render_fps"])
        if pace:  # a slow agent is never made to wait on top of its own time
            wait = self._next_frame - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        pygame.event.pump()  # keeps the window responsive; the agent, not the keys, drives
        self._renderer.draw(self._window, self.state, self._earnings, effects=self._effects)
        pygame.display.flip()
        if pace:
            self._next_frame = time.perf_counter() + period

    def _open_window(self) -> pygame.Surface:
        linux = sys.platform.startswith("linux")
        names = ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER")
        if linux and not any(os.environ.get(n) for n in names):
            raise DisplayError(
                "no display found (neither DISPLAY nor WAYLAND_DISPLAY is set): use"
                " render_mode='rgb_array' to render off-screen"
            )
        try:
            pygame.display.init()
            sizes = pygame.display.get_desktop_sizes()
            assert self._renderer is not None
            lvl, wanted = self.level, self._renderer.layout.cell_px
            available = (sizes[0][0] - 40, sizes[0][1] - 100) if sizes else None
            cell_px = fit_cell_px(lvl.width, lvl.height, wanted, available)
            if cell_px != wanted:
                self._renderer = Renderer(lvl, self._renderer.skin, cell_px)
            window = pygame.display.set_mode(self._renderer.size)
        except pygame.error as e:
            pygame.display.quit()
            raise DisplayError(
                f"cannot open a window ({e}): use render_mode='rgb_array' to render off-screen"
            ) from None
        pygame.display.set_caption("Robotaxi")
        return window

    def close(self) -> None:
        if self._window is not None:
            self._window = None
            pygame.display.quit()


if ENV_ID not in gymnasium.registry:
    # No max_episode_steps: the level's own step limit truncates (a make kwarg may change it).
    gymnasium.register(id=ENV_ID, entry_point="robotaxi.gym:RobotaxiGymEnv")
