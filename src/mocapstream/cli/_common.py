"""Pieces the commands share: ``HOST:PORT`` parsing and the live stats view.

Light on purpose (imported by ``--help``): the view lives in ``mocapstream.live.view`` and is
imported on first use.
"""

from __future__ import annotations

import argparse
from typing import Any


class AddressError(ValueError):
    """A ``HOST:PORT`` that does not parse; the message is one line for the user."""


def parse_host_port(text: str, *, default_host: str = "0.0.0.0", what: str = "address") -> tuple[
    str, int
]:
    """``HOST:PORT``, ``[IPv6]:PORT``, ``:PORT`` (default host) or ``PORT`` -> (host, port)."""
    raw = text.strip()
    if raw.isdigit():
        host, port = default_host, raw
    elif raw.startswith("["):
        close = raw.find("]")
        if close < 0 or raw[close + 1 : close + 2] != ":":
            raise AddressError(f"bad {what} {text!r}: expected [IPv6]:PORT")
        host, port = raw[1:close], raw[close + 2 :]
    else:
        host, sep, port = raw.rpartition(":")
        if not sep:
            raise AddressError(f"bad {what} {text!r}: expected HOST:PORT")
        if ":" in host:
            raise AddressError(f"bad {what} {text!r}: write an IPv6 host as [addr]:PORT")
        host = host or default_host
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise AddressError(f"bad {what} {text!r}: port must be a number 0-65535")
    try:
        host.encode("idna")
    except UnicodeError as exc:  # an empty or over-long label: no resolver would take it
        raise AddressError(f"bad {what} {text!r}: host name is not valid ({exc})") from None
    return host, int(port)


def host_port_type(default_host: str = "0.0.0.0") -> Any:
    """``parse_host_port`` as an argparse ``type=``."""

    def parse(text: str) -> tuple[str, int]:
        try:
            return parse_host_port(text, default_host=default_host)
        except AddressError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return parse


def live_view(out: Any = None, *, json_lines: bool = False, title: str | None = None,
              on_broken: Any = None, command: str | None = None) -> Any:
    """A ``mocapstream.live.view.LiveView``: ``.update(stats)`` once a second, ``.final(stats)``;
    written by a thread, so a consumer that stops reading drops view lines, never frames. With
    ``command``, its JSON lines follow the CLI's schema (``cli/report.py``)."""
    from ..live.view import LiveView

    return LiveView(
        out, json_lines=json_lines, title=title, background=True, on_broken=on_broken,
        json_format=None if command is None else json_format(command),
    )


def json_format(command: str) -> Any:
    """(stats, kind) -> a schema line of ``command`` from ``Receiver.stats()``-shaped stats."""
    from .report import json_line, live_stats

    return lambda stats, kind: json_line(command, kind, live_stats(stats))


#: How long the notes about undelivered output may wait for stderr (after the summary's own
#: ``FINAL_TIMEOUT_S``): a stderr as stalled as stdout must not hold the exit much longer.
NOTES_TIMEOUT_S = 2.0


def report_output(command: str, view: Any, *, what: str = "stdout") -> None:
    """Say on stderr what the view could not write (dropped lines, an undelivered summary)."""
    import sys

    from ..live.line_writer import write_bounded
    from ..live.view import output_report

    notes = "".join(f"mocapstream {command}: {n}\n" for n in output_report(view, what=what))
    if notes:
        write_bounded(sys.stderr, notes, timeout=NOTES_TIMEOUT_S)


def add_curve_client_arguments(parser: argparse.ArgumentParser) -> None:
    """``--curve-secret FILE --curve-server-key FILE``: subscribe as a CURVE client."""
    parser.add_argument(
        "--curve-secret", metavar="FILE",
        help="ZeroMQ: this machine's secret key file (NAME.key_secret, from 'mocapstream keys "
        "generate'; mode 0600) to subscribe to a CURVE publisher; with --curve-server-key",
    )
    parser.add_argument(
        "--curve-server-key", metavar="FILE",
        help="ZeroMQ: the publisher's public key file (its NAME.key); with --curve-secret",
    )


def curve_client_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """``subscribe()`` keywords from those options (none without them); both or neither."""
    secret = getattr(args, "curve_secret", None)
    server = getattr(args, "curve_server_key", None)
    if secret is None and server is None:
        return {}
    if secret is None or server is None:
        from .contract import UsageError

        raise UsageError("--curve-secret and --curve-server-key go together",
                         "give this machine's secret key file and the publisher's public key")
    if not getattr(args, "zmq", True):
        from .contract import UsageError

        raise UsageError("--curve-secret and --curve-server-key apply to a --zmq source")
    return {"curve_secret": secret, "curve_server_key": server}


__all__ = ["AddressError", "add_curve_client_arguments", "curve_client_kwargs", "host_port_type",
           "json_format", "live_view", "parse_host_port",
           "report_output"]
