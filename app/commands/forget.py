"""``empathic forget``: delete everything of one participant from a session store
(docs/forget.md)."""

from __future__ import annotations

import argparse
import os
import stat
from pathlib import Path

from app.errors import EXIT_VERDICT, CommandError
from app.study.store import STORE_NOTE

NOT_RECORDED = (
    "exports (`empathic export`: DATASET/<id>/), replays (`empathic replay --out`), datasets"
    " and models trained on them, copies and backups of the store: the store records none of"
    " them (docs/forget.md)"
)


def register(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "forget", help="delete everything of one participant from a session store",
        description="Delete a participant who withdrew: every row of theirs in the store -"
                    " the participant, consent, sessions, episodes, steps, events, frames,"
                    " clock offsets, messages, survey answers, video references and ledger"
                    " entries - in one transaction, their raw videos beside the store, and then"
                    " the freed pages (VACUUM, an emptied WAL), so their bytes are gone from"
                    " the store's files. Without --yes it only prints what it would delete and"
                    " exits 1. Either way it lists the copies made elsewhere that the store"
                    " knows of (run folders, LSL recordings): delete those yourself.",
        epilog="Not reached: " + NOT_RECORDED + ". Print `empathic payout ID --store DB` first"
               " if the payment must stay on record. " + STORE_NOTE,
    )  # fmt: skip
    p.add_argument("participant", metavar="ID", help="the participant's pseudonymous id")
    p.add_argument("--store", type=Path, required=True, metavar="PATH", help="the store")
    p.add_argument("--yes", action="store_true", help="delete (without it: only show what)")
    p.add_argument("--dry-run", action="store_true", help="only show what would be deleted")
    p.set_defaults(run=_forget)


def check_writable(path: Path) -> None:
    """CommandError unless the store and its folder may be written (a file or folder without
    its owner's write bit is read-only here, even for root: someone protected it)."""
    for p, what in ((path, "the store"), (path.parent, "the store's folder")):
        mode = p.stat().st_mode
        if not mode & stat.S_IWUSR or not os.access(p, os.W_OK):
            raise CommandError(
                path,
                f"{what} is read-only (mode {stat.S_IMODE(mode):04o}): nothing was deleted;"
                " make it writable to forget a participant",
            )


def _forget(args: argparse.Namespace) -> int:
    from app.study.store import Store, check_pid

    pid = check_pid(args.participant, args.store)
    delete = args.yes and not args.dry_run
    with Store.open(args.store, readonly=True) as store:  # checked whole, nothing written
        plan = store.forget_plan(pid)
        if plan.empty:
            known = ", ".join(p["pid"] for p in store.participants()[:10]) or "none"
            raise CommandError(args.store, f"no participant {pid!r} (known: {known})")
    if delete:
        check_writable(args.store)
        with Store.open(args.store, create=False) as store:
            plan = store.forget(pid)
    verb = "deleted" if delete else "would delete"
    print(f"{verb} participant {pid} from {args.store}: {plan.total} rows, {len(plan.files)} files")
    width = max(len(t) for t in plan.rows)
    for table, n in plan.rows.items():
        print(f"  {table:<{width}}  {n:>9}")
    for f in plan.files:
        print(f"  file {f}")
    for f in plan.missing:
        print(f"  (referred to, already gone: {f})")
    for f in plan.outside:
        print(f"  not deleted, outside {store.videos_folder(pid)}: {f} - delete it yourself")
    if plan.copies:
        print("copies made from this participant that the store knows of - delete them yourself:")
        for c in plan.copies:
            print(f"  {c}")
    print(f"not recorded by the store, delete them yourself: {NOT_RECORDED}")
    if not delete:
        print("nothing was deleted: run again with --yes to delete")
        return EXIT_VERDICT
    print(f"{args.store} was vacuumed and its WAL emptied: the deleted rows' bytes are gone")
    return 0
