"""Robotaxi through Gymnasium (robotaxi.gym, the [gym] extra) and rewards from a belief."""

from __future__ import annotations

import math
import subprocess
import sys
import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium", reason="needs the [gym] extra (gymnasium)")

from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import SyncVectorEnv  # noqa: E402

from app.bridges.gym_rewards import BeliefReward, expected_rewards, map_rewards  # noqa: E402
from app.bridges.rankings import reward_table  # noqa: E402
from belief import HYPOTHESES, TRUE_HYPOTHESIS, WORST, Belief, hypothesis_index  # noqa: E402
from robotaxi.agents import RandomAgent  # noqa: E402
from robotaxi.env import RobotaxiEnv  # noqa: E402
from robotaxi.episode import episode_seeds, rollout  # noqa: E402
from robotaxi.gym import CHANNELS, ENV_ID, RobotaxiGymEnv, observation  # noqa: E402
from robotaxi.level import ObjectType, load_level  # noqa: E402
from robotaxi.rules import WALL  # noqa: E402
from robotaxi.view import WALL_COLOURS, Renderer  # noqa: E402

CELL = 20  # small frames keep the render checks cheap


@pytest.fixture(autouse=True)
def _headless_sdl(monkeypatch: pytest.MonkeyPatch) -> None:
    # check_env also makes the "human" mode: its window must open on SDL's dummy driver.
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv("SDL_AUDIODRIVER", "dummy")


def actions(seed: int, n: int) -> list[int]:
    return [int(a) for a in np.random.default_rng(seed).integers(3, size=n)]


@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
def test_check_env_passes_without_a_warning(render_mode):
    env = gymnasium.make(ENV_ID, render_mode=render_mode, cell_px=CELL)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    env.close()
    assert [str(w.message) for w in caught] == []


def test_the_id_names_its_module_so_a_fresh_process_needs_no_import():
    # Gymnasium 1.x imports the module named before the colon, then finds the registered id.
    code = (
        "import gymnasium\n"
        "env = gymnasium.make('robotaxi.gym:empathic/Robotaxi-v0', step_limit=3)\n"
        "obs, info = env.reset(seed=1)\n"
        "print(obs.shape, env.unwrapped.level.step_limit)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(8, 8, 8) 3"


@pytest.mark.parametrize("seed", [0, 5, 123])
def test_trajectories_equal_the_raw_environment_for_the_same_seed_and_actions(seed):
    env = gymnasium.make(ENV_ID)
    raw = RobotaxiEnv("8x8-blank")
    obs, info = env.reset(seed=seed)
    state = raw.reset(episode_seeds(seed)[0])  # what the project's episode `seed` starts from
    assert np.array_equal(obs, observation(raw.level, state)) and info["t"] == 0
    assert env.unwrapped.state == state
    picked = bounced = 0
    for k, a in enumerate(actions(seed, raw.level.step_limit), start=1):
        obs, reward, terminated, truncated, info = env.step(np.int64(a))
        result = raw.step(a)
        assert env.unwrapped.state == result.state
        assert np.array_equal(obs, observation(raw.level, result.state))
        assert reward == result.reward == info["true_reward"]
        assert info["picked"] == (result.picked.key if result.picked else None)
        assert info["bounced"] == result.bounced
        assert info["spawned"] == tuple((t.key, *c) for t, c in result.spawned)
        assert info["t"] == k and terminated is False
        assert truncated == result.truncated == (k == raw.level.step_limit)
        picked += result.picked is not None
        bounced += result.bounced
    assert picked > 0 and bounced > 0  # the comparison covered pickups, respawns and bounces


def test_reset_seed_places_objects_as_the_projects_episode_of_that_seed():
    level = load_level("8x8-blank")
    env = RobotaxiGymEnv(level)
    for seed in (0, 3, 42):
        episode = rollout(RobotaxiEnv(level), RandomAgent(), seed=seed, max_steps=1)
        env.reset(seed=seed)
        assert env.state == episode.states[0]
        assert env.np_random_seed == seed


def test_reset_without_a_seed_continues_the_generator():
    env = RobotaxiGymEnv()
    env.reset(seed=9)
    second = [env.reset()[0] for _ in range(3)]
    env.reset(seed=9)
    again = [env.reset()[0] for _ in range(3)]
    assert all(np.array_equal(a, b) for a, b in zip(second, again, strict=True))
    assert not np.array_equal(second[0], second[1])  # a new placement each episode


def test_the_wrapped_environment_draws_from_np_random():
    env = RobotaxiGymEnv()
    env.reset(seed=1)
    env.np_random = np.random.default_rng(77)  # Gymnasium lets a user replace the generator
    first = env.reset()[0]
    env.np_random = np.random.default_rng(77)
    assert np.array_equal(env.reset()[0], first)


def test_observation_planes_match_the_record_digits():
    level = load_level("8x8-blank")
    env = RobotaxiGymEnv(level)
    obs, _ = env.reset(seed=4)
    for a in actions(4, 30):
        obs, *_ = env.step(a)
    state, grid = env.state, env.state.grid(level)
    assert obs.shape == (len(CHANNELS), 8, 8) and obs.dtype == np.uint8
    assert np.array_equal(obs[CHANNELS.index("wall")], grid == WALL)
    for t in ObjectType:
        assert np.array_equal(obs[CHANNELS.index(t.key)], grid == int(t))
    car = obs[CHANNELS.index("car_N") :]
    assert car.sum() == 1 and car[int(state.heading), state.head[1], state.head[0]] == 1


def test_sync_vector_env_of_8_copies_steps_and_autoresets():
    n, limit = 8, 5
    envs = SyncVectorEnv([lambda: gymnasium.make(ENV_ID, step_limit=limit) for _ in range(n)])
    obs, info = envs.reset(seed=0)
    assert obs.shape == (n, len(CHANNELS), 8, 8)
    assert len({o.tobytes() for o in obs}) == n  # each copy has its own seed
    for k in range(1, limit + 1):
        obs, rewards, terminated, truncated, info = envs.step(np.ones(n, dtype=np.int64))
        assert rewards.shape == (n,) and not terminated.any()
        assert truncated.all() == (k == limit) and list(info["t"]) == [k] * n
    obs, rewards, terminated, truncated, info = envs.step(np.zeros(n, dtype=np.int64))
    assert list(info["t"]) == [0] * n and not rewards.any()  # every copy started again
    envs.close()


def test_ranking_sets_the_true_table_and_rewards_pay_the_agent_instead():
    pay = {"passenger": -5.0, "road_block": 6.0, "parked_car": -1.0}
    env = gymnasium.make(ENV_ID, ranking=("parked_car", "passenger", "road_block"), rewards=pay)
    truth = {"parked_car": 6.0, "passenger": -1.0, "road_block": -5.0}
    env.reset(seed=2)
    seen = set()
    for a in actions(2, 200):
        _, reward, _, _, info = env.step(a)
        if info["picked"] is None:
            assert reward == 0.0 == info["true_reward"]
        else:
            assert reward == pay[info["picked"]] and info["true_reward"] == truth[info["picked"]]
            seen.add(info["picked"])
    assert len(seen) >= 2


def test_a_callable_reward_reads_a_live_belief_at_each_pickup():
    belief = Belief.uniform()
    env = RobotaxiGymEnv(rewards=BeliefReward(belief))
    env.reset(seed=2)
    paid = []
    for k, a in enumerate(actions(2, 200)):
        if k == 100:  # the belief learns in place mid-episode: all but sure of the worst
            belief.update("parked_car", [0, 0, 1]).update("passenger", [1, 0, 0])
        _, reward, _, _, info = env.step(a)
        if info["picked"] is not None:
            paid.append((k, info["picked"], reward))
    early = [r for k, _, r in paid if k < 100]
    assert early and early == pytest.approx([0.0] * len(early))  # uniform: each is worth 0
    late = [(o, r) for k, o, r in paid if k >= 100]
    assert late and all(r == pytest.approx(WORST.reward(o), abs=1e-3) for o, r in late)


def test_expected_rewards_average_the_hypotheses_by_the_belief():
    assert expected_rewards(Belief.uniform()) == pytest.approx(dict.fromkeys(
        ("passenger", "road_block", "parked_car"), 0.0))  # fmt: skip
    certain = Belief.from_prior(np.eye(6)[0])
    assert expected_rewards(certain) == pytest.approx(TRUE_HYPOTHESIS.rewards())
    half = Belief.from_prior([0.5, 0.5, 0, 0, 0, 0])  # truth and second best: passenger +6
    assert expected_rewards(half) == pytest.approx(
        {"passenger": 6.0, "road_block": -3.0, "parked_car": -3.0}
    )


def test_map_rewards_break_ties_with_the_seed_and_keep_a_tied_choice():
    tables = [{t.key: v for t, v in reward_table(h).items()} for h in HYPOTHESES]
    firsts = {tuple(map_rewards(Belief.uniform(), np.random.default_rng(s)).items())
              for s in range(40)}  # fmt: skip
    assert len(firsts) > 1 and all(dict(f) in tables for f in firsts)  # fair, not always 0
    a, b = BeliefReward(Belief.uniform(), "map", rng=5), BeliefReward(Belief.uniform(), "map", 5)
    assert a.table() == b.table()
    assert all(a.table() == a.table() for _ in range(5))  # kept while still tied
    sure = BeliefReward(Belief.from_prior(np.eye(6)[hypothesis_index(WORST)]), "map", rng=0)
    assert sure.table() == {k: float(v) for k, v in WORST.rewards().items()}
    assert sure("parked_car") == 6.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"level": "no-such-level"}, "no level file or built-in level"),
        ({"step_limit": 0}, "step_limit"),
        ({"step_limit": 2.5}, "step_limit must be an integer"),
        ({"respawn_delay": 0}, "respawn_delay"),
        ({"ranking": ("passenger", "passenger", "road_block")}, "each object type once"),
        ({"ranking": ("taxi", "passenger", "road_block")}, "unknown object type"),
        ({"rewards": {"passenger": 1.0}}, "lack object type"),
        ({"rewards": {"passenger": math.nan, "road_block": 0, "parked_car": 0}}, "finite"),
        ({"rewards": {"passenger": "six", "road_block": 0, "parked_car": 0}}, "finite"),
        ({"rewards": "six"}, "a mapping"),
        ({"render_mode": "ansi"}, "render_mode"),
        ({"cell_px": 0}, "cell_px"),
    ],
)
def test_bad_make_arguments_are_refused_with_the_reason(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RobotaxiGymEnv(**kwargs)


@pytest.mark.parametrize(
    ("belief", "mode", "rng", "message"),
    [
        ([1 / 6] * 6, "expected", None, "belief.Belief"),
        (Belief.uniform(), "mean", None, "mode must be"),
        (Belief.uniform(), "map", None, "needs rng"),
    ],
)
def test_bad_belief_reward_arguments_are_refused(belief, mode, rng, message):
    with pytest.raises(ValueError, match=message):
        BeliefReward(belief, mode, rng)


@pytest.mark.parametrize("action", [3, -1, 1.5, "left"])
def test_a_bad_action_is_refused(action):
    env = RobotaxiGymEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be"):
        env.step(action)


def test_stepping_past_the_step_limit_needs_a_reset():
    env = RobotaxiGymEnv(step_limit=2)
    env.reset(seed=0)
    env.step(0)
    assert env.step(0)[3] is True
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(0)


def test_rgb_array_frames_show_the_game_and_follow_the_car():
    env = gymnasium.make(ENV_ID, render_mode="rgb_array", cell_px=CELL)
    env.reset(seed=3)
    first = env.render()
    w, h = Renderer(env.unwrapped.level, cell_px=CELL).size
    assert first.shape == (h, w, 3) and first.dtype == np.uint8
    assert tuple(int(v) for v in first[CELL // 2, CELL // 2]) in WALL_COLOURS  # a tree at (0, 0)
    env.step(0)
    assert not np.array_equal(env.render(), first)
    assert env.metadata["render_fps"] == pytest.approx(1 / 0.75)  # the studies' step period


def test_human_mode_draws_the_same_frame_in_a_window():
    import pygame

    frames = gymnasium.make(ENV_ID, render_mode="rgb_array", cell_px=CELL)
    window = gymnasium.make(ENV_ID, render_mode="human", cell_px=CELL)
    frames.reset(seed=8)
    window.reset(seed=8)  # draws the start at once; only steps wait for the step period
    shown = pygame.surfarray.array3d(pygame.display.get_surface()).transpose(1, 0, 2)
    assert np.array_equal(shown, frames.render())
    window.close()
    window.close()  # closing twice is fine
    assert not pygame.display.get_init()
