"""Drawing the reductions of ``plot.bins`` with matplotlib (docs/PLOT.md).

matplotlib is imported inside ``draw`` (``require_extra``): ``import mocapstream.plot`` works
without it. The Figure is a ``matplotlib.figure.Figure`` on an Agg canvas of its own, never
pyplot's global state, so a notebook or a server that makes many figures leaks none.

Every artist that carries data has a ``gid`` naming its panel, so that tests (and users) find
it: ``lost`` (the image), ``trajectories-x|y|z`` (axes; one line per joint, labelled),
``skeleton-<i>`` (3-D axes; lines ``ok``, ``lost``, ``unknown``), ``timing`` and ``timing-gaps``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import require_extra
from ..record import LOST_UNKNOWN
from ..scene.palette import COLOR_LOST, COLOR_MEASURED, COLOR_UNKNOWN
from .bins import Pose, Reductions

#: Colours of Lost unknown, Lost = 1 and measured: the same as Foxglove's figure (scene.palette).
UNKNOWN_COLOUR = COLOR_UNKNOWN
LOST_COLOUR = COLOR_LOST
OK_COLOUR = COLOR_MEASURED
#: Height (inches) of each panel; the figure is ``WIDTH`` inches wide.
WIDTH = 11.0
HEIGHTS = {"lost": 7.5, "trajectories": 4.5, "skeleton": 4.0, "timing": 2.4}


def available(red: Reductions, poses: Sequence[Pose]) -> dict[str, str | None]:
    """Per panel, None when the capture has data for it, else why not (a note)."""
    has_posi = any(np.isfinite(p.joint_posi).any() for p in poses)
    return {
        "lost": None,
        "trajectories": None if red.trajectories.count.any() else
        "no joint positions for the chosen joints",
        "skeleton": None if has_posi else "no joint positions at the chosen times",
        "timing": None if red.timing.timed else
        "no receive times (recv_mono_ns / recv_wall_ns are 0): the timing panel needs a "
        "recording made by mocapstream record",
    }


def snapshot_poses(red: Reductions, targets: Sequence[int]) -> list[Pose]:
    """The frames the skeleton panel draws: those asked for, in the order asked, else the
    middle one."""
    if targets:
        return [red.snapshot.poses[t] for t in targets if t in red.snapshot.poses]
    middle = red.snapshot.middle()
    return [] if middle is None else [middle]


def draw(red: Reductions, *, panels: Sequence[str] | None, title: str, skeleton: Any,
         joint_names: Sequence[str], rate: float | None, notes: Sequence[str] = (),
         targets: Sequence[int] = ()) -> Any:
    """A Figure of the chosen panels (None: those ``available`` says the capture has data for;
    the others are said in a note under the title)."""
    require_extra("matplotlib", "plot", "mocapstream plot")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from .api import PANELS

    poses = snapshot_poses(red, targets)
    why = available(red, poses)
    notes = list(notes)
    if panels is None:
        panels = [p for p in PANELS if why[p] is None]
        notes += [f"{p} left out: {why[p]}" for p in PANELS if why[p] is not None]
    else:  # asked for, drawn empty with its reason: said as well
        notes += [f"{p} is empty: {why[p]}" for p in panels if why[p] is not None]
    fig = Figure(figsize=(WIDTH, sum(HEIGHTS[p] for p in panels) + 0.8), layout="constrained")
    FigureCanvasAgg(fig)
    fig.mocapstream_panels = tuple(panels)  # what was drawn, and why the rest was not
    fig.mocapstream_notes = tuple(notes)
    fig.suptitle(title + "".join(f"\n{n}" for n in notes), fontsize=10)
    grid = fig.add_gridspec(len(panels), 1, height_ratios=[HEIGHTS[p] for p in panels])
    unit = "s from the first frame" if rate else "frame position (no rate)"
    for panel, spec in zip(panels, grid, strict=True):
        if panel == "lost":
            _lost(fig, spec, red, skeleton, rate, unit)
        elif panel == "trajectories":
            _trajectories(fig, spec, red, joint_names, rate, unit, why[panel])
        elif panel == "skeleton":
            _skeleton(fig, spec, poses, skeleton, rate, why[panel])
        else:
            _timing(fig, spec, red, why[panel])
    return fig


def _time(position: Any, rate: float | None) -> Any:
    """Seconds from the first frame of a frame position (the position itself without a rate)."""
    return position / rate if rate else position


def _empty(ax: Any, why: str) -> None:
    ax.text(0.5, 0.5, why, ha="center", va="center", transform=ax.transAxes, fontsize=9)
    ax.set_axis_off()


def _lost(fig: Any, spec: Any, red: Reductions, skeleton: Any, rate: float | None,
          unit: str) -> None:
    import matplotlib
    from matplotlib.patches import Patch

    lm = red.lost
    ax = fig.add_subplot(spec)
    ax.set_gid("lost")
    cmap = matplotlib.colormaps["Reds"].with_extremes(bad=UNKNOWN_COLOUR)
    image = np.ma.masked_invalid(lm.fractions().T)  # segments by columns
    # frame k centred on its time; every column as wide as the frames it can hold, so the
    # last one, when partly filled, reaches past the last frame instead of squeezing them all
    x0, x1 = _time(-0.5, rate), _time(lm.columns * lm.width - 0.5, rate)
    im = ax.imshow(image, aspect="auto", interpolation="nearest", cmap=cmap, vmin=0.0,
                   vmax=1.0, extent=(x0, x1, lm.segments - 0.5, -0.5))
    im.set_gid("lost")
    pct = lm.percent()
    ax.set_yticks(range(lm.segments))
    ax.set_yticklabels([f"{n} {'unknown' if np.isnan(p) else f'{p:.1f}%'}"
                        for n, p in zip(skeleton.names, pct, strict=True)], fontsize=5)
    ax.set_xlabel(unit)
    per = "1 frame" if lm.width == 1 else f"{lm.width} frames"
    ax.set_title(f"Lost per segment (% of the frames whose Lost is known); a column is {per}",
                 fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.03, pad=0.01, label="fraction of the column's frames "
                 "with Lost = 1")
    ax.legend(handles=[Patch(facecolor=cmap(1.0), label="Lost = 1"),
                       Patch(facecolor=UNKNOWN_COLOUR, label="Lost unknown")],
              loc="lower right", bbox_to_anchor=(1.0, 1.0), ncols=2, fontsize=7, frameon=False)


def _trajectories(fig: Any, spec: Any, red: Reductions, names: Sequence[str], rate: float | None,
                  unit: str, why: str | None) -> None:
    tr = red.trajectories
    sub = spec.subgridspec(3, 1, hspace=0.05)
    x = _time(tr.centres(), rate)
    mean = tr.mean()
    first = None
    for c, axis in enumerate("xyz"):
        ax = fig.add_subplot(sub[c], sharex=first)
        first = first or ax
        ax.set_gid(f"trajectories-{axis}")
        if why is not None:
            _empty(ax, why)
            continue
        for j, name in enumerate(names):
            (line,) = ax.plot(x, mean[:, j, c], lw=0.9, label=name)
            if tr.width > 1:
                n = tr.columns
                ax.fill_between(x, tr.low[:n, j, c], tr.high[:n, j, c], alpha=0.2, lw=0,
                                color=line.get_color())
        ax.set_ylabel(f"{axis} (m)", fontsize=8)
        ax.tick_params(labelsize=7)
        if c < 2:
            ax.tick_params(labelbottom=False)
        if c == 0:
            how = ("every frame" if tr.width == 1
                   else f"mean of {tr.width} frames a point, band: lowest to highest")
            ax.set_title(f"Joint positions (joint_posi, world Y up); {how}", fontsize=9)
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
        if c == 2:
            ax.set_xlabel(unit)


def bone_lines(pose: Pose, parents: np.ndarray) -> dict[str, np.ndarray]:
    """(points, 3) world positions of the bones by the Lost of the segment each belongs to
    (``ok``, ``lost``, ``unknown``): parent joint, child joint, NaN (a break) for each. The line
    from a segment's parent joint to its joint is the parent segment's bone (RightArm's joint
    to RightForeArm's: shoulder to elbow, the upper arm), as in Foxglove's figure."""
    out = {}
    child = np.arange(len(parents))[parents >= 0]
    for key, mask in _by_lost(pose.lost[parents[child]]).items():
        c = child[mask]
        pts = np.full((len(c), 3, 3), np.nan)
        pts[:, 0] = pose.joint_posi[parents[c]]
        pts[:, 1] = pose.joint_posi[c]
        out[key] = pts.reshape(-1, 3)
    return out


def _by_lost(lost: np.ndarray) -> dict[str, np.ndarray]:
    return {"ok": (lost != 1) & (lost != LOST_UNKNOWN), "lost": lost == 1,
            "unknown": lost == LOST_UNKNOWN}


def _skeleton(fig: Any, spec: Any, poses: Sequence[Pose], skeleton: Any, rate: float | None,
              why: str | None) -> None:
    from matplotlib.ticker import MaxNLocator

    if why is not None:
        _empty(fig.add_subplot(spec), why)
        return
    parents = skeleton.parent_array(bvh=True)
    sub = spec.subgridspec(1, len(poses))
    colours = {"ok": OK_COLOUR, "lost": LOST_COLOUR, "unknown": UNKNOWN_COLOUR}
    words = {"ok": "Lost 0", "lost": "Lost = 1", "unknown": "Lost unknown"}
    for i, pose in enumerate(poses):
        ax = fig.add_subplot(sub[i], projection="3d")
        ax.set_gid(f"skeleton-{i}")
        for key, pts in bone_lines(pose, parents).items():
            if len(pts):  # world (x, y, z), Y up -> plot (z, x, y): upright, a rotation
                (line,) = ax.plot(pts[:, 2], pts[:, 0], pts[:, 1], color=colours[key], lw=1.5,
                                  label=words[key])
                line.set_gid(key)
        j = pose.joint_posi.astype(np.float64)
        for key, mask in _by_lost(pose.lost).items():  # every joint by its own segment's Lost
            if mask.any():
                (dots,) = ax.plot(j[mask, 2], j[mask, 0], j[mask, 1], linestyle="", marker="o",
                                  markersize=2.5, color=colours[key])
                dots.set_gid(f"joints-{key}")
        p = pose.joint_posi[np.isfinite(pose.joint_posi).all(axis=1)].astype(np.float64)
        if not len(p):  # this frame has no positions (another one has)
            p = np.zeros((1, 3))
        lo, hi = p.min(axis=0), p.max(axis=0)
        half = max(float((hi - lo).max()) / 2, 0.1)
        mid = (lo + hi) / 2
        ax.set_xlim(mid[2] - half, mid[2] + half)
        ax.set_ylim(mid[0] - half, mid[0] + half)
        ax.set_zlim(mid[1] - half, mid[1] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=10, azim=-30)
        ax.set_xlabel("z (m)", fontsize=7)
        ax.set_ylabel("x (m)", fontsize=7)
        ax.set_zlabel("y, up (m)", fontsize=7)
        ax.tick_params(labelsize=6)
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            axis.set_major_locator(MaxNLocator(4))
        at = f"{_time(pose.position, rate):.3f} s" if rate else f"position {pose.position}"
        ax.set_title(f"{at} (frame {pose.frame})", fontsize=9)
        if i == 0:
            ax.legend(fontsize=7, loc="upper left", frameon=False)


def _timing(fig: Any, spec: Any, red: Reductions, why: str | None) -> None:
    ax = fig.add_subplot(spec)
    ax.set_gid("timing")
    tm = red.timing
    if why is not None:
        _empty(ax, why)
        return
    width = tm.width_ns / 1e9
    start = tm.seconds()
    (line,) = ax.plot(start + width / 2, tm.rate(), color="#1f77b4", lw=1.0,
                      label="frames/s received")
    line.set_gid("timing")
    ax.set_ylabel("frames/s", fontsize=8)
    ax.set_ylim(bottom=0)
    gaps = ax.twinx()
    gaps.set_gid("timing-gaps")
    gaps.bar(start, tm.missing[: tm.columns], width=width, align="edge", color=LOST_COLOUR,
             alpha=0.5, label="frames missing (gaps)")
    gaps.set_ylabel("frames missing", fontsize=8)
    gaps.set_ylim(bottom=0)
    ax.set_xlabel(f"s from the first receive time ({tm.clock})")
    ax.tick_params(labelsize=7)
    gaps.tick_params(labelsize=7)
    ax.set_title(f"Receive rate and gaps; bins of {width:g} s; {tm.numbers.gaps} frames missing "
                 f"in all", fontsize=9)
    ax.legend(handles=[line, *gaps.containers[:1]], fontsize=7, loc="lower right",
              bbox_to_anchor=(1.0, 1.0), ncols=2, frameon=False)


__all__ = ["HEIGHTS", "LOST_COLOUR", "OK_COLOUR", "UNKNOWN_COLOUR", "available", "bone_lines",
           "draw", "snapshot_poses"]
