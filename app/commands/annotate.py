"""``empathic annotate open|agreement|report``: gesture annotation (docs/annotate.md)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from app.argtypes import POSITIVE_INT
from app.errors import CommandError


def register(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "annotate", help="mark gestures and sentiment frame by frame (the auxiliary task)",
        description="Annotate a collected episode without seeing the game: toggle the onset"
                    " and offset of 7 gestures and the sentiment, write annotations.csv, and"
                    " measure agreement between annotators. See docs/annotate.md.",
    )  # fmt: skip
    sub = p.add_subparsers(dest="annotate_command", metavar="COMMAND", required=True)
    o = sub.add_parser("open", help="open an episode in the annotation window")
    _episode_args(o)
    o.add_argument("--script", type=Path, default=None, metavar="FILE", help="a key script")
    o.add_argument("--headless", action="store_true", help="no window (with --script)")
    o.add_argument("--fresh", action="store_true", help="ignore this annotator's autosave")
    o.add_argument("--screenshot", type=Path, default=None, metavar="PNG")
    o.add_argument("--csv", type=Path, default=None, metavar="FILE",
                   help="write annotations.csv here (default: the episode's own)")  # fmt: skip
    o.add_argument("--force", action="store_true", help="replace an existing annotations.csv")
    o.set_defaults(run=_open)
    a = sub.add_parser("agreement", help="Cohen's kappa per gesture between two annotators")
    _episode_args(a, annotator=False)
    a.add_argument("--annotators", nargs=2, required=True, metavar="NAME")
    a.add_argument("--json", action="store_true")
    a.set_defaults(run=_agreement)
    r = sub.add_parser("report", help="gesture proportions and reward events around onsets")
    r.add_argument("dataset", type=Path, metavar="DATASET")
    r.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="write DIR/proportions.png and DIR/onsets.png")  # fmt: skip
    r.add_argument("--force", action="store_true")
    r.add_argument("--json", action="store_true")
    r.set_defaults(run=_report)


def _episode_args(p: argparse.ArgumentParser, annotator: bool = True) -> None:
    p.add_argument("source", type=Path, metavar="EPISODE|STORE.db",
                   help="a dataset episode folder, or a study store with --episode-id")  # fmt: skip
    p.add_argument("--episode-id", type=POSITIVE_INT, default=None, metavar="N")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="a store episode: where its annotation files go")  # fmt: skip
    if annotator:
        p.add_argument("--annotator", required=True, metavar="NAME")


def _episode(args, create: bool = True):
    from app.study.annotate import open_dataset_episode, open_store_episode

    if args.episode_id is None:
        return open_dataset_episode(args.source)
    if args.out is None:
        raise CommandError("--out", "a store episode needs --out DIR for its annotation files")
    if not args.source.is_file():
        raise CommandError(args.source, "no such store")
    return open_store_episode(args.source, args.episode_id, args.out, create=create)


def _open(args) -> int:
    from app.outputs import check_output
    from app.study.annotate import Session
    from app.study.annotation import check_annotator, parse_script

    annotator = check_annotator(args.annotator)
    if args.headless and args.script is None:
        raise CommandError("--headless", "needs --script FILE (the keys to press)")
    script = None
    if args.script is not None:
        from app.outputs import read_text_input

        text = read_text_input(args.script, "key script")
        script = (parse_script(text, args.script), text, str(args.script))
    if args.screenshot is not None:
        check_output(args.screenshot, force=args.force, what="screenshot")
    if args.csv is not None:
        # its inputs: the store, or the dataset episode's files (its annotations.csv is the
        # default output, so only --force replaces it)
        inputs = [args.source]
        if args.episode_id is None:
            inputs = [args.source / n for n in ("frames.csv", "timeline.json", "dataset.json")]
        check_output(args.csv, inputs=inputs, force=args.force, what="annotations.csv")
    episode = _episode(args)
    csv = check_output(args.csv or episode.csv_path, force=args.force, what="annotations.csv")
    session = Session(episode, annotator, fresh=args.fresh)
    if session.resumed:
        print(f"resumed {annotator}'s work at frame {session.ann.frame + 1}")
    if args.headless:
        from app.study.annotate_window import run_headless

        run_headless(session, script, args.screenshot)
    else:
        from app.study.annotate_window import run_window

        run_window(session, script)
    session.save()
    session.write_csv(csv)
    print(f"wrote {csv} ({session.ann.n} frames); work in {session.path}")
    return 0


def _agreement(args) -> int:
    from app.study.annotate import episode_agreement
    from app.study.annotation import check_annotator

    a, b = (check_annotator(n) for n in args.annotators)
    kappa = episode_agreement(_episode(args, create=False), a, b)
    if args.json:
        print(json.dumps({"annotators": [a, b], "kappa": kappa}, indent=1))
    else:
        for name, k in kappa.items():
            print(f"{name:14s} kappa {k:+.3f}")
    return 0


def _report(args) -> int:
    from app.outputs import check_output_dir
    from app.study.annotate import dataset_report, report_figures

    outs = None
    if args.out is not None:
        names = ["proportions.png", "onsets.png"]
        check_output_dir(args.out, names, inputs=[args.dataset], force=args.force)
        outs = [args.out / n for n in names]
    data = dataset_report(args.dataset)
    if outs is not None:
        report_figures(data, *outs)
    if args.json:
        print(json.dumps(data, indent=1))
    else:
        print(f"{data['episodes']} annotated episodes, {data['frames']} frames")
        for g, share in data["proportion"].items():
            print(f"{g:14s} {100 * share:5.1f}% of frames, {data['onsets'][g]} onsets")
    return 0
