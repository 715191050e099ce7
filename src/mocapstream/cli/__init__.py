"""The ``mocapstream`` command. Each subcommand lives in its own module of this package.

A module ``mocapstream.cli.<name>`` defines ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``. ``--help`` imports every command module, so keep their module-level imports
light and import heavy machinery inside ``run``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# command name -> module name, in the order ``--help`` lists them
COMMANDS: dict[str, str] = {
    "demo": "demo",
    "info": "info",
    "listen": "listen",
    "replay": "replay",
    "publish": "publish",
    "subscribe": "subscribe",
    "record": "record",
    "convert": "convert",
}


def _available() -> dict[str, object]:
    found = {}
    for command, module in COMMANDS.items():
        try:
            found[command] = importlib.import_module(f"{__name__}.{module}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{module}":
                raise
    return found


def build_parser() -> argparse.ArgumentParser:
    from mocapstream import __version__

    parser = argparse.ArgumentParser(
        prog="mocapstream",
        description="Receive, record and replay Noitom Perception Neuron motion-capture streams.",
    )
    parser.add_argument("--version", action="version", version=f"mocapstream {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command, module in _available().items():
        # argparse %-formats help strings: a literal "%" in a HELP line must be doubled.
        p = sub.add_parser(command, help=module.HELP.replace("%", "%%"), description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
