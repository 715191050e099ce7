"""``mocapstream keys generate DIR``: a CURVE key pair for a publisher or a subscriber."""

from __future__ import annotations

import argparse
import sys
from typing import Any

HELP = "Make CURVE key pairs for ZeroMQ publishers and subscribers (keys generate DIR)."

LIVE = False


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from .contract import EXIT_USAGE, ArgumentParser, one_line

    class ActionParser(ArgumentParser):
        """Errors of ``keys generate`` are the ``keys`` command's one line, as the contract
        says (``mocapstream keys: ...``)."""

        def error(self, message: str) -> Any:  # type: ignore[override]
            sys.stderr.write(f"{parser.prog}: {one_line(message)}; see '{self.prog} --help'\n")
            raise SystemExit(EXIT_USAGE)

    actions = parser.add_subparsers(dest="action", metavar="ACTION", parser_class=ActionParser)
    gen = actions.add_parser(
        "generate",
        help="write NAME.key (public: hand it out) and NAME.key_secret (secret, mode 0600: "
        "it never leaves this machine) into DIR",
        description="Write a CURVE key pair in ZeroMQ's certificate format: NAME.key, the "
        "public key (give it to the other side), and NAME.key_secret, the secret (mode 0600; "
        "keep it on this machine).",
    )
    gen.add_argument("dir", metavar="DIR", help="directory to write to (made, mode 0700, if "
                     "missing)")
    gen.add_argument("--name", metavar="NAME", default=None,
                     help="file name of the pair (default: this machine's host name)")
    gen.add_argument("--overwrite", action="store_true",
                     help="replace an existing pair of that name")
    gen.add_argument("--json", action="store_true", help="print the paths as JSON")


def run(args: argparse.Namespace) -> int:
    from .contract import UsageError

    if getattr(args, "action", None) != "generate":
        raise UsageError("say what to do: mocapstream keys generate DIR",
                         "see 'mocapstream keys --help'")
    import socket

    from mocapstream.zmq.keys import generate_keys, load_public

    if args.name is not None and not args.name.strip():
        raise UsageError("--name: an empty key name", "give a plain file name, or leave "
                         "--name out for this machine's host name")
    name = args.name or socket.gethostname().split(".")[0] or "mocapstream"
    try:
        public, secret = generate_keys(args.dir, name, overwrite=args.overwrite)
    except NotADirectoryError:  # a file where the directory goes: the command line's mistake
        raise UsageError(f"{args.dir}: not a directory", "give a directory for the key pair"
                         ) from None
    except ValueError as exc:  # a name that is not a plain file name
        raise UsageError(f"--name: {exc}") from None
    key = load_public(public).decode()
    if args.json:
        from .report import json_line

        body = {"name": name, "public": str(public), "secret": str(secret), "public_key": key}
        sys.stdout.write(json_line("keys", "summary", body))
    else:
        print(f"public key (give it to the other side): {public}\n"
              f"secret key (keep it on this machine, mode 0600): {secret}\n"
              f"public key: {key}")
    return 0
