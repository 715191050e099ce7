"""The command line's contract, in one place: exit statuses, one-line errors, argument types.

Every command raises; ``mocapstream.cli.main`` maps what it raised to one line on stderr,
``mocapstream <command>: <what is wrong>; <what to do>``, and to the exit status of
``EXIT_STATUSES`` (documented in docs/CLI.md). A ``UsageError`` is the command line's fault
(status 2), a ``Failure`` or an error from the world (a file, a socket, a capture's data) is a
runtime failure (status 1). Anything else is a bug and keeps its traceback.

Light on purpose (imported by ``--help``): no numpy, no zmq at import time.
"""

from __future__ import annotations

import argparse
import errno
import re
from typing import Any

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

#: The one exit-status table of every command (docs/CLI.md and the README show it).
EXIT_STATUSES: dict[int, str] = {
    EXIT_OK: "success; a live command stopped by Ctrl-C, SIGTERM, --duration or --frames "
    "is a success",
    EXIT_FAILURE: "runtime failure: data (a damaged or malformed capture), I/O (a missing or "
    "unreadable file, a full disk), network (a busy port, an unknown host, a refused "
    "connection), or a promise not kept (not every frame arrived)",
    EXIT_USAGE: "usage error: an unknown option, a value that does not parse or is impossible "
    "(a port 0 destination, a negative duration, --start past the end), options that conflict, "
    "an output that exists without --overwrite",
    EXIT_INTERRUPTED: "interrupted before finite work was done (Ctrl-C or SIGTERM during "
    "convert or info); nothing half-done is left behind",
}


class CliError(Exception):
    """An error the user can act on: ``what`` is wrong; ``hint`` says what to do."""

    status = EXIT_FAILURE

    def __init__(self, what: str, hint: str | None = None, *, status: int | None = None) -> None:
        super().__init__(what)
        self.what = what
        self.hint = hint
        if status is not None:
            self.status = status

    def __str__(self) -> str:
        return self.what if not self.hint else f"{self.what}; {self.hint}"


class UsageError(CliError):
    """The command line is wrong or asks for something impossible (status 2)."""

    status = EXIT_USAGE


class Failure(CliError):
    """The work could not be done or its promise was not kept (status 1)."""

    status = EXIT_FAILURE


# --- mapping what was raised to (status, one line) ------------------------------------------

_ERRNO_HINTS: dict[int, str] = {
    errno.EADDRINUSE: "another program holds that port; stop it or choose another port",
    errno.EADDRNOTAVAIL: "that address is not one of this machine's; use one of its own "
    "addresses or 0.0.0.0",
    errno.ECONNREFUSED: "nothing accepts connections there; start the server or check the "
    "address",
    errno.EHOSTUNREACH: "check the address and the network",
    errno.ENETUNREACH: "check the address and the network",
    errno.ENOENT: "check the path",
    errno.EACCES: "check the file's permissions or choose another path",
    errno.EPERM: "check the permissions",
    errno.EISDIR: "give a file, not a directory",
    errno.ENOTDIR: "check the path",
    errno.ENOSPC: "free some disk space",
}


def one_line(text: str) -> str:
    """Messages are one line: any line breaks a library message holds become '; '."""
    parts = [p.strip() for p in str(text).splitlines() if p.strip()]
    return "; ".join(parts)


def _os_message(exc: OSError) -> str:
    what = exc.strerror or str(exc)
    if exc.strerror is None:
        return what  # raised with a whole message (e.g. OSError("cannot bind ..."))
    name = exc.filename
    return f"{name}: {what}" if name is not None else what


def describe(exc: BaseException) -> tuple[int, str] | None:
    """(exit status, one-line message) for an error the user caused or can fix; None for a bug.

    Library errors carry their own words (``MocapstreamError`` and subclasses); OS errors get a
    hint by errno; a ZeroMQ error is a network failure.
    """
    import socket

    from ..errors import MocapstreamError

    if isinstance(exc, CliError):
        return exc.status, one_line(str(exc))
    if isinstance(exc, FileExistsError):
        text = str(exc) if exc.strerror is None else _os_message(exc)
        if "--overwrite" not in text:
            text += "; pass --overwrite to replace it"
        return EXIT_USAGE, one_line(text)
    if isinstance(exc, socket.gaierror):
        return EXIT_FAILURE, one_line(
            f"cannot resolve the host name ({exc.strerror or exc}); check the spelling or use "
            "an IP address"
        )
    if isinstance(exc, MocapstreamError):
        return EXIT_FAILURE, one_line(str(exc))
    if isinstance(exc, (UnicodeDecodeError, EOFError)):
        return EXIT_FAILURE, one_line(f"the input is not a capture this command reads ({exc})")
    if isinstance(exc, OSError):
        text = _os_message(exc)
        hint = _ERRNO_HINTS.get(exc.errno or 0)
        if hint and hint not in text:
            text += f"; {hint}"
        return EXIT_FAILURE, one_line(text)
    try:
        import zmq
    except ImportError:  # pragma: no cover - zmq is a dependency
        return None
    if isinstance(exc, zmq.ZMQError):
        hint = _ERRNO_HINTS.get(exc.errno or 0)
        return EXIT_FAILURE, one_line(f"ZeroMQ: {exc}" + (f"; {hint}" if hint else ""))
    return None


def cli_words(message: str, options: dict[str, str] | list[str]) -> str:
    """A library message in the command line's words: keyword ``name=`` becomes its option
    (``--name``, or the option ``options`` maps it to); a bare ``name`` too when it holds an
    underscore (``restart_every``), so that plain words ("frames") stay words."""
    mapping = (
        options if isinstance(options, dict)
        else {name: "--" + name.replace("_", "-") for name in options}
    )
    for name, option in sorted(mapping.items(), key=lambda kv: -len(kv[0])):
        bare = "=?" if "_" in name else "="
        message = re.sub(rf"(?<![\w-]){re.escape(name)}{bare}(?![\w-])", option, message)
    return message


def check_readable(path: str) -> None:
    """Raise the OSError a missing, unreadable or directory input gives, before any work (the
    readers' own errors for such a path would talk about its extension)."""
    with open(path, "rb"):
        pass


# --- argparse types: refuse what cannot work before anything opens --------------------------


class ArgumentParser(argparse.ArgumentParser):
    """argparse, with its errors as the contract's one line (``prog: what; see --help``)."""

    def error(self, message: str) -> Any:  # type: ignore[override]
        import sys

        sys.stderr.write(f"{self.prog}: {one_line(message)}; see '{self.prog} --help'\n")
        raise SystemExit(EXIT_USAGE)


def _number(kind: type, text: str) -> Any:
    try:
        return kind(text)
    except ValueError:
        word = "a whole number" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {word}, got {text!r}") from None


def positive_int(text: str) -> int:
    """A count that must be at least 1 (``--frames``)."""
    n = _number(int, text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {text}")
    return n


def non_negative_int(text: str) -> int:
    n = _number(int, text)
    if n < 0:
        raise argparse.ArgumentTypeError(f"must not be negative, got {text}")
    return n


def rotation_order(text: str) -> str:
    """A BVH Euler order (``--rotation-order``): one of the six, any case."""
    from ..quat import ROTATION_ORDERS

    order = text.strip().upper()
    if order not in ROTATION_ORDERS:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a rotation order: use one of {', '.join(ROTATION_ORDERS)}"
        )
    return order


def non_negative_float(text: str) -> float:
    """A time that may be 0 (``--start-time``)."""
    v = _number(float, text)
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must not be negative, got {text}")
    return v


def positive_float(text: str) -> float:
    """A duration or a rate that must be > 0 (``--duration``, ``--interval``)."""
    v = _number(float, text)
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return v


_TCP = re.compile(r"^tcp://(?P<host>\[[0-9A-Fa-f:.%\w]+\]|[^:/\[\]]+):(?P<port>\d+|\*)$")


def zmq_url(*, bind: bool) -> Any:
    """argparse type for a ZeroMQ endpoint: ``tcp://HOST:PORT``, ``ipc://PATH``,
    ``inproc://NAME``. ``bind``: the port may be ``*`` or 0 (any free port) and the host ``*``
    (every interface); to connect, a real host and a port 1-65535."""

    def parse(text: str) -> str:
        url = text.strip()
        if url.startswith(("ipc://", "inproc://")):
            if url.split("://", 1)[1]:
                return url
            raise argparse.ArgumentTypeError(f"{text!r} has no path after the scheme")
        m = _TCP.match(url)
        if m is None:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not a ZeroMQ URL: expected tcp://HOST:PORT (e.g. "
                "tcp://127.0.0.1:7020), ipc://PATH or inproc://NAME"
            )
        port = m["port"]
        if bind:
            if port != "*" and not 0 <= int(port) <= 65535:
                raise argparse.ArgumentTypeError(f"{text!r}: port must be 0-65535 or *")
        else:
            if port == "*" or not 1 <= int(port) <= 65535:
                raise argparse.ArgumentTypeError(f"{text!r}: port must be 1-65535")
            if m["host"] == "*":
                raise argparse.ArgumentTypeError(
                    f"{text!r}: '*' binds every interface; to connect, name the publisher's "
                    "host (e.g. tcp://127.0.0.1:7020)"
                )
        return url

    return parse


def host_port(*, default_host: str = "0.0.0.0", destination: bool = False) -> Any:
    """argparse type for ``HOST:PORT`` (``[v6]:PORT``, ``:PORT``, ``PORT``). A ``destination``
    (where to send) cannot be port 0: that port exists only to bind to."""
    from ._common import AddressError, parse_host_port

    def parse(text: str) -> tuple[str, int]:
        try:
            host, port = parse_host_port(text, default_host=default_host)
        except AddressError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        if destination and port == 0:
            raise argparse.ArgumentTypeError(
                f"{text!r}: port 0 is not a destination (give the receiver's port, e.g. 7012)"
            )
        return host, port

    return parse


__all__ = [
    "EXIT_FAILURE",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_STATUSES",
    "EXIT_USAGE",
    "ArgumentParser",
    "CliError",
    "Failure",
    "UsageError",
    "check_readable",
    "cli_words",
    "describe",
    "host_port",
    "non_negative_float",
    "non_negative_int",
    "one_line",
    "positive_float",
    "positive_int",
    "rotation_order",
    "zmq_url",
]
