"""The reductions the plots are drawn from (``mocapstream.plot.bins``, docs/PLOT.md): exact for a
capture shorter than the bins, the binned values of a longer one, arrays of one size whatever
the capture's length, and the same result however the capture is cut into batches."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mocapstream.plot.bins import Timing, reduce_frames
from mocapstream.record import LOST_UNKNOWN, empty_frames, lost_rate
from mocapstream.synth import generate

JOINTS = [0, 16, 39]  # Hips, RightHand, LeftHand


def cheap(n: int, seed: int = 0, start: int = 0) -> np.ndarray:
    """Frames with random Lost (0, 1, unknown) and positions (some NaN), quick to make."""
    rng = np.random.default_rng(seed)
    f = empty_frames(n)
    f["frame"] = start + np.arange(n)
    f["lost"] = rng.choice(np.array([0, 1, LOST_UNKNOWN], np.uint8), size=(n, 59),
                           p=[0.8, 0.1, 0.1])
    p = rng.normal(size=(n, 59, 3)).astype(np.float32)
    p[rng.random((n, 59)) < 0.05] = np.nan
    f["joint_posi"] = p
    return f


def batches(frames: np.ndarray, size: int):
    for i in range(0, len(frames), size):
        yield frames[i:i + size]


def binned(values: np.ndarray, width: int, fn) -> np.ndarray:
    return np.array([fn(values[i:i + width]) for i in range(0, len(values), width)])


def test_a_short_capture_is_kept_frame_by_frame() -> None:
    f = generate(300, 60.0, seed=2)
    red = reduce_frames(batches(f, 64), joints=JOINTS)
    assert (red.lost.width, red.lost.columns, red.frames) == (1, 300, 300)
    assert np.array_equal(red.lost.fractions(), f["lost"].astype(np.float64))
    assert np.array_equal(red.lost.percent(), 100 * lost_rate(f))
    assert np.array_equal(red.trajectories.mean(), f["joint_posi"][:, JOINTS].astype(np.float64))
    assert np.array_equal(red.trajectories.centres(), np.arange(300))


def test_a_long_capture_is_binned_by_merging_pairs() -> None:
    f = cheap(5000, seed=1)
    red = reduce_frames(batches(f, 700), joints=JOINTS, max_bins=400)
    w = red.lost.width
    assert w == 16 and red.lost.columns == 313  # 5000 frames: 400 bins of 8 are too few
    lost = f["lost"]
    known = binned(lost != LOST_UNKNOWN, w, lambda b: b.sum(axis=0))
    ones = binned(lost == 1, w, lambda b: b.sum(axis=0))
    with np.errstate(invalid="ignore"):
        want = np.where(known > 0, ones / np.maximum(known, 1), np.nan)
    assert np.array_equal(red.lost.fractions(), want, equal_nan=True)
    assert np.allclose(red.lost.percent(), 100 * lost_rate(f), rtol=1e-12, equal_nan=True)
    p = f["joint_posi"][:, JOINTS].astype(np.float64)
    with np.errstate(invalid="ignore"):
        mean = binned(p, w, lambda b: np.nanmean(b, axis=0))
    assert np.allclose(red.trajectories.mean(), mean, equal_nan=True)
    assert np.array_equal(red.trajectories.low[:313], binned(p, w, lambda b: np.nanmin(b, 0)),
                          equal_nan=True)
    assert np.array_equal(red.trajectories.high[:313], binned(p, w, lambda b: np.nanmax(b, 0)),
                          equal_nan=True)
    centres = binned(np.arange(5000.0), w, np.mean)
    assert np.array_equal(red.trajectories.centres(), centres)


def test_memory_does_not_grow_with_the_capture() -> None:
    """The arrays every panel holds are the same, in number and bytes, for a capture ten times
    longer (both longer than the bins, so that both merged)."""
    def held(n: int) -> tuple[dict[str, int], int]:
        gen = (cheap(1000, seed=i, start=i * 1000) for i in range(n // 1000))
        red = reduce_frames(gen, joints=JOINTS, targets=[5, 2500], max_bins=500)
        assert red.frames == n
        return {k: v.nbytes for k, v in red.arrays().items()}, red.lost.width

    short, w1 = held(3000)
    long, w10 = held(30000)
    assert short == long
    assert (w1, w10) == (8, 64)
    assert sum(short.values()) < 3_000_000


@given(st.lists(st.integers(1, 300), min_size=1, max_size=30), st.integers(1, 20))
def test_the_batches_a_capture_comes_in_do_not_change_it(sizes: list[int], half: int) -> None:
    f = cheap(sum(sizes), seed=len(sizes))
    cuts = np.cumsum([0, *sizes])
    one = reduce_frames([f], joints=JOINTS, targets=[0, len(f) // 2], max_bins=2 * half)
    many = reduce_frames([f[a:b] for a, b in itertools.pairwise(cuts)], joints=JOINTS,
                         targets=[0, len(f) // 2], max_bins=2 * half)
    assert one.lost.width == many.lost.width
    for key, value in one.arrays().items():
        got = many.arrays()[key]
        if key == "trajectories.total":  # sums in another order: float rounding only
            assert np.allclose(got, value, rtol=1e-12)
        else:
            assert np.array_equal(got, value, equal_nan=True), key
    assert one.snapshot.middle().position == many.snapshot.middle().position


def test_the_snapshot_keeps_the_frames_asked_for_and_a_middle() -> None:
    f = cheap(5000, seed=4)
    red = reduce_frames(batches(f, 333), targets=[0, 1234, 4999], max_bins=400)
    assert sorted(red.snapshot.poses) == [0, 1234, 4999]
    for k, pose in red.snapshot.poses.items():
        assert pose.frame == f["frame"][k]
        assert np.array_equal(pose.joint_posi, f["joint_posi"][k], equal_nan=True)
        assert np.array_equal(pose.lost, f["lost"][k])
    mid = red.snapshot.middle()
    w = red.snapshot.width
    assert mid.position == (4999 // 2) // w * w and 2499 - w < mid.position <= 2499
    assert np.array_equal(mid.joint_posi, f["joint_posi"][mid.position], equal_nan=True)
    assert np.array_equal(mid.lost, f["lost"][mid.position])


def timed(n: int, rate: float, *, gap: tuple[int, int] | None = None) -> np.ndarray:
    f = cheap(n)
    f["recv_mono_ns"] = 10**12 + np.round(np.arange(n) * 1e9 / rate).astype(np.int64)
    if gap is not None:
        keep = np.ones(n, bool)
        keep[gap[0]:gap[1]] = False
        f = f[keep]
    return f


def test_timing_counts_frames_and_gaps_per_bin_of_receive_time() -> None:
    f = timed(600, 60.0, gap=(300, 330))  # 10 s at 60 Hz, frames 300..329 never came
    tm = Timing()
    for b in batches(f, 100):
        tm.add(b)
    assert (tm.clock, tm.width_ns, tm.timed, tm.untimed, tm.columns) == (
        "recv_mono_ns", 100_000_000, 570, 0, 100)
    want = np.full(100, 6)
    want[50:55] = 0  # 5.0 .. 5.5 s: nothing received
    assert np.array_equal(tm.counts[:100], want)
    missing = np.zeros(100, np.int64)
    missing[55] = 30  # counted where the gap is seen: frame 330 at 5.5 s
    assert np.array_equal(tm.missing[:100], missing)
    rate = tm.rate()
    assert np.allclose(rate[want > 0], 60.0) and (rate[want == 0] == 0).all()
    assert np.allclose(tm.seconds(), np.arange(100) * 0.1, rtol=0, atol=1e-12)


def test_timing_bins_widen_for_a_long_recording_and_skip_frames_without_times() -> None:
    f = timed(7200, 60.0)  # 120 s: 0.1 s bins would be 1200 of them, more than 500
    f["recv_mono_ns"][:10] = 0  # the first frames without a receive time
    tm = Timing()
    for b in batches(f, 1000):
        tm.add(b)
    assert (tm.width_ns, tm.columns, tm.timed, tm.untimed) == (400_000_000, 300, 7190, 10)
    assert tm.counts[:300].sum() == 7190
    # from the first timed frame (10/60 s): 24 frames a bin, 14 in the last (cut short)
    assert (tm.counts[:299] == 24).all() and tm.counts[299] == 14
    assert np.allclose(tm.rate(), 60.0)  # the last bin over the time it covers
    assert tm.missing.sum() == 0


def test_timing_without_receive_times_holds_nothing() -> None:
    tm = Timing()
    tm.add(cheap(50))
    assert (tm.clock, tm.timed, tm.untimed, tm.columns, len(tm.rate())) == (None, 0, 50, 0, 0)


def test_bins_must_merge_in_pairs() -> None:
    with pytest.raises(ValueError, match="even"):
        reduce_frames([], max_bins=7)
