"""``empathic simulate-dataset`` and ``empathic dataset check``: stage-1 datasets."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from app.argtypes import POSITIVE_INT, SEED, int_in
from app.errors import EXIT_OK, EXIT_VERDICT, CommandError

CHECK_EPILOG = (
    "Exit status: 0 no problem (warnings, if any, are printed: they cost some events their"
    " windows but nothing else); 1 problems found, all of them listed (what train would refuse"
    " or get wrong); 2 DIR cannot be read as a dataset at all (not a folder, no readable"
    " dataset.json of format empathic-dataset/1)."
)


def register(commands: argparse._SubParsersAction) -> None:
    from reaction.simulator import population_names

    packaged = ", ".join(population_names())
    sim = commands.add_parser(
        "simulate-dataset", help="write a simulated stage-1 dataset",
        description="Simulated participants watch episodes of the stage-1 behaviour agent at"
                    " the studies' pace and react (see reaction.simulator); writes their"
                    " OpenFace-format frames, the episode timelines and gesture annotations in"
                    " the dataset layout of docs/dataset.md. Generation runs on simulated"
                    " time: a 17-participant dataset takes about a minute.",
        epilog="OUT must be absent or an empty folder (--force writes into a non-empty one,"
               " replacing the files a dataset has); it may not be a symbolic link, a file,"
               " a folder inside another dataset, or hold the --population file. train needs"
               " at least 2 episodes per participant (one is held out), search and train --cv"
               " at least 3. An interrupted run leaves a dataset marked incomplete."
               f" Packaged populations: {packaged} (docs/dataset.md, 'Populations').",
    )  # fmt: skip
    sim.add_argument("out", type=Path, metavar="OUT", help="folder to create (absent or empty)")
    sim.add_argument("--participants", type=int_in(1, 10_000), default=17)
    sim.add_argument(
        "--episodes", type=POSITIVE_INT, default=3, help="episodes per participant (<= --pool)"
    )
    sim.add_argument(
        "--pool",
        type=int_in(1, 10_000),
        default=6,
        help="distinct recorded episodes participants' episodes are drawn from"
        " (the study showed 3 of 6)",
    )
    sim.add_argument("--seed", type=SEED, default=0)
    sim.add_argument("--level", default="8x8-blank")
    sim.add_argument(
        "--population",
        default=None,
        metavar="FILE|NAME",
        help=f"who the participants are: a packaged population ({packaged}; default: default)"
        " or a JSON file of reaction-model parameters (the fields of"
        " reaction.simulator.ReactionModel; missing ones take the defaults)",
    )
    # the old form of --population FILE, kept so that existing scripts keep working
    sim.add_argument("--model", type=Path, default=None, help=argparse.SUPPRESS)
    sim.add_argument(
        "--force", action="store_true", help="write into a non-empty folder, replacing files"
    )
    # the old name of --force, kept so that existing scripts keep working
    sim.add_argument("--overwrite", action="store_true", dest="force", help=argparse.SUPPRESS)
    sim.set_defaults(run=_simulate)

    ds = commands.add_parser("dataset", help="inspect stage-1 datasets")
    dsub = ds.add_subparsers(dest="dataset_command", metavar="COMMAND", required=True)
    check = dsub.add_parser(
        "check", help="validate a dataset and print its summary",
        description="Read every file of a dataset, report every problem and warning in one"
                    " run, and print its summary: participants, episodes, frames, events per"
                    " reward class, face-lost ratio.",
        epilog=CHECK_EPILOG,
    )  # fmt: skip
    check.add_argument("root", type=Path, metavar="DIR")
    check.add_argument("--json", action="store_true", help="print the summary as JSON")
    check.set_defaults(run=_check)


def check_dataset_output(out: Path, model: Path | None, force: bool) -> None:
    """Refuse an OUT folder that simulate-dataset may not write, before any work starts
    (``model``: the population file read, if any)."""
    from app.outputs import check_output_dir
    from reaction.dataset import enclosing_dataset

    check_output_dir(out, [], inputs=[model], force=force, what="output folder")
    if out.exists():
        if not out.is_dir():
            raise CommandError(out, "the output folder is not a folder")
        if not force and any(out.iterdir()):
            raise CommandError(out, "exists and is not empty; choose another folder or --force")
    outer = enclosing_dataset(out)
    if outer is not None:
        raise CommandError(out, f"lies inside the dataset {outer}; choose a folder outside it")
    if model is not None and model.resolve().is_relative_to(out.resolve()):
        raise CommandError(out, f"holds the input {model}; choose another folder")


def _read_population(args: argparse.Namespace):
    """The reaction model and what dataset.json records about it, from --population (or its
    old form --model FILE)."""
    from reaction.simulator import DEFAULT_POPULATION, load_population, read_population

    if args.model is not None:
        if args.population is not None:
            raise CommandError("--model", "is the old name of --population FILE: give one of them")
        # always a file, as it always was (a file named like a packaged population included)
        info = {"name": args.model.stem, "file": str(args.model), "packaged": False}
        return read_population(args.model), info
    return load_population(DEFAULT_POPULATION if args.population is None else args.population)


def _simulate(args: argparse.Namespace) -> int:
    from app.bridges.stage1 import SimulationConfig, simulate_dataset
    from app.errors import warn
    from reaction.dataset import MIN_EPISODES_FOLDS, MIN_EPISODES_SPLIT
    from reaction.timeline import REWARD_CLASSES
    from robotaxi.level import load_level

    # everything is checked before the first episode is simulated
    model, population = _read_population(args)
    source = None if population["file"] is None else Path(population["file"])
    check_dataset_output(args.out, source, args.force)
    config = SimulationConfig(
        participants=args.participants,
        episodes=args.episodes,
        pool=args.pool,
        seed=args.seed,
        level=args.level,
    )
    level = load_level(config.level)
    odd = {t.key: r for t, r in level.rewards.items() if float(r) not in REWARD_CLASSES}
    if odd:  # every event's label is its reward class: no other reward can be simulated
        where = config.level if Path(str(config.level)).is_file() else "--level"
        raise CommandError(
            where,
            f"rewards {odd} are not reward classes {REWARD_CLASSES}: a simulated participant"
            " reacts to those three",
        )
    if args.episodes < MIN_EPISODES_SPLIT:
        warn(
            f"--episodes {args.episodes}: train needs at least {MIN_EPISODES_SPLIT} episodes per"
            " participant (one is held out)"
        )
    elif args.episodes < MIN_EPISODES_FOLDS:
        warn(
            f"--episodes {args.episodes}: search and train --cv need at least"
            f" {MIN_EPISODES_FOLDS} episodes per participant"
        )
    report = simulate_dataset(
        args.out, config, model, overwrite=args.force, progress=True, population=population
    )
    print(f"wrote {args.out}: {report} (population {population['name']})")
    return EXIT_OK


def _check(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from reaction.dataset import DatasetError, check_dataset

    report = check_dataset(
        args.root, progress=lambda it: tqdm(it, desc="reading", unit="episode", leave=False)
    )
    if report.unreadable:
        raise DatasetError(report.unreadable)  # exit 2: not a dataset at all
    totals = report.totals()
    if args.json:
        print(
            json.dumps(
                {"ok": report.ok, "problems": report.problems, "warnings": report.warnings}
                | totals,
                indent=2,
            )
        )
        return EXIT_OK if report.ok else EXIT_VERDICT
    print(
        f"{report.root}: {totals['participants']} participants, {totals['episodes']} episodes,"
        f" {totals['frames']:,} frames ({totals['hours']:.2f} h)"
    )
    ev = totals["events"]
    print(f"  reward events: {ev['-5']} at -5, {ev['-1']} at -1, {ev['+6']} at +6")
    print(
        f"  face lost in {totals['face_lost_ratio']:.1%} of frames;"
        f" {totals['annotated_episodes']} episodes annotated"
    )
    if report.episodes:
        print(f"  {'participant':<12} {'episodes':>8} {'frames':>8} {'events':>7} {'lost':>6}")
        by: dict[str, list] = {}
        for e in report.episodes:
            by.setdefault(e.participant, []).append(e)
        for pid, eps in by.items():
            frames = sum(e.frames for e in eps)
            lost = sum(e.face_lost for e in eps) / max(frames, 1)
            print(
                f"  {pid:<12} {len(eps):>8} {frames:>8} {sum(sum(e.events) for e in eps):>7}"
                f" {lost:>6.1%}"
            )
    if report.warnings:
        print(f"{len(report.warnings)} warning(s):")
        for w in report.warnings:
            print(f"  - {w}")
    if report.problems:
        print(f"{len(report.problems)} problem(s):")
        for p in report.problems:
            print(f"  - {p}")
        return EXIT_VERDICT
    print("ok")
    return EXIT_OK
