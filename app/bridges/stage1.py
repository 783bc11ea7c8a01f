"""Stage-1 data: simulated participants watching the behaviour agent, written as a dataset."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from tqdm import tqdm

from app.bridges.timelines import episode_timeline
from reaction.dataset import DatasetWriter
from reaction.simulator import ANNOTATIONS, ReactionModel, SimulatedParticipant
from robotaxi.agents import MixedAgent
from robotaxi.env import RobotaxiEnv
from robotaxi.episode import rollout
from robotaxi.level import load_level
from robotaxi.timing import STAGE1_PICKUP_PERIOD, STAGE1_STEP_PERIOD


@dataclass(frozen=True)
class SimulationConfig:
    """How a simulated stage-1 dataset is made (saved in its dataset.json)."""

    participants: int = 17
    episodes: int = 3  # per participant
    pool: int = 6  # distinct behaviour-agent episodes to draw from, as in the study
    seed: int = 0
    level: str = "8x8-blank"
    step_period: float = STAGE1_STEP_PERIOD
    pickup_period: float = STAGE1_PICKUP_PERIOD
    timing_jitter: float = 0.02  # s, uniform, on each step's display time
    clock_offset: tuple[float, float] = (0.5, 3.0)  # camera starts this long before the game

    def __post_init__(self) -> None:
        for name in ("participants", "episodes", "pool"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise SimulationError(f"{name}: must be an integer >= 1, got {value!r}")
        if self.episodes > self.pool:
            raise SimulationError(
                f"episodes: {self.episodes} per participant cannot be drawn without"
                f" repetition from a pool of {self.pool} (raise --pool)"
            )
        periods = (self.step_period, self.pickup_period, self.timing_jitter, *self.clock_offset)
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in periods):
            raise SimulationError(
                "step_period, pickup_period, timing_jitter and clock_offset must be numbers"
            )
        if self.step_period <= 0 or self.pickup_period <= 0:
            raise SimulationError("step_period and pickup_period must be > 0 s")
        if not 0 <= self.timing_jitter < min(self.step_period, self.pickup_period) / 2:
            # larger jitter could put a step before the previous one
            raise SimulationError("timing_jitter must lie in [0, half the shortest step period)")
        if not 0 <= self.clock_offset[0] <= self.clock_offset[1] <= 3600:
            raise SimulationError("clock_offset must be a range (low, high) within 0-3600 s")


class SimulationError(ValueError):
    """A simulation setting that cannot make a dataset (names the setting)."""


@dataclass(frozen=True)
class SimulatedEpisode:
    """One episode a simulated participant watched: the ``index``-th of theirs, the pool's
    ``pool_index``-th behaviour episode, its timeline and what their face did."""

    index: int
    pool_index: int
    clock_offset: float
    timeline: Any  # reaction.timeline.Timeline
    session: Any  # reaction.simulator's watch result: frames and annotations


@dataclass(frozen=True)
class SimulatedPerson:
    """A simulated participant and the episodes they watch. ``episodes`` draws as it is
    iterated: consume it whole, in order, before the next person (the draws are shared)."""

    pid: str
    seed: int
    participant: SimulatedParticipant
    watched: list[int]
    episodes: Iterator[SimulatedEpisode]


@dataclass(frozen=True)
class SimulationDraws:
    """Everything a simulated stage-1 study draws from its seed, in the order it is drawn."""

    pool_seeds: list[int]
    pool: list[Any]  # robotaxi.episode.Episode, the behaviour episodes
    level: Any  # robotaxi.level.Level
    people: Iterator[SimulatedPerson]


def simulation_draws(config: SimulationConfig, model: ReactionModel) -> SimulationDraws:
    """The draws of a simulated study, for every writer of one (a dataset folder, a study
    store): one ``SeedSequence(config.seed)`` spawned into the behaviour pool's episodes, the
    participants and the draws of who watches what when, so the same seed gives the same
    study wherever it is written."""
    pool_seq, people_seq, draw_seq = np.random.SeedSequence(config.seed).spawn(3)
    level = load_level(config.level)
    env, agent = RobotaxiEnv(level), MixedAgent(level)
    pool_seeds = [int(s.generate_state(1)[0]) for s in pool_seq.spawn(config.pool)]
    pool = [rollout(env, agent, seed=s) for s in pool_seeds]
    draw = np.random.default_rng(draw_seq)
    person_seeds = [int(s.generate_state(1)[0]) for s in people_seq.spawn(config.participants)]

    def episodes(person: SimulatedParticipant, watched: list[int]) -> Iterator[SimulatedEpisode]:
        for j, i in enumerate(watched):
            offset = float(np.round(draw.uniform(*config.clock_offset), 3))
            timeline = episode_timeline(
                pool[i], config.step_period, config.pickup_period, clock_offset=offset,
                jitter=config.timing_jitter, seed=int(draw.integers(2**31)),
            )  # fmt: skip
            timeline.info.update(pool_index=i, pool_seed=pool_seeds[i])
            yield SimulatedEpisode(j, i, offset, timeline, person.watch(timeline, seed=j))

    def people() -> Iterator[SimulatedPerson]:
        for k, pseed in enumerate(person_seeds):
            pid = f"P{k + 1:02d}"
            person = SimulatedParticipant(model, seed=pseed, participant_id=pid)
            watched = [int(i) for i in draw.choice(config.pool, config.episodes, replace=False)]
            yield SimulatedPerson(pid, pseed, person, watched, episodes(person, watched))

    return SimulationDraws(pool_seeds, pool, level, people())


def simulate_dataset(
    out,
    config: SimulationConfig,
    model: ReactionModel | None = None,
    overwrite: bool = False,
    progress: bool = False,
    population: dict[str, Any] | None = None,
) -> str:
    """Write a simulated stage-1 dataset to ``out``; returns a one-line summary.

    ``population`` is what dataset.json records about where ``model`` came from (see
    ``reaction.simulator.load_population``); by default the packaged ``default`` when
    ``model`` is the default model, else unnamed. ``out`` must be absent or empty unless
    ``overwrite`` (see :class:`DatasetWriter`). The index is rewritten after every episode, so
    a crash leaves a dataset marked incomplete."""
    model = model or ReactionModel()
    if population is None:
        default = model == ReactionModel()
        population = {"name": "default" if default else None, "file": None, "packaged": default}
    draws = simulation_draws(config, model)
    writer = DatasetWriter(out, {
        "name": f"simulated stage-1 dataset (seed {config.seed})",
        "simulated": True,
        "generator": {"tool": "empathic simulate-dataset", "config": asdict(config),
                      "population": population, "reaction_model": model.to_dict(),
                      "pool_seeds": draws.pool_seeds},
    }, overwrite=overwrite)  # fmt: skip
    total = config.participants * config.episodes
    bar = tqdm(total=total, desc="simulating", unit="episode", disable=not progress)
    events = 0
    for person in draws.people:
        writer.add_participant(
            person.pid,
            {
                "simulated": True,
                "survey": None,
                "watched_pool": person.watched,
                "reaction_params": person.participant.params.to_dict(),
            },
        )
        for w in person.episodes:
            writer.add_episode(
                person.pid,
                f"episode_{w.index + 1}",
                w.session.frames,
                w.timeline,
                (ANNOTATIONS, w.session.annotations),
            )
            events += len(w.timeline.events())
            bar.update()
    bar.close()
    writer.close()
    return (
        f"{config.participants} participants x {config.episodes} episodes, {events} reward events"
    )
