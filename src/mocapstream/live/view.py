"""The live view of a receiver's stats: a table refreshed in place on a terminal, plain lines
otherwise, or one JSON line per update. Shared by ``mocapstream listen`` and the other commands
that show a live stream (``demo``, ``subscribe``, ``publish``).

Receiver notes (``stats()["receiver"]["note_messages"]``: unknown Calc mask bits, NaN positions
of a BVH stream without per-joint translation, bone offsets that contradict the skeleton) are
shown once: a ``note:`` line of the table, or a line of their own before the first plain line
that carries them.

Input is the dict ``Receiver.stats()`` returns (stream keys may be ints or, after a JSON round
trip, strings); nothing here touches sockets. The writing is done off the caller's thread
(``mocapstream.live.line_writer.LineWriter``): a receiver never waits for its own output.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from typing import Any, TextIO

from .line_writer import FINAL_TIMEOUT_S, LineWriter

_CLEAR_LINE = "\x1b[K"


def _num(value: Any, fmt: str = "{:.1f}", none: str = "-") -> str:
    return none if value is None else fmt.format(value)


def _ms(us: float | None) -> str:
    return "-" if us is None else f"{us / 1000:.2f}"


def _bytes(n: int | None) -> str:
    if not n:
        return "-"
    for unit, size in (("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n} B"


def source_line(receiver: dict) -> str:
    """One line naming where frames come from and the receiver-wide counters."""
    parts = []
    udp = receiver.get("udp")
    if udp:
        host, port = udp.get("address", ["?", "?"])
        where = f"udp {host}:{port}"
        if udp.get("multicast_group"):
            where += " (multicast)"
        parts.append(where)
        parts.append(f"rcvbuf {_bytes(udp.get('rcvbuf_granted'))}")
        parts.append(f"datagrams {udp.get('datagrams', 0)}")
        if udp.get("filtered"):  # from senders --allow-from leaves out
            parts.append(f"filtered {udp['filtered']}")
    tcp = receiver.get("tcp")
    if tcp:
        host, port = tcp.get("address", ["?", "?"])
        state = tcp.get("state", "?")
        reason = tcp.get("reason")
        shown = state if not reason or state == "connected" else f"{state}: {reason}"
        parts.append(f"tcp {host}:{port} {shown}")
        if tcp.get("connects", 0) > 1:
            parts.append(f"reconnects {tcp['connects'] - 1}")
    parts.append(str(receiver.get("format", "")))
    parts.append(f"up {receiver.get('uptime_s', 0.0):.0f} s")
    parts.append(f"frames {receiver.get('frames', 0)}")
    parts.append(f"malformed {receiver.get('malformed_total', 0)}")
    return "  ".join(p for p in parts if p)


HEADER = (
    f"{'avatar':>6} {'name':<14} {'rate Hz':>8} {'frames':>9} {'gaps':>7} {'dup':>5} "
    f"{'reord':>5} {'restart':>7} {'lost %':>7} {'p50 ms':>7} {'p99 ms':>7} {'overrun':>7}"
)


def stream_line(s: dict) -> str:
    name = (s.get("name") or "")[:14]
    gaps = s.get("gaps", 0) if s.get("numbered", True) else "n/a"
    lat = s.get("latency") or {}
    overruns = s.get("overrun_frames", 0) + s.get("block_lost", 0) + s.get("skipped", 0)
    return (
        f"{s.get('avatar', '?'):>6} {name:<14} {_num(s.get('rate_hz')):>8} "
        f"{s.get('frames', 0):>9} {gaps!s:>7} {s.get('duplicates', 0):>5} "
        f"{s.get('reordered', 0):>5} {s.get('restarts', 0):>7} "
        f"{_num(s.get('lost_pct'), '{:.2f}'):>7} {_ms(lat.get('p50_us')):>7} "
        f"{_ms(lat.get('p99_us')):>7} {overruns:>7}"
    )


def format_view(stats: dict, *, title: str | None = None) -> list[str]:
    """The live view as lines (no colours, no escapes)."""
    receiver = stats.get("receiver", {})
    lines = []
    head = source_line(receiver)
    lines.append(f"{title}  {head}" if title else head)
    lines.append(HEADER)
    streams = stats.get("streams", {})
    if not streams:
        lines.append("       (no frames yet)")
    for _, s in sorted(streams.items(), key=lambda kv: int(kv[0])):
        lines.append(stream_line(s))
    malformed = receiver.get("malformed") or {}
    if malformed:
        kinds = ", ".join(f"{k} {n}" for k, n in sorted(malformed.items()))
        lines.append(f"malformed: {kinds}")
    lines.extend(note_lines(receiver))
    return lines


def note_lines(receiver: dict, skip: set[str] | frozenset[str] = frozenset()) -> list[str]:
    """``note: ...`` for each kind of receiver note (``Receiver.notes``) not in ``skip``."""
    messages = receiver.get("note_messages") or {}
    return [f"note: {m}" for k, m in sorted(messages.items()) if k not in skip]


def format_plain(stats: dict) -> str:
    """One line per update for logs and pipes: a summary per avatar."""
    receiver = stats.get("receiver", {})
    parts = [f"up {receiver.get('uptime_s', 0.0):.0f}s", f"frames {receiver.get('frames', 0)}"]
    for _, s in sorted(stats.get("streams", {}).items(), key=lambda kv: int(kv[0])):
        lat = s.get("latency") or {}
        parts.append(
            f"avatar {s.get('avatar')}: {_num(s.get('rate_hz'))} Hz gaps {s.get('gaps', 0)} "
            f"lost {_num(s.get('lost_pct'), '{:.2f}')}% p50 {_ms(lat.get('p50_us'))} ms "
            f"p99 {_ms(lat.get('p99_us'))} ms"
        )
    malformed = receiver.get("malformed") or {}
    if malformed:
        parts.append("malformed " + ",".join(f"{k}={n}" for k, n in sorted(malformed.items())))
    tcp = receiver.get("tcp")
    if tcp:
        parts.append(f"tcp {tcp.get('state')}")
    return " | ".join(parts)


class LiveView:
    """Writes successive stats: in place on a TTY, a plain line otherwise, JSON when asked.

    With ``background=True`` (what the commands use) the writing is done by a ``LineWriter``
    thread: an update never blocks the caller, which is a receiver's event loop. An update the
    output cannot take now is dropped and counted (``dropped``); every update that does get
    through carries the count so far (``output_lines_dropped`` in JSON, words in the other
    forms). ``final`` waits, at most ``timeout`` seconds, until the summary is written.
    ``background=False``, the default, writes synchronously: nothing is left unwritten or
    running when a script exits without ``final``.
    """

    def __init__(
        self,
        out: TextIO | None = None,
        *,
        json_lines: bool = False,
        tty: bool | None = None,
        title: str | None = None,
        background: bool = False,
        on_broken: Callable[[], Any] | None = None,
        json_format: Callable[[dict, str], str] | None = None,
    ) -> None:
        self.out = out or sys.stdout
        self.json_lines = json_lines
        #: (stats, "progress" | "summary") -> one JSON line; the CLI's schema (cli/report.py)
        self.json_format = json_format
        self.tty = self.out.isatty() if tty is None else tty
        self.title = title
        self.writer = LineWriter(self.out, on_broken=on_broken) if background else None
        self.final_written: bool | None = None  # set by final()/close()
        self._drawn = 0
        self._noted: set[str] = set()  # note kinds already written (plain lines)

    @property
    def dropped(self) -> int:
        """Updates not written because the output was not keeping up (or went away)."""
        return self.writer.dropped if self.writer is not None else 0

    @property
    def broken(self) -> bool:
        """The output went away (the reader of a pipe exited)."""
        return self.writer is not None and self.writer.broken

    def _text(self, stats: dict, *, table: bool = False, kind: str = "progress") -> tuple[str, int]:
        """What one update writes, and how many lines it draws on a TTY."""
        dropped = self.dropped
        if self.json_lines:
            stats = {**stats, "output_lines_dropped": dropped}
            if self.json_format is not None:
                return self.json_format(stats, kind), 0
            return json.dumps(stats, separators=(",", ":"), default=str) + "\n", 0
        if self.tty or table:
            lines = format_view(stats, title=self.title)
            if dropped:
                lines.append(f"output: {dropped} view updates dropped (output not keeping up)")
            if not self.tty:
                return "\n".join(lines) + "\n", 0
            text = ""
            if self._drawn:
                text += f"\x1b[{self._drawn}F"  # to the start of the first drawn line
            text += "".join(line + _CLEAR_LINE + "\n" for line in lines)
            if self._drawn > len(lines):  # clear what the last, longer view left behind
                text += (_CLEAR_LINE + "\n") * (self._drawn - len(lines))
                text += f"\x1b[{self._drawn - len(lines)}F"
            return text, len(lines)
        line = format_plain(stats)
        if dropped:
            line += f" | output lines dropped {dropped}"
        receiver = stats.get("receiver", {})
        notes = note_lines(receiver, self._noted)  # each kind once, on its own line
        self._noted.update((receiver.get("note_messages") or {}).keys())
        return "".join(n + "\n" for n in notes) + line + "\n", 0

    def update(self, stats: dict) -> None:
        text, drawn = self._text(stats)
        if self.writer is None:
            self.out.write(text)
            self.out.flush()
        elif not self.writer.write(text):
            return  # dropped: the screen still shows the last view that was queued
        if self.tty:
            self._drawn = drawn

    def final(self, stats: dict, *, then: str = "", timeout: float = FINAL_TIMEOUT_S) -> bool:
        """The last update; on a pipe, the whole table once (a readable end-of-run summary),
        followed by ``then``. Waits at most ``timeout`` s for it to be written; True if it was."""
        text, _ = self._text(stats, table=not self.json_lines, kind="summary")
        return self.close(text + then, timeout=timeout)

    def close(self, text: str = "", *, timeout: float = FINAL_TIMEOUT_S) -> bool:
        """Write ``text`` (if any) and stop, waiting at most ``timeout`` s; True when written."""
        if self.writer is None:
            if text:
                self.out.write(text)
                self.out.flush()
            self.final_written = True
        else:
            self.final_written = self.writer.close(text or None, timeout=timeout)
        return self.final_written


def output_report(view: LiveView | None, *, what: str = "stdout",
                  timeout: float = FINAL_TIMEOUT_S) -> list[str]:
    """What the user should be told on stderr about the view's output, one message a line:
    updates dropped because ``what`` was not read fast enough, a final summary not written."""
    if view is None or view.broken:
        return []  # the reader went away: nobody is waiting for those lines
    notes = []
    if view.final_written is False:
        notes.append(f"final summary not written: {what} not drained within {timeout:g} s")
    if view.dropped:
        notes.append(f"{view.dropped} output lines dropped: {what} was not read fast enough "
                     "(frames are never dropped for output)")
    return notes


__all__ = [
    "HEADER",
    "LiveView",
    "format_plain",
    "format_view",
    "note_lines",
    "output_report",
    "source_line",
    "stream_line",
]
