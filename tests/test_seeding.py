"""One episode seed, two independent random streams: the environment's and the agent's.

Giving both the same integer made their streams coincide: the mixed agent's first planner was
decided by the same first draw that placed the first passenger.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest
from scipy.stats import chi2_contingency

from robotaxi.agents import MixedAgent, RandomAgent
from robotaxi.env import RobotaxiEnv
from robotaxi.episode import rollout
from robotaxi.level import ObjectType, load_level

SEEDS = range(300)


def first_passenger_and_mode(episode, agent: MixedAgent) -> tuple[int, int]:
    """(road-cell index of the first passenger placed, the mixed agent's first mode)."""
    start = episode.states[0]
    cell = next(c for c, t in start.objects.items() if t == ObjectType.PASSENGER)
    return episode.level.road_cells.index(cell), agent.mode


def assert_independent(pairs: list[tuple[int, int]]) -> None:
    modes_by_cell = defaultdict(set)
    for cell, mode in pairs:
        modes_by_cell[cell].add(mode)
    # With a shared stream the first mode is a function of the first passenger's cell.
    assert any(len(m) > 1 for m in modes_by_cell.values()), "mode is a function of the cell"
    # And statistically: cell (in 4 bands of the 34 free cells) against mode, chi-square test
    # of independence (fixed seeds, so the p-value is a fixed number, not a flaky one).
    table = np.zeros((4, 3))
    for cell, mode in pairs:
        table[min(cell * 4 // 34, 3), mode] += 1
    assert chi2_contingency(table).pvalue > 0.01, table


def test_episode_seeds_are_two_different_reproducible_streams():
    from robotaxi.episode import episode_seeds

    env_seed, agent_seed = episode_seeds(7)
    assert episode_seeds(7) == (env_seed, agent_seed)  # the same on every call
    assert env_seed != agent_seed and episode_seeds(8) != (env_seed, agent_seed)
    env_draws = np.random.default_rng(env_seed).integers(2**32, size=16)
    agent_draws = np.random.default_rng(agent_seed).integers(2**32, size=16)
    shared = np.random.default_rng(7).integers(2**32, size=16)  # what both used to get
    assert not np.array_equal(env_draws, agent_draws)
    assert not np.array_equal(env_draws, shared) and not np.array_equal(agent_draws, shared)
    assert episode_seeds(None) == (None, None)
    with pytest.raises(ValueError, match="non-negative integer"):
        episode_seeds(-1)


def test_rollout_gives_the_env_and_the_agent_independent_streams():
    level = load_level("8x8-blank")
    env, agent = RobotaxiEnv(level), MixedAgent(level)
    pairs = [first_passenger_and_mode(rollout(env, agent, seed=s, max_steps=0), agent)
             for s in SEEDS]  # fmt: skip
    assert_independent(pairs)


def test_run_episode_gives_the_env_and_the_agent_independent_streams(monkeypatch):
    from robotaxi import game

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    level = load_level("8x8-blank")
    env, agent = RobotaxiEnv(level), MixedAgent(level)
    config = game.ViewConfig(headless=True, step_period=0.0, cell_px=8)
    pairs = []
    for s in SEEDS[:150]:
        episode = game.run_episode(env, agent, config, seed=s, max_steps=0)
        pairs.append(first_passenger_and_mode(episode, agent))
    assert_independent(pairs)


def test_a_seed_gives_the_same_episode_with_or_without_a_view(monkeypatch):
    from robotaxi import game

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    level = load_level("8x8-blank")

    def fast(seed):
        return rollout(RobotaxiEnv(level), MixedAgent(level), seed=seed, max_steps=60)

    def viewed(seed):
        config = game.ViewConfig(headless=True, step_period=0.0, cell_px=8)
        return game.run_episode(RobotaxiEnv(level), MixedAgent(level), config, seed=seed,
                                max_steps=60)  # fmt: skip

    a, b, c = fast(5), fast(5), viewed(5)
    assert a.states == b.states == c.states and a.actions == b.actions == c.actions
    assert fast(6).states != a.states
    for key in ("seed", "env_seed", "agent_seed"):
        assert a.info[key] == c.info[key]


def test_reset_with_an_integer_still_works_directly():
    from robotaxi.episode import episode_seeds

    level = load_level("8x8-blank")
    assert RobotaxiEnv(level).reset(seed=5) == RobotaxiEnv(level).reset(seed=5)
    # rollout's start state is the env reset with the derived environment seed
    env_seed, agent_seed = episode_seeds(5)
    episode = rollout(RobotaxiEnv(level), RandomAgent(), seed=5, max_steps=0)
    assert episode.states[0] == RobotaxiEnv(level).reset(seed=env_seed)
    assert (episode.info["env_seed"], episode.info["agent_seed"]) == (env_seed, agent_seed)


def test_training_seeds_its_initialiser_and_its_batch_sampler_apart():
    import torch

    from reaction.training import torch_seeds

    init, sample = torch_seeds(7)
    assert init != sample and torch_seeds(7) == (init, sample)
    # the sampler's permutation is not the one the initialiser's generator would draw
    a = torch.randperm(100, generator=torch.Generator().manual_seed(init))
    b = torch.randperm(100, generator=torch.Generator().manual_seed(sample))
    assert not torch.equal(a, b)


def test_no_two_folds_of_a_search_or_of_two_seeds_share_a_training_run():
    from reaction.search import trial_seed
    from reaction.training import fold_training_seeds, run_seeds

    # a search: trial t of seed s trains fold i with fold_training_seeds(trial_seed(s, t))[i]
    searched = [fold_training_seeds(trial_seed(s, t), 5) for s in range(3) for t in range(20)]
    flat = [x for folds in searched for x in folds]
    assert len(set(flat)) == len(flat) == 3 * 20 * 5
    # cross-validation with neighbouring --seed values, and the final runs of those seeds
    cv = [x for s in range(50) for x in fold_training_seeds(s, 17)]
    runs = [x for s in range(50) for x in run_seeds(s, 4)[1:]]
    assert len(set(cv)) == len(cv) and not set(cv) & set(runs)
