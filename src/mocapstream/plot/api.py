"""``mocapstream.plot.capture``: a capture's plots as one matplotlib Figure (docs/PLOT.md).

One pass over the capture (``open_capture(...).frames(batch_size)``, any kind) into the
bounded reductions of ``plot.bins``; then the panels are drawn (``plot.figure``). matplotlib is
imported only here and in ``plot.figure``, when a figure is made.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import MocapstreamError, require_extra
from .bins import MAX_BINS, TIMING_BINS, Reductions, reduce_frames

#: The panels, in the order they are drawn.
PANELS: tuple[str, ...] = ("lost", "trajectories", "skeleton", "timing")
#: Joints whose trajectories are drawn unless told.
DEFAULT_JOINTS: tuple[str, ...] = ("Hips", "RightHand", "LeftHand", "RightFoot", "LeftFoot")
#: Output formats, by the file name's extension.
FORMATS: dict[str, str] = {".png": "png", ".svg": "svg", ".pdf": "pdf"}
#: Resolution of a PNG written unless told (SVG and PDF are vector; their images too).
DPI = 100
#: The resolutions a figure may be drawn at: below, nothing is legible; above, a long
#: capture's figure takes gigabytes (matplotlib's raster is width x height x dpi^2 x 4 bytes).
DPI_RANGE = (10.0, 1200.0)


class PlotError(MocapstreamError, ValueError):
    """A plot the capture cannot give as asked: an unknown panel, joint or output format, a
    time past the end, an avatar it does not hold, no frames. ``option`` names the argument
    at fault (``panels``, ``joints``, ``at``, ``avatar``, ``out``; None: the capture itself)."""

    def __init__(self, message: str, option: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.option = option


def output_format(path: str | os.PathLike[str]) -> str:
    """``png``, ``svg`` or ``pdf`` from the name of the file to write."""
    ext = os.path.splitext(os.fspath(path))[1].lower()
    fmt = FORMATS.get(ext)
    if fmt is None:
        raise PlotError(f"{os.fspath(path)}: unknown image format {ext or '(no extension)'!r}; "
                        f"use one of {', '.join(FORMATS)}", "out")
    return fmt


def check_panels(panels: Sequence[str] | str | None) -> tuple[str, ...] | None:
    """The panels asked for, checked (a comma-separated string or a sequence); None: every
    panel the capture has data for."""
    if panels is None:
        return None
    names = [p.strip() for p in panels.split(",")] if isinstance(panels, str) else list(panels)
    names = [p for p in names if p]
    wrong = [p for p in names if p not in PANELS]
    if wrong or not names:
        raise PlotError(f"unknown panel {', '.join(map(repr, wrong)) or '(none given)'}; "
                        f"choose from {','.join(PANELS)}", "panels")
    return tuple(p for p in PANELS if p in names)


def joint_indices(joints: Sequence[str] | str | None, skeleton: Any) -> tuple[list[int], list[str]]:
    """Indices and names of the joints asked for (default ``DEFAULT_JOINTS``) in ``skeleton``."""
    if joints is None:
        names = list(DEFAULT_JOINTS)
    elif isinstance(joints, str):
        names = [j.strip() for j in joints.split(",") if j.strip()]
    else:
        names = list(joints)
    wrong = [j for j in names if j not in skeleton]
    if wrong or not names:
        raise PlotError(f"{', '.join(map(repr, wrong)) or 'no joint given'}: not a joint of the "
                        f"{skeleton.name} skeleton; choose from {','.join(skeleton.names)}",
                        "joints")
    return [skeleton.index(j) for j in names], names


def _times(at: Sequence[float] | float | None) -> list[float]:
    return [] if at is None else [float(at)] if isinstance(at, (int, float)) else list(at)


def _time_positions(at: Sequence[float] | float | None, rate: float | None) -> list[int]:
    times = _times(at)
    for t in times:
        if not t >= 0:
            raise PlotError(f"{t}: a time must be 0 or more", "at")
    return [round(float(t) * rate) if rate else round(float(t)) for t in times]


@dataclass
class Rendered:
    """A capture's figure and what it shows (``summary``: frames, rate, panels, notes...)."""

    figure: Any
    summary: dict[str, Any]


def capture(path_or_reader: Any, *, panels: Sequence[str] | str | None = None,
            joints: Sequence[str] | str | None = None,
            at: Sequence[float] | float | None = None, avatar: int | None = None,
            rate: float | None = None, out: str | os.PathLike[str] | None = None,
            overwrite: bool = False, dpi: float = DPI, title: str | None = None,
            max_bins: int = MAX_BINS, timing_bins: int = TIMING_BINS,
            batch_size: int = 4096) -> Any:
    """The plots of a capture (a path of any kind ``open_capture`` reads, or an open reader)
    as a ``matplotlib.figure.Figure``; with ``out`` (``.png``, ``.svg``, ``.pdf``) also written
    there (an existing file only with ``overwrite``).

    ``panels``: some of ``PANELS`` (default: every panel the capture has data for; the timing
    panel needs receive times). ``joints``: segment names for the trajectories (default
    ``DEFAULT_JOINTS``). ``at``: times in seconds of the skeleton snapshots (frame positions
    when the rate is unknown; default: the middle). ``avatar``: which avatar (default the
    first). ``rate``: frames per second, overriding the capture's. Memory stays bounded
    whatever the capture's length: at most ``max_bins`` time columns (docs/PLOT.md).
    Raises ``PlotError`` for a request the capture cannot meet, ``MissingExtra`` without
    matplotlib.
    """
    return render(path_or_reader, panels=panels, joints=joints, at=at, avatar=avatar,
                  rate=rate, out=out, overwrite=overwrite, dpi=dpi, title=title,
                  max_bins=max_bins, timing_bins=timing_bins, batch_size=batch_size).figure


def render(path_or_reader: Any, *, panels: Sequence[str] | str | None = None,
           joints: Sequence[str] | str | None = None,
           at: Sequence[float] | float | None = None, avatar: int | None = None,
           rate: float | None = None, out: str | os.PathLike[str] | None = None,
           overwrite: bool = False, dpi: float = DPI, title: str | None = None,
           max_bins: int = MAX_BINS, timing_bins: int = TIMING_BINS,
           batch_size: int = 4096) -> Rendered:
    """``capture``, with a summary of what the figure shows (``mocapstream plot`` reports
    it)."""
    wanted = check_panels(panels)
    if not DPI_RANGE[0] <= dpi <= DPI_RANGE[1]:
        raise PlotError(f"dpi {dpi:g} is outside {DPI_RANGE[0]:g}-{DPI_RANGE[1]:g}", option="dpi")
    fmt = output_format(out) if out is not None else None
    require_extra("matplotlib", "plot", "mocapstream plot")  # before a long pass, not after
    if out is not None:
        from ..capture.output_files import StagedOutputs, check_output

        check_output(out, overwrite=overwrite)
    from ..capture.open import open_capture

    reader = open_capture(path_or_reader) if not hasattr(path_or_reader, "frames") else None
    source = reader if reader is not None else path_or_reader
    try:
        red, info = _reduce(source, joints=joints, at=at, avatar=avatar, rate=rate,
                            max_bins=max_bins, timing_bins=timing_bins, batch_size=batch_size)
    finally:
        if reader is not None:
            reader.close()
    from .figure import draw

    fig = draw(red, panels=wanted, title=title or info["title"], **info["draw"])
    summary = {**info["summary"], "panels": list(fig.mocapstream_panels),
               "notes": list(fig.mocapstream_notes), "file": None, "format": fmt}
    if out is not None:
        staged = StagedOutputs(overwrite=overwrite)
        work = staged.stage(out)
        try:
            try:
                fig.savefig(work, format=fmt, dpi=dpi)
            except MemoryError:
                raise PlotError(f"not enough memory to draw at dpi {dpi:g}; ask for less",
                                option="dpi") from None
            staged.commit()
        finally:
            staged.abort()
        summary["file"] = os.fspath(out)
    return Rendered(fig, summary)


def _reduce(source: Any, *, joints: Any, at: Any, avatar: int | None, rate: float | None,
            max_bins: int, timing_bins: int, batch_size: int) -> tuple[Reductions, dict]:
    from .. import skeleton as skeletons

    meta = source.metadata
    skel = skeletons.get(meta.get("skeleton") or skeletons.AXIS_STUDIO.name)
    idx, names = joint_indices(joints, skel)
    avatars = source.avatars
    if avatar is None:
        avatar = avatars[0] if avatars else 0
    elif avatars and avatar not in avatars:
        held = ", ".join(map(str, avatars))
        raise PlotError(f"{avatar}: the capture holds avatar{'s' * (len(avatars) > 1)} {held} "
                        "only", "avatar")
    if rate is not None and not 0 < rate < float("inf"):
        raise PlotError(f"{rate}: a rate must be a positive number of frames per second", "rate")
    hz = rate if rate else source.rate_hz
    targets = _time_positions(at, hz)

    def batches() -> Any:
        for batch in source.frames(batch_size=batch_size):
            yield batch if len(avatars) <= 1 else batch[batch["avatar"] == avatar]

    red = reduce_frames(batches(), joints=idx, targets=targets, max_bins=max_bins,
                        timing_bins=timing_bins, segments=len(skel))
    path = Path(getattr(source, "path", "capture"))
    if not red.frames:
        raise PlotError(f"{path}: no frames (of avatar {avatar}) to plot")
    unit = "s" if hz else "frames"
    last = (red.frames - 1) / hz if hz else red.frames - 1
    for t, k in zip(_times(at), targets, strict=True):
        if k >= red.frames:
            raise PlotError(f"{t:g} {unit} is past the end of the capture (its last frame is at "
                            f"{last:.6g} {unit}); give a time from 0 to {last:.6g}", "at")
    name = meta.get("avatar_names", {}).get(avatar)
    rate_words = (f"{hz:g} Hz ({'as given' if rate else source.rate_origin})" if hz
                  else "rate unknown")
    title = (f"{path.name}: avatar {avatar}{f' ({name})' if name else ''}, {red.frames} frames, "
             f"{rate_words}")
    notes = []
    if not hz:
        notes.append("the capture states no rate: time is the frame's position (give a rate)")
    lost, known = int(red.lost.lost.sum()), int(red.lost.known.sum())
    summary = {
        "path": str(path), "avatar": int(avatar), "frames": red.frames,
        "rate_hz": float(hz) if hz else None,
        "duration_s": red.frames / hz if hz else None,
        "lost_pct": 100.0 * lost / known if known else None,
        "columns": red.lost.columns, "frames_per_column": red.lost.width,
        "receive_times": red.timing.timed > 0,
    }
    return red, {"title": title, "summary": summary, "draw": {
        "skeleton": skel, "joint_names": names, "rate": hz, "notes": notes,
        "targets": targets,
    }}


__all__ = ["DEFAULT_JOINTS", "DPI", "FORMATS", "PANELS", "PlotError", "Rendered", "capture",
           "check_panels", "joint_indices", "output_format", "render"]
