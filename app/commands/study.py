"""``empathic payout`` (a participant's statement) and ``empathic export`` (stores -> dataset)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from app.errors import CommandError
from app.study.store import STORE_NOTE


def register(commands: argparse._SubParsersAction) -> None:
    pay = commands.add_parser(
        "payout", help="print a participant's payout statement from a session store",
        description="Print the payout ledger of one participant line by line - the starting"
                    " chips, then per paid episode the vehicle lease and the earnings (reward"
                    " events grouped by amount), each with the balance after it - and the"
                    " total to pay out. The ledger is append-only: an episode is paid once,"
                    " even when its session was resumed.",
        epilog=STORE_NOTE,
    )  # fmt: skip
    pay.add_argument("participant", metavar="ID", help="the participant's pseudonymous id")
    pay.add_argument("--store", type=Path, required=True, metavar="PATH", help="the store")
    pay.add_argument("--json", action="store_true", help="print the statement as one object")
    pay.set_defaults(run=_payout)

    exp = commands.add_parser(
        "export", help="write session stores as a stage-1 dataset (for train)",
        description="Write the stage-1 dataset layout of docs/dataset.md from one or several"
                    " session stores (several collection stations make one dataset), so"
                    " collected data trains with `empathic train` unchanged. Every finished,"
                    " paid episode of a collection session is exported, its participant's"
                    " episodes numbered episode_1, episode_2, ... in recording order; practice"
                    " drives, unfinished episodes and online sessions are not (each one left"
                    " out is listed). A participant id found in several stores is one person"
                    " only when its consent and metadata are identical; otherwise it is an"
                    " error.",
        epilog="OUT must be absent or an empty folder (--force writes into a non-empty one);"
               " it may not be a store, hold one, lie inside a store's video folder or"
               " inside another dataset. " + STORE_NOTE,
    )  # fmt: skip
    exp.add_argument("paths", nargs="+", type=Path, metavar="STORE... OUT", help="stores, then OUT")
    exp.add_argument("--force", action="store_true", help="write into a non-empty OUT")
    exp.add_argument("--annotations", nargs="+", type=Path, default=[], metavar="DIR",
                     help="annotation folders of store episodes ('annotate open STORE"
                          " --episode-id N --out DIR'): each one's annotations.csv is"
                          " exported with its episode")  # fmt: skip
    exp.set_defaults(run=_export)


def _payout(args: argparse.Namespace) -> int:
    from app.study.payout import statement, total
    from app.study.store import Store, check_pid

    pid = check_pid(args.participant, args.store)
    with Store.open(args.store, readonly=True) as store:  # never written: not even a WAL
        if store.participant(pid) is None:
            known = ", ".join(p["pid"] for p in store.participants()[:10]) or "none"
            raise CommandError(args.store, f"no participant {pid!r} (known: {known})")
        entries = store.ledger(pid)
    if args.json:
        balance, rows = 0, []
        for e in entries:
            balance += round(e["amount"] * 100)
            rows.append({**e, "balance": balance / 100})
        print(json.dumps({"participant": pid, "entries": rows, "total": total(entries)}, indent=1))
        return 0
    print(f"payout statement of {pid} ({len(entries)} entries)")
    for line in statement(entries):
        print(line)
    return 0


def _export(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from app.outputs import check_output_dir
    from app.study.export import export_dataset

    if len(args.paths) < 2:
        raise CommandError("export", "give at least one STORE and then OUT")
    *stores, out = args.paths
    seen: dict[Path, Path] = {}
    for s in stores:
        key = s.resolve()
        if key in seen:
            raise CommandError(s, f"given twice (also as {seen[key]})")
        seen[key] = s
        if not s.exists():
            raise CommandError(s, "no such store")
    videos = [s.with_name(s.name + ".videos") for s in stores]
    check_output_dir(out, inputs=[*stores, *videos, *args.annotations], force=args.force)
    out_abs = out.resolve()
    for s in stores:
        if s.resolve().is_relative_to(out_abs):
            raise CommandError(out, f"holds the store {s}; choose another folder")
    bar = tqdm(desc="exporting", unit="episode", disable=None)

    def progress(done: int, n: int) -> None:
        bar.total = n
        bar.update(done - bar.n)

    try:
        report = export_dataset(
            stores, out, force=args.force, progress=progress, annotations=args.annotations
        )
    finally:
        bar.close()
    people = ", ".join(f"{p} ({n})" for p, n in report.participants.items())
    print(
        f"wrote {out}: {len(report.participants)} participants, {report.episodes} episodes"
        f" - {people}"
    )
    if report.left_out:
        print(f"left out ({len(report.left_out)}):")
        for line in report.left_out:
            print(f"  {line}")
    return 0
