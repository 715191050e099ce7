"""What ``mocapstream info`` says about a capture CSV, computed in one streaming pass.

The dataset's CSV has no timestamps, so the frame rate cannot be measured from it: it is the
``rate_hz`` argument when given, else a rate in the file name (``walk-60hz.csv.gz``, the
fixtures' convention), else unknown, and then there is no duration either. Frame-No is
accounted by the receiver's rule (``mocapstream.framenumbers.FrameNumbers``, docs/RECEIVER.md):
a late (reordered) row fills the gap it left, a repeat is a duplicate, a far step back a restart.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ..framenumbers import FrameNumbers
from ..record import LostTally
from ..skeleton import Skeleton

_RATE_IN_NAME = re.compile(r"(?<![\d.])(\d+(?:\.\d+)?)\s*hz(?![a-z])", re.IGNORECASE)
#: Gaps listed individually in the summary (all are counted).
MAX_GAPS_LISTED = 20


def rate_from_name(path: str | os.PathLike) -> float | None:
    """A rate written in the file name, e.g. ``walk-240hz-lost.csv.gz`` -> 240.0."""
    m = _RATE_IN_NAME.search(Path(path).name)
    if not m:
        return None
    rate = float(m.group(1))
    return rate if rate > 0 else None


def _account(numbers: FrameNumbers, fr: np.ndarray, gap_list: list[list[int]]) -> None:
    """One batch of Frame-No through the receiver's accounting; the first jumps forward listed.
    A batch that goes on in order from the last number costs one check."""
    prev = numbers.last_frame
    if (prev is None or int(fr[0]) == prev + 1) and (len(fr) < 2 or (np.diff(fr) == 1).all()):
        numbers.note_many(fr.tolist())
        return
    for f in fr.tolist():
        before, prev = numbers.gap_events, numbers.last_frame
        numbers.note(f)
        if numbers.gap_events > before and len(gap_list) < MAX_GAPS_LISTED:
            gap_list.append([prev, f])


def csv_info(
    path: str | os.PathLike,
    *,
    rate_hz: float | None = None,
    skeleton: Skeleton | str | None = None,
    batch_size: int = 4096,
) -> dict[str, Any]:
    """Frames, frame numbers, gaps, rate, duration and Lost per segment, as a JSON-able dict.

    Keys: path, skeleton, frames, declared_frames (Axis Studio's count line or None),
    has_frame_column, first_frame, last_frame (of the file's last row), rate_hz, rate_source
    ("argument", "file name" or None), duration_s (None without a rate); by the receiver's
    frame-number rule: gaps (jumps forward, its ``gap_events``), missing_frames (numbers still
    missing at the end, its ``gaps``), gap_list ([after, next] of the first jumps), duplicates,
    reordered, restarts, out_of_order (their sum); lost_percent ({segment: percent of the
    frames whose Lost is known, or None}), lost_percent_all, lost_unknown_frames, torn_last_row
    (a last row cut short by a killed writer, not counted), stream_cut (a gzip stream that ends
    without its end: a writer killed before closing it; every whole row before the cut counts).
    """
    from .csv import TornRowWarning, read_csv

    reader = read_csv(
        path, batch_size=batch_size, skeleton=skeleton, check_count=False, allow_torn_tail=True
    )
    names = reader.skeleton.names
    frames = 0
    first = last = None
    numbers = FrameNumbers()
    gap_list: list[list[int]] = []
    tally = LostTally(len(names))
    posi_seen = np.zeros(len(names), dtype=bool)  # segments with a joint position somewhere
    with reader, warnings.catch_warnings():
        warnings.simplefilter("ignore", TornRowWarning)  # reported as torn_last_row instead
        for batch in reader:
            fr = batch["frame"]
            if first is None:
                first = int(fr[0])
            _account(numbers, fr, gap_list)
            last = int(fr[-1])
            tally.add(batch["lost"])
            posi_seen |= np.isfinite(batch["joint_posi"]).all(axis=2).any(axis=0)
            frames += len(batch)
    source = None
    if rate_hz is not None:
        if not rate_hz > 0:
            raise ValueError("rate_hz must be > 0")
        source = "argument"
    else:
        rate_hz = rate_from_name(path)
        source = "file name" if rate_hz is not None else None
    gaps, missing = numbers.gap_events, numbers.gaps
    out_of_order = numbers.duplicates + numbers.reordered + numbers.restarts
    duration = None
    if rate_hz is not None and frames:
        span = (last - first + 1) if (out_of_order == 0 and last is not None) else frames
        duration = span / rate_hz
    return {
        "path": str(path),
        "skeleton": reader.skeleton.name,
        "frames": frames,
        "declared_frames": reader.declared_frames,
        "has_frame_column": reader.columns.frame is not None,
        "first_frame": first,
        "last_frame": last,
        "rate_hz": rate_hz,
        "rate_source": source,
        "duration_s": duration,
        "gaps": gaps,
        "missing_frames": missing,
        "gap_list": gap_list,
        "duplicates": numbers.duplicates,
        "reordered": numbers.reordered,
        "restarts": numbers.restarts,
        "out_of_order": out_of_order,
        **tally.summary(names),
        # segments whose joint_posi is not NaN in every frame (1: Hips only, as records made
        # from a BVH stream without per-joint translation are)
        "joint_posi_segments": int(posi_seen.sum()) if frames else None,
        "torn_last_row": reader.torn_tail,
        "stream_cut": reader.stream_cut,
    }


__all__ = ["MAX_GAPS_LISTED", "csv_info", "rate_from_name"]
