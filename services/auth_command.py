"""``tfd auth``: credentials for a run across hosts. ``tfd auth init DIR --host NAME`` writes a
CA and the router's TLS certificate, one random password per role, the router's password file
and access control, and one Zenoh file per role; every service then logs in with its role's file
when given ``--set network.auth_dir=DIR`` (see docs/operations.md, "Security").
"""

from __future__ import annotations

import argparse
import sys

from common.cliargs import ParagraphFormatter

INIT_HELP = """\
Write the folder DIR that `--set network.auth_dir=DIR` names: ca.key and ca.crt (a CA made for
this run), router.key and router.crt (the router's TLS certificate, for every --host, localhost
and 127.0.0.1), users.txt (the router's user:password dictionary, one random password per role),
router.json5 (`tfd router`: TLS on tls/0.0.0.0:PORT, the dictionary, access control by role,
default deny) and replay.json5, learner.json5, actor.json5, viewer.json5, observer.json5 (each
role's Zenoh file: the CA, its user and password, connect to tls/FIRST_HOST:PORT).

Keys and every file holding a password are mode 0600, the folder 0700. Keep ca.key off the
other hosts; nothing running needs it.

Then give `--set network.auth_dir=DIR` to every tfd command on every host: on the router's host
`tfd up --connect tls/0.0.0.0:PORT --set network.auth_dir=DIR`; copy DIR to each actor host (or
only ca.crt, actor.json5 and observer.json5, for `tfd status`) and run `tfd up --role actors
--connect tls/FIRST_HOST:PORT --set network.auth_dir=DIR`. Each service logs in as its role
(replay, learner, actor, viewer; tfd status and other tools as observer) and may do only what
its role allows.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="auth_command", metavar="ACTION", required=True)
    init = actions.add_parser(
        "init",
        help="write the CA, the router's certificate, passwords and each role's Zenoh file",
        description=INIT_HELP,
        formatter_class=ParagraphFormatter,
    )
    init.add_argument("dir", metavar="DIR", help="the folder to write (made if missing)")
    init.add_argument(
        "--host",
        action="append",
        required=True,
        metavar="NAME",
        help="a DNS name or IP address the router is reached at (repeatable; the first is "
        "where the role files connect)",
    )
    init.add_argument("--port", type=int, default=7447, help="the router's port (default 7447)")
    init.add_argument(
        "--force", action="store_true", help="replace the credentials DIR already holds"
    )
    init.add_argument(
        "--mounted-at", metavar="PATH",
        help="where the router will read the folder, if not at DIR (e.g. /etc/tfd/auth, a "
        "Kubernetes Secret's mount): router.json5 names its files there",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from common import auth

    try:
        written = auth.init(
            args.dir, args.host, port=args.port, force=args.force, mounted_at=args.mounted_at
        )
    except (ValueError, FileExistsError) as exc:
        print(f"tfd auth init: {exc}", file=sys.stderr)
        return 1
    folder = written[0].parent
    print(f"tfd auth init: wrote {folder}")
    for path in written:
        print(f"  {path.name:14} {oct(path.stat().st_mode & 0o777)[2:]}")
    print(f"use it with --set network.auth_dir={folder} on every host (docs/operations.md)")
    return 0
