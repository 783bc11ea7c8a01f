"""``empathic robotaxi ...``: play, watch an agent, check legacy records.

Outputs of ``watch`` (always headless, with ``--out DIR`` in a window), per episode N:
``episode_N.gif`` (the episode as an animation), ``episode_N.png`` (a summary: a few frames and
the earnings over time) and ``episode_N.json`` (the trajectory: seeds, every step's action,
reward and state). Headless, the default folder is ``runs/watch-<date>-<time>/``.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

from app.argtypes import NON_NEGATIVE_INT, POSITIVE_INT, SEED, float_in, int_in
from app.errors import EXIT_ERROR, EXIT_OK, EXIT_VERDICT, CommandError, error
from app.outputs import check_output, check_output_dir, write_bytes, write_text
from robotaxi.level import (
    MAX_ABS_REWARD,
    OBJECT_TYPES,
    LevelError,
    ObjectType,
    builtin_levels,
    level_file,
    load_level,
)
from robotaxi.timing import STUDY_STEP_PERIOD

"""Seconds per step in the studies (and in a window by default)."""
GIF_WIDTH = 480
"""Width in pixels of the saved animation (frames are scaled down to it, never up)."""
GIF_STEP_MS = 120
"""Milliseconds per step in the saved animation (a 200-step episode plays in 24 s)."""
SCREENSHOT_NAME = re.compile(r"step_\d{4}\.png")


def parse_rewards(text: str) -> dict[ObjectType, float]:
    """``passenger=6,road_block=-1,parked_car=-5`` (any subset) -> rewards by object type."""
    out: dict[ObjectType, float] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        key, sep, value = part.partition("=")
        if not sep:
            raise argparse.ArgumentTypeError(f"expected TYPE=VALUE, got {part!r}")
        try:
            t = ObjectType.from_key(key)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        try:
            reward = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{value!r} is not a number") from None
        if not (math.isfinite(reward) and abs(reward) <= MAX_ABS_REWARD):
            raise argparse.ArgumentTypeError(
                f"{t.key}={value}: a reward must be a finite number of at most"
                f" {MAX_ABS_REWARD:g} in size"
            )
        out[t] = reward
    if not out:
        raise argparse.ArgumentTypeError("expected TYPE=VALUE,...")
    return out


def register(commands: argparse._SubParsersAction) -> None:
    group = commands.add_parser(
        "robotaxi",
        help="the Robotaxi game: play it, watch an agent, check legacy records",
        description="The Robotaxi grid world of the EMPATHIC studies.",
    )
    sub = group.add_subparsers(dest="robotaxi_command", metavar="COMMAND", required=True)

    def view_options(p: argparse.ArgumentParser, watch: bool) -> None:
        p.add_argument(
            "--level",
            default="8x8-blank",
            help=f"built-in level ({', '.join(builtin_levels())}) or a level JSON file",
        )
        p.add_argument("--seed", type=SEED, default=0, help="seed of the first episode (default 0)")
        p.add_argument(
            "--episodes", type=int_in(1, 1000), default=1, help="episodes to run (default 1)"
        )
        p.add_argument(
            "--step-period",
            type=float_in(0.0, 60.0),
            default=None,
            metavar="SECONDS",
            help=f"seconds per step (default {STUDY_STEP_PERIOD}, the studies' pace"
            + (", in a window; headless: 0, as fast as possible" if watch else "")
            + "; 0 = as fast as possible)",
        )
        p.add_argument(
            "--max-steps",
            type=POSITIVE_INT,
            default=None,
            metavar="N",
            help="stop each episode after N steps (default: the level's limit)",
        )
        p.add_argument(
            "--scale",
            type=float_in(0.1, 3.0),
            default=1.0,
            metavar="F",
            help="size of the view: F x 80 px a cell (default 1; a window is still shrunk to"
            " fit the display)",
        )
        p.add_argument(
            "--screenshots",
            type=Path,
            default=None,
            metavar="DIR",
            help="save a PNG of every step into DIR (one sub-folder per episode); DIR must be"
            " empty or new",
        )
        p.add_argument(
            "--skin",
            choices=("amber", "jade", "ruby"),
            default="amber",
            help="the taxi's look (it never changes the policy)",
        )
        p.add_argument(
            "--force",
            action="store_true",
            help="replace existing outputs (old step_NNNN.png screenshots in DIR are removed)",
        )

    watch = sub.add_parser(
        "watch",
        help="watch an agent drive",
        description="Watch an agent drive the taxi. 'mixed' is the stage-1 behaviour policy"
        " (three pseudo-optimal planners, switching with probability 0.1 per step)."
        " Headless, the episode is saved (an animated GIF, a summary image and the trajectory"
        " as JSON) into --out, by default runs/watch-<date>-<time>/.",
    )
    watch.add_argument("--agent", choices=("mixed", "random", "planner"), default="mixed")
    watch.add_argument(
        "--mixed-rule", choices=("switch", "redraw"), default=None,
        help="(--agent mixed only) how the mixed agent changes planner (probability 0.1 per"
             " step): switch to one of the other two (default; matches the recorded episodes)"
             " or redraw among all three (the thesis's wording)",
    )  # fmt: skip
    watch.add_argument(
        "--rewards",
        type=parse_rewards,
        default=None,
        metavar="TYPE=V,...",
        help="(--agent planner only) the planner's reward beliefs, e.g. passenger=6,"
        "road_block=-1,parked_car=-5 (default: the level's rewards)",
    )
    watch.add_argument(
        "--headless",
        action="store_true",
        help="no window (SDL's dummy driver): the episode is saved into --out",
    )
    watch.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="save each episode here (default headless: runs/watch-<date>-<time>; in a"
        " window: nothing is saved unless given)",
    )
    view_options(watch, watch=True)
    watch.set_defaults(run=_watch)

    play = sub.add_parser(
        "play",
        help="drive the taxi yourself (practice; needs a window)",
        description="Drive the taxi with the arrow keys (absolute directions; the opposite of"
        " your heading keeps going straight). Practice: earnings do not count."
        " ESC or closing the window ends the episode. Needs a display: the keys are read from"
        " the game's window.",
    )
    play.add_argument("--headless", action="store_true", help=argparse.SUPPRESS)
    view_options(play, watch=False)
    play.set_defaults(run=_play)

    verify = sub.add_parser(
        "verify-record",
        help="re-simulate legacy .record files with our rules",
        description="Re-simulate every transition of the original game's .record files with"
        " our engine (action recovered from the record, spawn cells read from the"
        " next grid) and report each mismatch. Every file gets its verdict. Exit status:"
        " 2 if any file cannot be read, else 1 if any transition does not match, else 0.",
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
        type=int_in(1, 1000),
        default=3,
        help="steps before a taken object is replaced (default 3)",
    )
    verify.add_argument(
        "--show",
        type=NON_NEGATIVE_INT,
        default=20,
        metavar="N",
        help="print at most N mismatches per episode (default 20)",
    )
    verify.set_defaults(run=_verify)


# --- verify-record -------------------------------------------------------------------------
def _verify(args: argparse.Namespace) -> int:
    """One verdict per file; the exit status is the worst: 2 unreadable, 1 mismatch, 0 ok."""
    from robotaxi.legacy import DEFAULT_REWARDS, RecordError, read_records, verify_record

    rewards = None if args.rewards is None else {**DEFAULT_REWARDS, **args.rewards}
    verdicts = {"match": 0, "mismatch": 0, "unreadable": 0}
    for path in args.files:
        try:
            records = read_records(path)
            results = [verify_record(r, rewards, args.respawn_delay) for r in records]
        except (RecordError, LevelError) as e:
            error(str(e))
            print(f"{path}: cannot be verified (see the error above)")
            verdicts["unreadable"] += 1
            continue
        bad = False
        for i, (record, result) in enumerate(zip(records, results, strict=True)):
            name = f"{path}" + (f" [episode {i + 1}/{len(records)}]" if len(records) > 1 else "")
            how = "inferred" if result.rewards_inferred else "given"
            values = " ".join(f"{t.key} {result.level.rewards[t]:+g}" for t in OBJECT_TYPES)
            head = f"{name}: {record.n_steps} steps, rewards {values} ({how})"
            if result.ok:
                print(f"{head}: all transitions match")
                continue
            bad = True
            print(f"{head}: {len(result.mismatches)} mismatch(es)")
            for m in result.mismatches[: args.show]:
                print(f"  {m}")
            if len(result.mismatches) > args.show:
                print(f"  ... and {len(result.mismatches) - args.show} more (--show N)")
        verdicts["mismatch" if bad else "match"] += 1
    if len(args.files) > 1:
        print(
            f"{len(args.files)} files: {verdicts['match']} match, {verdicts['mismatch']} with"
            f" mismatches, {verdicts['unreadable']} could not be read"
        )
    if verdicts["unreadable"]:
        return EXIT_ERROR
    return EXIT_VERDICT if verdicts["mismatch"] else EXIT_OK


# --- watch and play ------------------------------------------------------------------------
def _make_agent(args: argparse.Namespace, level):
    from robotaxi.agents import MixedAgent, PlannerAgent, RandomAgent

    if args.agent == "mixed":
        return MixedAgent(level, rule=args.mixed_rule or "switch")
    if args.agent == "random":
        return RandomAgent()
    return PlannerAgent(level, {**level.rewards, **(args.rewards or {})})


def _check_agent_options(args: argparse.Namespace) -> None:
    """Options that only one agent reads are refused for the others (never silently unused)."""
    if args.rewards is not None and args.agent != "planner":
        raise CommandError(
            "--rewards",
            f"only the planner agent takes reward beliefs (--agent planner), not {args.agent}",
        )
    if args.mixed_rule is not None and args.agent != "mixed":
        raise CommandError(
            "--mixed-rule", f"only the mixed agent has a switching rule, not {args.agent}"
        )


def _watch(args: argparse.Namespace) -> int:
    _check_agent_options(args)
    return _run(args, human=False)


def _play(args: argparse.Namespace) -> int:
    if args.headless:
        raise CommandError(
            "--headless",
            "play reads the arrow keys from its window, so it cannot run headless; to see an"
            " agent drive without a window: empathic robotaxi watch --headless",
        )
    return _run(args, human=True)


def _screenshot_folders(args: argparse.Namespace) -> list[Path]:
    """Check ``--screenshots DIR`` before the episode starts; returns a folder per episode.

    DIR must be new or empty: runs are never mixed. With ``--force`` the step_NNNN.png files
    an earlier run left there are removed (nothing else is touched)."""
    root: Path = args.screenshots
    inputs = [level_file(args.level)]
    if root.is_symlink() or (root.exists() and not root.is_dir()):
        raise CommandError(root, "the screenshot folder exists and is not a folder")
    folders = [root]
    if args.episodes > 1:
        folders = [root / f"episode_{k:03d}" for k in range(1, args.episodes + 1)]
    for folder in folders:
        check_output_dir(folder, [], inputs=inputs, force=args.force, what="screenshot folder")
    if root.exists() and any(root.iterdir()):
        if not args.force:
            raise CommandError(
                root,
                "the screenshot folder is not empty; choose a new one, or use --force to"
                " replace the screenshots in it",
            )
        old = [p for f in folders if f.is_dir() for p in f.iterdir()
               if SCREENSHOT_NAME.fullmatch(p.name)]  # fmt: skip
        for p in old:  # refuse links and devices before anything is removed
            check_output(p, force=True, what="screenshot")
        for p in old:
            p.unlink()
    return folders


def _out_files(k: int) -> dict[str, str]:
    stem = f"episode_{k:03d}"
    return {"gif": f"{stem}.gif", "png": f"{stem}.png", "json": f"{stem}.json"}


def _out_folder(args: argparse.Namespace) -> Path | None:
    """Where watch saves its episodes (checked before the first episode starts), or None."""
    if args.out is None and not args.headless:
        return None
    out = args.out
    if out is None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = Path("runs") / f"watch-{stamp}"
        n = 2
        while out.exists():  # two runs in the same second
            out, n = Path("runs") / f"watch-{stamp}-{n}", n + 1
    names = [name for k in range(1, args.episodes + 1) for name in _out_files(k).values()]
    return check_output_dir(out, names, inputs=[level_file(args.level)], force=args.force)


@dataclass
class _Recorder:
    """Keeps small copies of an episode's frames (for the animation and the summary) and, for
    the mixed agent, which planner drove each step."""

    agent: object
    width: int = GIF_WIDTH
    frames: list = field(default_factory=list)  # PIL images, palette mode (1 byte a pixel)
    modes: list[int] = field(default_factory=list)

    def on_frame(self, surface, state) -> None:
        import pygame
        from PIL import Image

        w, h = surface.get_size()
        if w > self.width:  # scaled in pygame (fast), before the copy leaves the surface
            surface = pygame.transform.smoothscale(surface, (self.width, round(h * self.width / w)))
        img = Image.frombytes("RGB", surface.get_size(), pygame.image.tobytes(surface, "RGB"))
        self.frames.append(img.quantize(colors=128, method=Image.Quantize.FASTOCTREE))

    def on_step(self, result, wall_time: float) -> None:
        mode = getattr(self.agent, "mode", None)
        if isinstance(mode, int):
            self.modes.append(mode)


def _gif(frames) -> bytes:
    buffer = io.BytesIO()
    durations = [GIF_STEP_MS] * len(frames)
    durations[-1] = 2000  # hold the last frame before the animation starts again
    frames[0].save(
        buffer, format="GIF", save_all=True, append_images=frames[1:], duration=durations, loop=0
    )
    return buffer.getvalue()


def _summary_png(episode, recorder: _Recorder, title: str) -> bytes:
    """A few frames of the episode above its earnings over time, pickups marked."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from robotaxi.view import EFFECT_TEXT, format_dollars

    n = len(recorder.frames)
    picks = sorted({0, n // 3, (2 * n) // 3, n - 1})
    fig = Figure(figsize=(3 * len(picks), 5.6), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, len(picks), height_ratios=(1.5, 1))
    earnings = np.concatenate([[0.0], np.cumsum(episode.rewards)])
    for i, t in enumerate(picks):
        ax = fig.add_subplot(grid[0, i])
        ax.imshow(recorder.frames[t].convert("RGB"))
        ax.set_title(f"step {t}: {format_dollars(earnings[t], plus=True)}", fontsize=10)
        ax.axis("off")
    ax = fig.add_subplot(grid[1, :])
    steps = np.arange(len(earnings))
    ax.step(steps, earnings, where="post", color="black", lw=1.2, label="earnings")
    ax.axhline(0, color="grey", lw=0.8)
    for t in OBJECT_TYPES:
        when = [k + 1 for k, s in enumerate(episode.steps) if s.picked == t]
        colour = tuple(c / 255 for c in EFFECT_TEXT[t])
        ax.scatter(when, earnings[when], s=18, color=colour, edgecolor="black", lw=0.3,
                   label=f"{t.key} ({episode.level.rewards[t]:+g})", zorder=3)  # fmt: skip
    if recorder.modes:
        # The mixed agent's favoured object per step, as a band along the bottom.
        lo, hi = ax.get_ylim()
        band = lo - 0.06 * (hi - lo)
        for k, mode in enumerate(recorder.modes):
            colour = tuple(c / 255 for c in EFFECT_TEXT[OBJECT_TYPES[mode]])
            ax.fill_between([k, k + 1], band, lo, color=colour, lw=0)
        ax.set_ylim(band, hi)
    ax.set_xlim(0, max(1, len(episode)))
    band_note = " (band: the planner driving, in the colour of the object it favours)"
    ax.set_xlabel("step" + (band_note if recorder.modes else ""))
    ax.set_ylabel("earnings ($)")
    ax.legend(fontsize=8, loc="upper left", ncols=4)
    fig.suptitle(title, fontsize=11)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return buffer.getvalue()


def _save_episode(out: Path, k: int, episode, recorder: _Recorder, title: str) -> list[str]:
    names = _out_files(k)
    data = episode.to_dict()
    if recorder.modes:
        data["info"]["agent_modes"] = [OBJECT_TYPES[m].key for m in recorder.modes]
    write_text(out / names["json"], json.dumps(data, indent=1) + "\n")
    if recorder.frames:
        write_bytes(out / names["gif"], _gif(recorder.frames))
        write_bytes(out / names["png"], _summary_png(episode, recorder, title))
    return [f"{names['gif']} (the episode)", f"{names['png']} (summary)",
            f"{names['json']} (trajectory)"]  # fmt: skip


def _run(args: argparse.Namespace, human: bool) -> int:
    from tqdm import tqdm

    from robotaxi.agents import HumanAgent
    from robotaxi.env import RobotaxiEnv
    from robotaxi.game import DisplayError, ViewConfig, run_episode
    from robotaxi.view import format_dollars

    # Every input and output is checked before the first episode starts.
    level = load_level(args.level)
    shots = _screenshot_folders(args) if args.screenshots is not None else None
    out = None if human else _out_folder(args)
    period = args.step_period
    if period is None:
        period = 0.0 if args.headless else STUDY_STEP_PERIOD
    env = RobotaxiEnv(level)
    agent = HumanAgent() if human else _make_agent(args, level)
    if human:
        print("practice episode: drive with the arrow keys; earnings do not count")
    total = min(level.step_limit, args.max_steps or level.step_limit)
    who = "you" if human else f"{args.agent} agent"
    saved: list[str] = []
    for k in range(1, args.episodes + 1):
        seed = args.seed + k - 1
        config = ViewConfig(
            step_period=period,
            headless=args.headless,
            screenshots=None if shots is None else shots[k - 1],
            skin=args.skin,
            scale=args.scale,
        )
        recorder = _Recorder(agent)
        # a progress bar where there is no window to look at
        bar = tqdm(total=total, desc=f"episode {k}", unit="step", leave=False,
                   disable=not args.headless)  # fmt: skip

        def on_step(result, wall_time: float, bar=bar, recorder=recorder) -> None:
            recorder.on_step(result, wall_time)
            bar.update()

        try:
            episode = run_episode(
                env, agent, config, seed=seed, human=agent if human else None,
                max_steps=args.max_steps, on_step=on_step,
                on_frame=recorder.on_frame if out is not None else None,
            )  # fmt: skip
        except DisplayError as e:
            raise CommandError("display", str(e)) from None
        finally:
            bar.close()
        picks = ", ".join(f"{n} {t.key}" for t, n in episode.pickups().items())
        line = (
            f"episode {k} (seed {seed}, {who}): {len(episode)} steps,"
            f" earnings {format_dollars(episode.score)} ({picks})"
        )
        print(line)
        if shots is not None:
            print(f"  screenshots in {shots[k - 1]}")
        if out is not None:
            title = f"{who} on {level.name}, " + line.split(": ", 1)[1]
            saved += _save_episode(out, k, episode, recorder, title)
    if out is not None:
        print(f"saved in {out}: " + ", ".join(saved))
    return EXIT_OK
