"""A capture's frame rate from its recorded receive times (replay paces by it, info shows it)."""

from __future__ import annotations

import numpy as np

from ..record import as_frames

#: Rates this close (relative) to a whole number of Hz are taken as that number.
_SNAP = 0.005
#: Longest window of frames in ``infer_rate`` (about 1 s at 240 Hz, 2 s at 125 Hz): longer
#: than the bursts of a loaded receiver, a quarter of ``RATE_SAMPLE``.
_SPAN = 256
#: Frames (of one avatar) whose receive times give a recording's rate.
RATE_SAMPLE = 1024


def infer_rate(frames: np.ndarray) -> float | None:
    """Rate from recorded receive times, or None without them.

    The median, over windows of ``k`` frames (a quarter of the sample, at most ``_SPAN``), of
    frame steps per receive time: the steps of the frame numbers, or, where those say nothing
    (negative, or never a step forward: a stream without frame numbers), one per frame
    received. Windows, so that jitter and a loaded receiver's bursts (frames stamped together
    when its loop wakes late) mostly cancel; a median, so that the odd pause or gap does not
    move it. ``recv_mono_ns``, else ``recv_wall_ns``. Rates within 0.5 % of a whole number of Hz
    are taken as that number.
    """
    frames = as_frames(frames)
    n = len(frames)
    if n < 2:
        return None
    for field_name in ("recv_mono_ns", "recv_wall_ns"):
        t = frames[field_name].astype(np.int64)
        if not (t == 0).any():
            break
    else:
        return None
    k = max(1, min(_SPAN, (n - 1) // 4))
    fr = frames["frame"].astype(np.int64)
    dt, df = t[k:] - t[:-k], fr[k:] - fr[:-k]
    ok = (dt > 0) & (df > 0)
    if ok.any() and not (fr < 0).any():
        period = float(np.median(dt[ok] / df[ok]))
    elif (dt > 0).any():  # frame numbers say nothing: one frame per arrival
        period = float(np.median(dt[dt > 0])) / k
    else:
        return None
    if period <= 0:
        return None
    rate = 1e9 / period
    whole = round(rate)
    return float(whole) if whole > 0 and abs(rate - whole) <= _SNAP * whole else rate


__all__ = ["RATE_SAMPLE", "infer_rate"]
