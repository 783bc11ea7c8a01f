"""app.bridges.rankings: belief index i plans with exactly hypothesis i's reward table (all six)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from app.bridges.rankings import (
    belief_index,
    game_ranking,
    hypothesis,
    ranking_agent,
    reward_table,
    reward_tables,
    set_agent_hypothesis,
)
from belief import HYPOTHESES, OBJECTS, TRUE_HYPOTHESIS, Belief, choose_ranking
from robotaxi.agents import TRUE_RANKING, PlannerAgent
from robotaxi.env import RobotaxiEnv
from robotaxi.level import OBJECT_TYPES, ObjectType, load_level
from robotaxi.planner import solve

SEEDS = range(6)


@pytest.fixture(scope="module")
def level():
    return load_level("8x8-blank")


@pytest.fixture(scope="module")
def states(level):
    return [RobotaxiEnv(level).reset(seed=s) for s in SEEDS]


def direct_table(i: int) -> dict[ObjectType, float]:
    """Hypothesis i's rewards, written out by object name in the test itself."""
    return {ObjectType[name.upper()]: float(HYPOTHESES[i].reward(name)) for name in OBJECTS}


@pytest.mark.parametrize("i", range(len(HYPOTHESES)))
def test_belief_index_i_gets_hypothesis_is_reward_table(level, states, i):
    h = HYPOTHESES[i]
    for table in (reward_table(i), reward_table(h), reward_tables()[i]):
        assert {t.key: table[t] for t in OBJECT_TYPES} == h.rewards()
    agent = ranking_agent(level, i)
    for t in OBJECT_TYPES:
        assert agent.rewards[t] == h.reward(t.key) == h.reward(t)
    assert [t.key for t in agent.ranking] == list(h.ranking())
    assert belief_index(agent.ranking) == i and hypothesis(i) is h
    # The agent plans exactly as a planner handed hypothesis i's table directly.
    direct = PlannerAgent(level, direct_table(i))
    for state in states:
        np.testing.assert_array_equal(agent.plan(state).policy, direct.plan(state).policy)
        assert agent.act(state) == direct.act(state)


def test_the_states_tell_all_six_rankings_apart(level, states):
    # Otherwise the plan comparison above could not see two hypotheses swapped (the old
    # second list of rankings differed from the belief's at positions 3 and 4).
    policies = [
        np.concatenate([solve(level, s.objects, direct_table(i)).policy[0] for s in states])
        for i in range(len(HYPOTHESES))
    ]
    for a, b in itertools.combinations(range(len(HYPOTHESES)), 2):
        assert not np.array_equal(policies[a], policies[b]), (a, b)


def test_planning_all_six_at_once_follows_the_belief_order(level, states):
    for state in states[:3]:
        six = solve(level, state.objects, reward_tables())
        for i in range(len(HYPOTHESES)):
            alone = solve(level, state.objects, direct_table(i))
            np.testing.assert_array_equal(six.policy[i], alone.policy[0])


def test_objects_cross_by_name_not_by_value():
    # ObjectType.PASSENGER == 1, which as a belief object index would be road_block.
    assert reward_table(TRUE_HYPOTHESIS) == {
        ObjectType.PASSENGER: 6.0,
        ObjectType.ROAD_BLOCK: -1.0,
        ObjectType.PARKED_CAR: -5.0,
    }
    assert game_ranking(TRUE_HYPOTHESIS) == TRUE_RANKING
    assert sorted(belief_index(r) for r in itertools.permutations(OBJECT_TYPES)) == list(range(6))


def test_an_agent_follows_its_belief_through_the_conversion(level, states):
    rng = np.random.default_rng(0)
    b = Belief.uniform()
    current = choose_ranking(b, rng)  # the first ranking: the prior's MAP, a fair pick
    agent = ranking_agent(level, current)
    for _ in range(30):  # evidence for hypothesis 4: road_block +6, parked_car -1
        b.update("road_block", [0.05, 0.05, 0.9]).update("parked_car", [0.05, 0.9, 0.05])
    current = choose_ranking(b, rng, current)
    set_agent_hypothesis(agent, current)
    assert current == 4 and agent.rewards == direct_table(4)
    direct = PlannerAgent(level, direct_table(4))
    assert [agent.act(s) for s in states] == [direct.act(s) for s in states]


@pytest.mark.parametrize("bad", [6, -1, True, 1.5, "passenger", None])
def test_bad_hypotheses_are_refused(bad):
    with pytest.raises(ValueError, match=r"belief index 0\.\.5"):
        reward_table(bad)
