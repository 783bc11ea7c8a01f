"""``empathic keys init DIR`` and ``empathic keys issue DIR NODE``: the certificates of a
study's sessions across machines (mutual TLS, access by role; ``app.live.security``)."""

from __future__ import annotations

import argparse
from pathlib import Path

RECIPE = (
    "Recipe: on the experimenter's machine run `empathic keys init DIR` once per study (a new"
    " certificate authority: DIR/ca.key and DIR/ca.pem), then `empathic keys issue DIR NODE`"
    " once per node role (DIR/NODE.key and DIR/NODE.pem, common name NODE). Copy DIR/ca.pem"
    " and the role's pair to the machine that runs that node, into a folder of its own"
    " (mode 0700), and start the node with `--tls FOLDER`; its endpoints become tls/HOST:PORT."
    " The CA key (ca.key) never leaves the experimenter's machine: whoever holds it can"
    " issue certificates for any role. The hub (the router every node connects to) admits"
    " only certificates of this CA and lets each role send and receive only its own topics:"
    " only the game publishes game/* and screen/*, only the reaction node camera/*, only the"
    " agent agent/*, and the agent never receives screen/* (the rewards and the score)."
    " Private keys are written 0600 and DIR is 0700, whatever the umask; nothing is replaced"
    " without --force."
)


def register(commands: argparse._SubParsersAction) -> None:
    from app.argtypes import int_in
    from app.live.security import DEFAULT_DAYS, DEFAULT_HOSTS, MAX_DAYS, ROLES

    keys = commands.add_parser(
        "keys",
        help="certificates for sessions across machines (mutual TLS, access by role)",
        description="Make a study's certificate authority and one certificate per node role,"
        " for sessions whose nodes run on several machines. " + RECIPE,
    )
    ksub = keys.add_subparsers(dest="keys_command", metavar="COMMAND", required=True)
    init = ksub.add_parser(
        "init",
        help="make a new certificate authority in DIR (once per study)",
        description="Make a new certificate authority in DIR (created 0700 if missing):"
        " ca.key, its private key (0600, never copied elsewhere), and ca.pem, its"
        " certificate (copied to every machine). " + RECIPE,
    )
    init.add_argument("dir", type=Path, metavar="DIR", help="the keys folder")
    init.add_argument(
        "--force",
        action="store_true",
        help="replace an existing CA (every certificate it issued stops working)",
    )
    init.set_defaults(run=_init)

    issue = ksub.add_parser(
        "issue",
        help="issue the certificate of one node role, signed by DIR's CA",
        description="Write NODE.key (0600) and NODE.pem into DIR: a new private key and its"
        " certificate signed by DIR's CA, with common name NODE (the role the hub's access"
        " control knows it by) and usable as TLS client and server. " + RECIPE,
    )
    issue.add_argument("dir", type=Path, metavar="DIR", help="the keys folder (with ca.key)")
    issue.add_argument("role", metavar="NODE", help=f"the node role: {', '.join(ROLES)}")
    issue.add_argument(
        "--host",
        action="append",
        default=None,
        metavar="H",
        help="a DNS name or IP address the node is reached at when it listens (the hub's"
        " machine, as the other nodes --connect to it); repeatable; default"
        f" {' and '.join(DEFAULT_HOSTS)}",
    )
    issue.add_argument(
        "--days",
        type=int_in(1, MAX_DAYS),
        default=DEFAULT_DAYS,
        metavar="N",
        help=f"valid for N days, 1 to {MAX_DAYS} and not beyond the CA (default {DEFAULT_DAYS})",
    )
    issue.add_argument("--force", action="store_true", help="replace the role's existing pair")
    issue.set_defaults(run=_issue)


def _init(args: argparse.Namespace) -> int:
    from app.live.security import init_keys

    key, cert = init_keys(args.dir, force=args.force)
    print(f"wrote {key} (the CA's private key: keep it on this machine) and {cert}")
    print(f"next: empathic keys issue {args.dir} NODE, for each node role")
    return 0


def _issue(args: argparse.Namespace) -> int:
    from app.live.security import DEFAULT_HOSTS, issue_keys

    hosts = tuple(args.host) if args.host else DEFAULT_HOSTS
    key, cert = issue_keys(args.dir, args.role, hosts=hosts, days=args.days, force=args.force)
    print(f"wrote {key} and {cert} (common name {args.role}; hosts {', '.join(hosts)})")
    print(f"copy {Path(args.dir) / 'ca.pem'}, {cert} and {key} to the {args.role} node's machine")
    return 0
