"""Synthetic captures on disk (``mocapstream synth``, the pytest plugin's ``mocap_capture``).

``synth.generate`` models one performer in memory; this writes N of them to a capture file that
every reader takes back. Performer ``k`` is avatar ``k``, drawn from the seeds ``(seed, k)`` (so
that adding a performer leaves the others as they were), with frame numbers from 0. Receive
times are those of a stream received exactly at the rate (``recv_mono_ns = k / rate``, wall
time from 2026-01-01T00:00:00Z), so that the replay finds the rate in any kind of file.
A BVH file (``capture.bvh_writer``) holds the bone orientations and joint positions only: no
Lost flags, no sensor fields.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..synth import generate
from .kinds import CaptureError, capture_kind
from .open import create_capture

#: Wall clock of a synthetic capture's first frame: 2026-01-01T00:00:00Z.
SYNTH_EPOCH_NS = 1_767_225_600 * 10**9


def synthetic_frames(seconds: float, rate_hz: float = 60.0, *, performers: int = 1,
                     lost_bursts: int | None = None, seed: int = 0) -> list[np.ndarray]:
    """One FRAME_DTYPE array per performer, ``round(seconds * rate_hz)`` frames each.

    ``lost_bursts``: exact Lost bursts per performer (None: about ``synth.LOST_BURSTS_PER_SECOND``
    per second, at least one).
    """
    if not seconds > 0 or not rate_hz > 0:
        raise ValueError(f"seconds and rate must be positive, got {seconds!r}, {rate_hz!r}")
    if performers < 1:
        raise ValueError(f"performers must be at least 1, got {performers!r}")
    n = max(1, round(seconds * rate_hz))
    out = []
    for k in range(performers):
        frames = generate(n, rate_hz, seed=(seed, k), avatar=k,
                          lost_bursts=True if lost_bursts is None else int(lost_bursts))
        t = np.round(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)
        frames["recv_mono_ns"] = t + 10**9  # 0 means "unknown": start one second in
        frames["recv_wall_ns"] = t + SYNTH_EPOCH_NS
        out.append(frames)
    return out


def write_synthetic(path: str | os.PathLike[str], seconds: float, rate_hz: float = 60.0, *,
                    performers: int = 1, lost_bursts: int | None = None, seed: int = 0,
                    overwrite: bool = False) -> dict[int, Path]:
    """Write a synthetic capture (CSV, .csv.gz, MCAP or BVH, by the name); returns avatar ->
    file (a CSV or BVH holds one avatar: the others go to ``<stem>.avatar<k><ext>``)."""
    kind = capture_kind(path, writable=True)  # an unknown name: CaptureError, before any work
    if kind.writer is None:
        raise CaptureError(f"{path}: cannot write {kind.name}")
    batches = synthetic_frames(seconds, rate_hz, performers=performers,
                               lost_bursts=lost_bursts, seed=seed)
    options: dict = {"overwrite": overwrite}
    if "rate_hz" in kind.write_options:  # MCAP: log-time spacing; BVH: Frame Time
        options["rate_hz"] = rate_hz
    if kind.name == "mcap":
        # the session's creation time is the capture's own clock: the same seed, the same bytes
        options["metadata"] = {"created_wall_ns": SYNTH_EPOCH_NS,
                               "synth": f"seed={seed} rate_hz={rate_hz:g} seconds={seconds:g} "
                                        f"performers={performers} lost_bursts={lost_bursts}"}
    with create_capture(path, **options) as sink:
        for batch in batches:
            sink.write(batch)
        files = sink.files()
    return {int(a): Path(p) for a, p in files.items()}


__all__ = ["SYNTH_EPOCH_NS", "synthetic_frames", "write_synthetic"]
