"""Where a replay starts in each capture: ``start_time`` seconds after its first frame.

By receive times where the capture has them (``recv_mono_ns``, else ``recv_wall_ns``), else by
position at the capture's rate. Pure: it reads the source's batches, nothing else.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from .errors import StartTimeError
from .sources import Source


class StartRule(NamedTuple):
    """``kind`` "time": frames whose ``field`` >= ``at`` (``t0`` the first frame's time);
    "pos": frames at position >= ``at`` (``t0`` the rate)."""

    kind: str
    field: str | None
    at: int
    t0: float


def _rule(src: Source, first: Any, start_time: float, rate_hz: float) -> StartRule:
    if src.kind == "records":
        for field in ("recv_mono_ns", "recv_wall_ns"):
            if len(first) and int(first[field].min()) > 0:
                t0 = int(first[field][0])
                return StartRule("time", field, t0 + round(start_time * 1e9), t0)
    rate = float(src.rate_hz or rate_hz)
    return StartRule("pos", None, int(np.ceil(start_time * rate - 1e-6)), rate)


def seek(src: Source, start_time: float, rate_hz: float) -> tuple[StartRule, int]:
    """Pass over ``src``'s frames before ``start_time`` (its first pass then resumes at the
    batch holding the start); returns the rule and how many frames come before the start.
    Raises ``StartTimeError`` when the capture ends before it."""
    batches = src.batches()
    rule: StartRule | None = None
    pos = 0
    last = None
    for batch in batches:
        n = len(batch)
        if rule is None:
            if not n:
                continue
            rule = _rule(src, batch, start_time, rate_hz)  # from the capture's first frames
        if rule.kind == "time":
            t = batch[rule.field]
            hit = bool(n) and bool((t >= rule.at).any())
            if n:
                last = (int(t.max()) - rule.t0) / 1e9
        else:
            hit = pos + n > rule.at
            last = (pos + n - 1) / rule.t0
        if hit:
            src.resume_at(batch, batches, pos)
            if rule.kind == "time":
                return rule, pos + int(np.argmax(batch[rule.field] >= rule.at))
            return rule, rule.at
        pos += n
    ends = "" if last is None else f" (it ends at {last:.3f} s)"
    raise StartTimeError(f"start time {start_time:g} s is past the end of {src.name}{ends}")


def at_start(rule: StartRule | None, batch: Any, pos: int) -> Any:
    """The part of a records ``batch`` (first frame at position ``pos``) at or after the
    start."""
    if rule is None:
        return batch
    if rule.kind == "time":
        return batch[batch[rule.field] >= rule.at]
    skip = rule.at - pos
    return batch[skip:] if skip > 0 else batch


def first_position(rule: StartRule | None) -> int:
    """The first frame position a BVH file's poses go out from (poses have no times)."""
    return rule.at if rule is not None and rule.kind == "pos" else 0


__all__ = ["StartRule", "StartTimeError", "at_start", "first_position", "seek"]
