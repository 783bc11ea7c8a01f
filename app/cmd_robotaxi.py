"""``empathic robotaxi ...``: play, watch an agent, check legacy records."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from robotaxi.level import OBJECT_TYPES, LevelError, ObjectType, builtin_levels, load_level


def parse_rewards(text: str) -> dict[ObjectType, float]:
    """``passenger=6,road_block=-1,parked_car=-5`` (any subset) -> rewards by object type."""
    out: dict[ObjectType, float] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        key, sep, value = part.partition("=")
        if not sep:
            raise argparse.ArgumentTypeError(f"expected TYPE=VALUE, got {part!r}")
        try:
            out[ObjectType.from_key(key)] = float(value)
        except ValueError as e:
            raise argparse.ArgumentTypeError(
                str(e) if "object type" in str(e) else f"{value!r} is not a number"
            ) from None
    return out


def register(commands: argparse._SubParsersAction) -> None:
    group = commands.add_parser(
        "robotaxi",
        help="the Robotaxi game: play it, watch an agent, check legacy records",
        description="The Robotaxi grid world of the EMPATHIC studies.",
    )
    sub = group.add_subparsers(dest="robotaxi_command", metavar="COMMAND", required=True)

    def view_options(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--level",
            default="8x8-blank",
            help=f"built-in level ({', '.join(builtin_levels())}) or a level JSON file",
        )
        p.add_argument("--seed", type=int, default=0, help="seed of the episode (default 0)")
        p.add_argument("--episodes", type=int, default=1, help="episodes to run (default 1)")
        p.add_argument(
            "--step-period",
            type=float,
            default=0.75,
            metavar="SECONDS",
            help="seconds per step as the participant sees it (default 0.75, as in"
            " the studies; 0 = as fast as possible)",
        )
        p.add_argument(
            "--max-steps",
            type=int,
            default=None,
            help="stop each episode after this many steps (default: the level's limit)",
        )
        p.add_argument(
            "--headless",
            action="store_true",
            help="no window (SDL dummy driver); combine with --screenshots",
        )
        p.add_argument(
            "--screenshots",
            type=Path,
            default=None,
            metavar="DIR",
            help="save a PNG of every step into DIR (one sub-folder per episode)",
        )
        p.add_argument(
            "--skin",
            choices=("amber", "jade", "ruby"),
            default="amber",
            help="the taxi's look (it never changes the policy)",
        )

    watch = sub.add_parser(
        "watch",
        help="watch an agent drive",
        description="Watch an agent drive the taxi. 'mixed' is the stage-1 behaviour policy"
        " (three pseudo-optimal planners, switching with probability 0.1 per step).",
    )
    watch.add_argument("--agent", choices=("mixed", "random", "planner"), default="mixed")
    watch.add_argument(
        "--mixed-rule", choices=("switch", "redraw"), default="switch",
        help="how the mixed agent changes planner (probability 0.1 per step): switch to one of"
             " the other two (default; matches the recorded episodes) or redraw among all"
             " three (the thesis's wording)",
    )  # fmt: skip
    watch.add_argument(
        "--rewards",
        type=parse_rewards,
        default=None,
        metavar="TYPE=V,...",
        help="the planner agent's reward beliefs, e.g. passenger=6,road_block=-1,"
        "parked_car=-5 (default: the level's rewards)",
    )
    view_options(watch)
    watch.set_defaults(run=_watch)

    play = sub.add_parser(
        "play",
        help="drive the taxi yourself (practice)",
        description="Drive the taxi with the arrow keys (absolute directions; the opposite of"
        " your heading keeps going straight). Practice: earnings do not count."
        " ESC or closing the window ends the episode.",
    )
    view_options(play)
    play.set_defaults(run=_play)

    verify = sub.add_parser(
        "verify-record",
        help="re-simulate legacy .record files with our rules",
        description="Re-simulate every transition of the original game's .record files with"
        " our engine (action recovered from the record, spawn cells read from the"
        " next grid) and report each mismatch. Exit status 0 only if every"
        " transition of every file matches; 1 if any does not; 2 if a file cannot"
        " be read.",
    )
    verify.add_argument("files", nargs="+", type=Path, metavar="FILE", help=".record files")
    verify.add_argument(
        "--rewards",
        type=parse_rewards,
        default=None,
        metavar="TYPE=V,...",
        help="reward of each object type (default: inferred from each record)",
    )
    verify.add_argument(
        "--respawn-delay",
        type=int,
        default=3,
        help="steps before a taken object is replaced (default 3)",
    )
    verify.add_argument(
        "--show",
        type=int,
        default=20,
        metavar="N",
        help="print at most N mismatches per episode (default 20)",
    )
    verify.set_defaults(run=_verify)


def _verify(args: argparse.Namespace) -> int:
    from robotaxi.legacy import DEFAULT_REWARDS, RecordError, read_records, verify_record

    status = 0
    for path in args.files:
        try:
            records = read_records(path)
        except RecordError as e:
            print(f"error: {e}", file=sys.stderr)
            status = max(status, 2)
            continue
        for i, record in enumerate(records):
            name = f"{path}" + (f" [episode {i + 1}/{len(records)}]" if len(records) > 1 else "")
            rewards = None
            if args.rewards is not None:
                rewards = {**DEFAULT_REWARDS, **args.rewards}
            try:
                result = verify_record(record, rewards, args.respawn_delay)
            except (RecordError, LevelError) as e:
                print(f"error: {name}: {e}", file=sys.stderr)
                status = max(status, 2)
                continue
            how = "inferred" if result.rewards_inferred else "given"
            values = " ".join(f"{t.key} {result.level.rewards[t]:+g}" for t in OBJECT_TYPES)
            head = f"{name}: {record.n_steps} steps, rewards {values} ({how})"
            if result.ok:
                print(f"{head}: all transitions match")
                continue
            status = max(status, 1)
            print(f"{head}: {len(result.mismatches)} mismatch(es)")
            for m in result.mismatches[: args.show]:
                print(f"  {m}")
            if len(result.mismatches) > args.show:
                print(f"  ... and {len(result.mismatches) - args.show} more (--show N)")
    return status


def _make_agent(args: argparse.Namespace, level):
    from robotaxi.agents import MixedAgent, PlannerAgent, RandomAgent

    if args.agent == "mixed":
        return MixedAgent(level, rule=args.mixed_rule)
    if args.agent == "random":
        return RandomAgent()
    return PlannerAgent(level, {**level.rewards, **(args.rewards or {})})


def _watch(args: argparse.Namespace) -> int:
    return _run(args, human=False)


def _play(args: argparse.Namespace) -> int:
    return _run(args, human=True)


def _run(args: argparse.Namespace, human: bool) -> int:
    from tqdm import tqdm

    from robotaxi.agents import HumanAgent
    from robotaxi.env import RobotaxiEnv
    from robotaxi.game import ViewConfig, run_episode
    from robotaxi.view import format_dollars

    try:
        level = load_level(args.level)
    except LevelError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.step_period < 0 or args.episodes < 1:
        print("error: --step-period must be >= 0 and --episodes >= 1", file=sys.stderr)
        return 2
    env = RobotaxiEnv(level)
    agent = HumanAgent() if human else _make_agent(args, level)
    if human:
        print("practice episode: drive with the arrow keys; earnings do not count")
    for k in range(args.episodes):
        shots = None
        if args.screenshots is not None:
            shots = args.screenshots / f"episode_{k:03d}" if args.episodes > 1 else args.screenshots
        config = ViewConfig(
            step_period=args.step_period, headless=args.headless, screenshots=shots, skin=args.skin
        )
        total = min(level.step_limit, args.max_steps or level.step_limit)
        # a progress bar where there is no window to look at
        bar = tqdm(
            total=total,
            desc=f"episode {k + 1}",
            unit="step",
            leave=False,
            disable=not args.headless,
        )
        try:
            episode = run_episode(
                env,
                agent,
                config,
                seed=args.seed + k,
                human=agent if human else None,
                max_steps=args.max_steps,
                on_step=lambda result, t, bar=bar: bar.update(),
            )
        except RuntimeError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        finally:
            bar.close()
        picks = ", ".join(f"{n} {t.key}" for t, n in episode.pickups().items())
        who = "you" if human else f"{args.agent} agent"
        print(
            f"episode {k + 1} (seed {args.seed + k}, {who}): {len(episode)} steps,"
            f" earnings {format_dollars(episode.score)} ({picks})"
        )
        if shots is not None:
            print(f"  screenshots in {shots}")
    return 0
