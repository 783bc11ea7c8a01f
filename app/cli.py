"""The ``empathic`` command line."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from app import cmd_model, cmd_reaction, cmd_robotaxi


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="empathic",
        description=(
            "Learn a task from people's implicit feedback: the facial reactions they make while"
            " watching an agent (the EMPATHIC framework)."
        ),
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    cmd_robotaxi.register(commands)
    cmd_reaction.register(commands)
    cmd_model.register(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # keep our output readable
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. piped into `head`: stop quietly, also at exit's flush
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
