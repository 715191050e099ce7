"""The live view of a receiver's stats: a table refreshed in place on a terminal, plain lines
otherwise, or one JSON line per update. Shared by ``mocapstream listen`` and the other commands
that show a live stream (``demo``, ``subscribe``, ``publish``).

Input is the dict ``Receiver.stats()`` returns (stream keys may be ints or, after a JSON round
trip, strings); nothing here touches sockets.
"""

from __future__ import annotations

import json
import sys
from typing import Any, TextIO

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
    return lines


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
    """Writes successive stats: in place on a TTY, a plain line otherwise, JSON when asked."""

    def __init__(
        self,
        out: TextIO | None = None,
        *,
        json_lines: bool = False,
        tty: bool | None = None,
        title: str | None = None,
    ) -> None:
        self.out = out or sys.stdout
        self.json_lines = json_lines
        self.tty = self.out.isatty() if tty is None else tty
        self.title = title
        self._drawn = 0

    def update(self, stats: dict) -> None:
        out = self.out
        if self.json_lines:
            out.write(json.dumps(stats, separators=(",", ":"), default=str) + "\n")
        elif self.tty:
            lines = format_view(stats, title=self.title)
            if self._drawn:
                out.write(f"\x1b[{self._drawn}F")  # to the start of the first drawn line
            out.write("".join(line + _CLEAR_LINE + "\n" for line in lines))
            if self._drawn > len(lines):  # clear what the last, longer view left behind
                out.write((_CLEAR_LINE + "\n") * (self._drawn - len(lines)))
                out.write(f"\x1b[{self._drawn - len(lines)}F")
            self._drawn = len(lines)
        else:
            out.write(format_plain(stats) + "\n")
        out.flush()

    def final(self, stats: dict) -> None:
        """The last update; on a pipe, the whole table once (a readable end-of-run summary)."""
        if self.json_lines or self.tty:
            self.update(stats)
        else:
            self.out.write("\n".join(format_view(stats, title=self.title)) + "\n")
            self.out.flush()


__all__ = ["HEADER", "LiveView", "format_plain", "format_view", "source_line", "stream_line"]
