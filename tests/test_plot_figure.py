"""``mocapstream.plot.capture``: what each panel draws is the capture's data (docs/PLOT.md): the
Lost map's cells and percentages, the trajectories' lines, the snapshot's bones, the timing
panel's rates and gaps; for CSV, MCAP (several avatars) and BVH input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import mocapstream
from mocapstream.plot import PlotError, capture
from mocapstream.plot.figure import LOST_COLOUR, OK_COLOUR, UNKNOWN_COLOUR
from mocapstream.record import LOST_UNKNOWN, lost_rate
from mocapstream.skeleton import AXIS_STUDIO
from mocapstream.synth import generate

from .test_bvh_file import write_bvh, zxy_with_positions

REPO = Path(__file__).resolve().parents[1]
LOST_FIXTURE = REPO / "fixtures" / "walk-240hz-lost.csv.gz"


def by_gid(fig, gid: str):
    found = [a for a in fig.axes if a.get_gid() == gid]
    assert len(found) == 1, [a.get_gid() for a in fig.axes]
    return found[0]


def gids(fig) -> list[str]:
    return [a.get_gid() for a in fig.axes if a.get_gid()]


def write_csv(tmp_path: Path, frames: np.ndarray, name: str = "take-60hz.csv") -> Path:
    with mocapstream.create_capture(tmp_path / name) as sink:
        sink.write(frames)
    return tmp_path / name


def timed(frames: np.ndarray, rate: float, start_ns: int = 10**12) -> np.ndarray:
    frames = frames.copy()
    frames["recv_mono_ns"] = start_ns + np.round((frames["frame"] - frames["frame"][0])
                                                 * 1e9 / rate).astype(np.int64)
    frames["recv_wall_ns"] = 1_700_000_000 * 10**9 + frames["recv_mono_ns"]
    return frames


def test_the_lost_map_is_the_binned_lost_fractions(tmp_path: Path) -> None:
    f = generate(5000, 240.0, seed=5, bursts_per_s=4.0)  # more frames than bins: merged
    path = write_csv(tmp_path, f, "long-240hz.csv.gz")
    fig = capture(path, panels="lost", max_bins=1000)
    ax = by_gid(fig, "lost")
    (im,) = ax.get_images()
    w = 8  # 5000 frames in 1000 bins of 4 do not fit; of 8 they do
    want = np.array([(f["lost"][i:i + w] == 1).mean(axis=0) for i in range(0, 5000, w)]).T
    got = im.get_array()
    assert got.shape == (59, 625) and not np.ma.getmaskarray(got).any()
    assert np.array_equal(np.ma.getdata(got), want)
    assert (want > 0).any() and (want == 1).any()  # bursts, some as long as a column
    labels = [t.get_text() for t in ax.get_yticklabels()]
    pct = 100 * lost_rate(f)
    assert labels == [f"{n} {p:.1f}%" for n, p in zip(AXIS_STUDIO.names, pct, strict=True)]
    assert "8 frames" in ax.get_title()
    x0, x1, _, _ = im.get_extent()
    assert (x0, x1) == pytest.approx((-0.5 / 240, 4999.5 / 240))


def test_a_partly_filled_last_column_does_not_squeeze_the_others(tmp_path: Path) -> None:
    """1001 frames in columns of 2: the last holds one frame; a burst at frames 900-999 is
    drawn from frame 900's time, not shifted left."""
    f = generate(1001, 100.0, seed=5, lost_bursts=False)
    f["lost"][:] = 0
    f["lost"][900:1000, 0] = 1
    path = write_csv(tmp_path, f, "partial-100hz.csv.gz")
    (im,) = by_gid(capture(path, panels="lost", max_bins=1000), "lost").get_images()
    x0, x1, _, _ = im.get_extent()
    got = np.ma.getdata(im.get_array())
    assert got.shape == (59, 501)
    column_s = (x1 - x0) / got.shape[1]
    assert column_s == pytest.approx(0.02)  # two frames at 100 Hz, every column
    first_lost = int(np.flatnonzero(got[0] == 1)[0])
    assert x0 + first_lost * column_s == pytest.approx(899.5 / 100)  # frame 900's left edge


def test_the_bundled_capture_shows_its_lost_bursts_and_per_segment_percentages() -> None:
    with mocapstream.open_capture(LOST_FIXTURE) as cap:
        f = np.concatenate(list(cap.frames()))
    fig = capture(LOST_FIXTURE)
    assert gids(fig) == ["lost", "trajectories-x", "trajectories-y", "trajectories-z",
                         "skeleton-0"]  # no receive times: no timing panel
    assert "timing left out: no receive times" in fig._suptitle.get_text()
    asked = capture(LOST_FIXTURE, panels="timing")  # asked for: drawn empty, and said
    assert asked.mocapstream_notes == (
        "timing is empty: no receive times (recv_mono_ns / recv_wall_ns are 0): the timing "
        "panel needs a recording made by mocapstream record",)
    ax = by_gid(fig, "lost")
    assert np.array_equal(np.ma.getdata(ax.get_images()[0].get_array()), f["lost"].T.astype(float))
    head = [t.get_text() for t in ax.get_yticklabels()][AXIS_STUDIO.index("Head")]
    assert head == f"Head {100 * lost_rate(f)[12]:.1f}%" == "Head 31.9%"


def test_trajectories_are_the_joint_positions_of_a_short_capture(tmp_path: Path) -> None:
    f = generate(300, 60.0, seed=6)
    path = write_csv(tmp_path, f)
    fig = capture(path, joints="Hips,RightHand,LeftFoot", panels=["trajectories"])
    for c, axis in enumerate("xyz"):
        ax = by_gid(fig, f"trajectories-{axis}")
        lines = ax.get_lines()
        assert [ln.get_label() for ln in lines] == ["Hips", "RightHand", "LeftFoot"]
        for line, joint in zip(lines, ("Hips", "RightHand", "LeftFoot"), strict=True):
            x, y = line.get_data()
            assert np.array_equal(x, np.arange(300) / 60.0)
            assert np.array_equal(y, f["joint_posi"][:, AXIS_STUDIO.index(joint), c]
                                  .astype(np.float64))
        assert not ax.collections  # no min-max band: every frame is a point


def test_a_long_capture_draws_bin_means_with_a_band(tmp_path: Path) -> None:
    f = generate(3000, 60.0, seed=7)
    path = write_csv(tmp_path, f)
    fig = capture(path, panels="trajectories", joints=["RightHand"], max_bins=100)
    (line,) = by_gid(fig, "trajectories-y").get_lines()
    y = f["joint_posi"][:, 16, 1].astype(np.float64)
    w = 32  # 3000 frames: 100 bins of 32
    assert np.allclose(line.get_ydata(), [y[i:i + w].mean() for i in range(0, 3000, w)])
    assert len(line.get_ydata()) == 94
    assert len(by_gid(fig, "trajectories-y").collections) == 1


def bones(fig, gid: str) -> dict[str, np.ndarray]:
    ax = by_gid(fig, gid)
    out = {}
    for line in ax.get_lines():
        x, y, z = line.get_data_3d()
        out[line.get_gid()] = (np.column_stack([y, z, x]), line.get_color())  # back to x, y, z
    return out


def test_the_snapshot_draws_the_bones_at_the_chosen_times(tmp_path: Path) -> None:
    f = generate(600, 60.0, seed=8, bursts_per_s=3.0)
    k = int(np.flatnonzero((f["lost"][:, 1:] == 1).any(axis=1))[0])  # a bone with Lost = 1
    path = write_csv(tmp_path, f)
    fig = capture(path, panels="skeleton", at=[k / 60.0, 2.0])
    parents = AXIS_STUDIO.parent_array(bvh=True)
    for gid, frame in (("skeleton-0", k), ("skeleton-1", 120)):
        drawn = bones(fig, gid)
        lost = f["lost"][frame]
        p = f["joint_posi"][frame].astype(np.float64)
        for key, colour, mask in (("ok", OK_COLOUR, lost == 0), ("lost", LOST_COLOUR, lost == 1)):
            children = [c for c in range(1, 59) if mask[parents[c]]]  # the parent's bone
            if not children:
                assert key not in drawn
                continue
            pts, got_colour = drawn[key]
            want = np.stack([np.stack([p[parents[c]], p[c], [np.nan] * 3]) for c in children])
            assert np.array_equal(pts, want.reshape(-1, 3), equal_nan=True), (gid, key)
            assert got_colour == colour
        assert "unknown" not in drawn
        for key, colour, mask in (("ok", OK_COLOUR, lost == 0), ("lost", LOST_COLOUR, lost == 1)):
            if mask.any():  # each joint in its own segment's Lost colour
                pts, got_colour = drawn[f"joints-{key}"]
                assert np.array_equal(pts, p[mask]) and got_colour == colour, (gid, key)
        title = by_gid(fig, gid).get_title()
        assert f"(frame {frame})" in title and f"{frame / 60:.3f} s" in title
    assert "lost" in bones(fig, "skeleton-0")


def test_the_default_snapshot_is_the_middle_and_the_figure_stands_upright(tmp_path) -> None:
    f = generate(241, 60.0, seed=9)
    fig = capture(write_csv(tmp_path, f), panels="skeleton")
    ax = by_gid(fig, "skeleton-0")
    assert "(frame 120)" in ax.get_title()
    assert ax.get_zlabel().startswith("y")  # world Y is the plot's vertical axis
    pts = bones(fig, "skeleton-0")["ok"][0]
    head, foot = AXIS_STUDIO.index("Head"), AXIS_STUDIO.index("LeftFoot")
    assert np.isclose(pts[:, 1], f["joint_posi"][120, head, 1]).any()
    assert f["joint_posi"][120, head, 1] > f["joint_posi"][120, foot, 1] + 1.0


def test_timing_counts_rates_and_gaps_from_receive_times(tmp_path: Path) -> None:
    f = timed(generate(600, 60.0, seed=10), 60.0)
    keep = np.ones(600, bool)
    keep[300:330] = False  # frames 300..329 never arrived: 0.5 s without frames
    path = tmp_path / "rec.mcap"
    with mocapstream.create_capture(path) as sink:
        sink.write(f[keep])
    fig = capture(path)
    assert gids(fig)[-2:] == ["timing", "timing-gaps"]
    (line,) = by_gid(fig, "timing").get_lines()
    x, rate = line.get_data()
    assert np.allclose(x, np.arange(100) * 0.1 + 0.05)
    want = np.full(100, 60.0)
    want[50:55] = 0.0
    assert np.allclose(rate, want)
    heights = [b.get_height() for b in by_gid(fig, "timing-gaps").patches]
    assert len(heights) == 100 and heights[55] == 30 and sum(heights) == 30
    assert "30 frames missing" in by_gid(fig, "timing").get_title()


def test_timing_asked_for_without_receive_times_says_so(tmp_path: Path) -> None:
    fig = capture(write_csv(tmp_path, generate(60, 60.0)), panels="timing")
    ax = by_gid(fig, "timing")
    assert not ax.get_lines() and "no receive times" in ax.texts[0].get_text()


def test_bvh_input_has_lost_unknown_everywhere(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    values = rng.uniform(-30, 30, (50, 59 * 6)).round(3).astype(np.float32)
    path = write_bvh(tmp_path / "take.bvh", AXIS_STUDIO, zxy_with_positions, values,
                     frame_time=0.01)
    with mocapstream.open_capture(path) as cap:
        f = np.concatenate(list(cap.frames()))
    assert (f["lost"] == LOST_UNKNOWN).all()
    fig = capture(path, joints="Hips,Head")
    im = by_gid(fig, "lost").get_images()[0]
    assert np.ma.getmaskarray(im.get_array()).all()  # every cell: unknown
    assert im.get_cmap().get_bad() == pytest.approx((*_rgb(UNKNOWN_COLOUR), 1.0))
    labels = [t.get_text() for t in by_gid(fig, "lost").get_yticklabels()]
    assert labels == [f"{n} unknown" for n in AXIS_STUDIO.names]
    legend = [t.get_text() for t in by_gid(fig, "lost").get_legend().get_texts()]
    assert "Lost unknown" in legend
    (_hips, head) = by_gid(fig, "trajectories-z").get_lines()
    assert np.array_equal(head.get_xdata(), np.arange(50) / 100.0)
    assert np.array_equal(head.get_ydata(), f["joint_posi"][:, 12, 2].astype(np.float64))
    drawn = bones(fig, "skeleton-0")
    assert set(drawn) == {"unknown", "joints-unknown"} and drawn["unknown"][1] == UNKNOWN_COLOUR
    assert "100 Hz (BVH Frame Time)" in fig._suptitle.get_text()


def _rgb(colour: str) -> tuple[float, float, float]:
    from matplotlib.colors import to_rgb

    return to_rgb(colour)


def test_an_avatar_of_a_recording_is_chosen_and_named(tmp_path: Path) -> None:
    a, b = generate(120, 60.0, seed=1), generate(90, 60.0, seed=2, avatar=3)
    path = tmp_path / "two.mcap"
    with mocapstream.create_capture(path) as sink:
        sink.write(np.concatenate([a, b]))
    fig = capture(path, panels="trajectories")
    assert "avatar 0," in fig._suptitle.get_text() and "120 frames" in fig._suptitle.get_text()
    fig = capture(path, panels="trajectories", avatar=3, joints="Hips")
    assert "avatar 3," in fig._suptitle.get_text() and "90 frames" in fig._suptitle.get_text()
    (line,) = by_gid(fig, "trajectories-x").get_lines()
    assert np.array_equal(line.get_ydata(), b["joint_posi"][:, 0, 0].astype(np.float64))
    with pytest.raises(PlotError, match="holds avatars 0, 3") as err:
        capture(path, avatar=1)
    assert err.value.option == "avatar"


def test_requests_the_capture_cannot_meet_name_the_choices(tmp_path: Path) -> None:
    path = write_csv(tmp_path, generate(60, 60.0))
    with pytest.raises(PlotError, match="choose from lost,trajectories,skeleton,timing"):
        capture(path, panels="lost,pie")
    with pytest.raises(PlotError, match="choose from Hips,RightUpLeg,") as err:
        capture(path, joints="Hips,Tail")
    assert err.value.option == "joints" and "'Tail'" in str(err.value)
    with pytest.raises(PlotError, match=r"2 s is past the end .* at 0\.983333 s") as err:
        capture(path, at=[0.5, 2.0])
    assert err.value.option == "at"
    with pytest.raises(PlotError, match=r"unknown image format '\.jpg'"):
        capture(path, out=tmp_path / "x.jpg")
    assert not (tmp_path / "x.jpg").exists()


def test_without_a_rate_time_is_the_frame_position(tmp_path: Path) -> None:
    f = generate(40, 60.0, seed=4)
    path = write_csv(tmp_path, f, "take.csv")  # no rate in the name, no receive times
    fig = capture(path, panels="trajectories,skeleton", joints="Hips", at=10)
    (line,) = by_gid(fig, "trajectories-x").get_lines()
    assert np.array_equal(line.get_xdata(), np.arange(40.0))
    assert "(frame 10)" in by_gid(fig, "skeleton-0").get_title()
    assert "states no rate" in fig._suptitle.get_text()
    fig = capture(path, panels="trajectories", joints="Hips", rate=20.0)
    (line,) = by_gid(fig, "trajectories-x").get_lines()
    assert np.array_equal(line.get_xdata(), np.arange(40) / 20.0)


def test_no_pyplot_state_and_the_figure_saves_itself(tmp_path: Path) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    path = write_csv(tmp_path, generate(30, 60.0))
    out = tmp_path / "x.png"
    fig = capture(path, out=out, dpi=50)
    assert plt.get_fignums() == []
    assert isinstance(fig.canvas, FigureCanvasAgg)
    assert out.read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
    with pytest.raises(FileExistsError):
        capture(path, out=out)
    capture(path, out=out, overwrite=True, panels="lost")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take-60hz.csv", "x.png"]


def test_a_frame_without_positions_and_a_rate_that_cannot_be(tmp_path: Path) -> None:
    f = generate(20, 60.0)
    f["joint_posi"][10] = np.nan  # a frame that says no position: its snapshot is empty
    path = write_csv(tmp_path, f)
    fig = capture(path, panels="skeleton", at=[10 / 60, 5 / 60])
    drawn = bones(fig, "skeleton-0")
    lines = [pts for key, (pts, _) in drawn.items() if not key.startswith("joints")]
    assert sum(len(p) for p in lines) == 58 * 3
    assert all(np.isnan(pts).all() for pts, _ in drawn.values())
    assert not np.isnan(bones(fig, "skeleton-1")["ok"][0]).all()
    for rate in (0.0, -60.0, float("nan")):
        with pytest.raises(PlotError, match="positive") as err:
            capture(path, rate=rate)
        assert err.value.option == "rate"
