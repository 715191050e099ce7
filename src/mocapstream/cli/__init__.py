"""The ``mocapstream`` command. Each subcommand lives in its own module of this package.

A module ``mocapstream.cli.<name>`` defines ``HELP`` (one line), ``add_arguments(parser)``,
``run(args) -> int`` and ``LIVE`` (True for a command that runs until stopped: Ctrl-C or SIGTERM
ends it with success; False for finite work: Ctrl-C is status 130). ``--help`` imports every
command module, so keep their module-level imports light and import heavy machinery inside
``run``.

Errors follow ``mocapstream.cli.contract``: a command raises (``UsageError``, ``Failure``, a
library error, an ``OSError``), and ``main`` alone turns it into one line on stderr and the
exit status of ``contract.EXIT_STATUSES``.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import warnings
from collections.abc import Sequence
from typing import Any

# command name -> module name, in the order ``--help`` lists them
COMMANDS: dict[str, str] = {
    "demo": "demo",
    "info": "info",
    "listen": "listen",
    "replay": "replay",
    "publish": "publish",
    "subscribe": "subscribe",
    "keys": "keys",
    "record": "record",
    "convert": "convert",
    "synth": "synth",
    "foxglove": "foxglove",
    "plot": "plot",
    "lsl": "lsl",
    "control": "control",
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

    from .contract import ArgumentParser

    parser = ArgumentParser(
        prog="mocapstream",
        description="Receive, record and replay Noitom Perception Neuron motion-capture streams.",
    )
    parser.add_argument("--version", action="version", version=f"mocapstream {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command, module in _available().items():
        # argparse %-formats help strings: a literal "%" in a HELP line must be doubled.
        p = sub.add_parser(command, help=module.HELP.replace("%", "%%"), description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run, _command=command, _live=getattr(module, "LIVE", False))
    return parser


#: Log lines queued for stderr before more are dropped (a burst of warnings fits).
LOG_QUEUE = 256


def _log_off_the_loop() -> Any:
    """The library's warnings go to stderr from a writer thread (Python's default would write
    them on the receiving loop, which a stderr pipe nobody reads would stall)."""
    from mocapstream.live.line_writer import LineLogHandler, LineWriter

    writer = LineWriter(sys.stderr, max_pending=LOG_QUEUE)
    handler = LineLogHandler(writer, logging.WARNING)
    handler.setFormatter(logging.Formatter("%(message)s"))
    logger = logging.getLogger("mocapstream")
    logger.addHandler(handler)
    handler.propagated = logger.propagate  # type: ignore[attr-defined]
    logger.propagate = False  # a host's root handlers would print each line a second time
    return handler


def main(argv: Sequence[str] | None = None) -> int:
    from .contract import EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, describe

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) or a usage error (2, its line written)
        return int(exc.code or 0) if not isinstance(exc.code, str) else EXIT_USAGE
    if getattr(args, "_run", None) is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    handler = _log_off_the_loop()
    shown = warnings.showwarning

    def one_line_warning(message: Any, category: Any, *_: Any, **__: Any) -> None:
        # a library warning (a file not closed, a cut row) as one line, not Python's two
        handler.writer.write(f"mocapstream {args._command}: warning: {message}\n")

    warnings.showwarning = one_line_warning
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return EXIT_OK if args._live else EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_OK
    except Exception as exc:
        known = describe(exc)
        if known is None:
            raise  # a bug: its traceback helps more than any sentence
        status, message = known
        handler.writer.close(timeout=2.0)  # the library's warnings first, then the error
        _error_line(f"mocapstream {args._command}: {message}")
        return status
    finally:
        warnings.showwarning = shown
        logger = logging.getLogger("mocapstream")
        logger.removeHandler(handler)
        logger.propagate = handler.propagated
        handler.writer.close(timeout=2.0)  # what is still queued, if stderr takes it


def _error_line(text: str) -> None:
    from mocapstream.live.line_writer import write_bounded

    write_bounded(sys.stderr, text + "\n", timeout=2.0)
