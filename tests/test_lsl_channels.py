"""The pure parts of the LSL streams: channels (records <-> samples, labels), the clock mapping,
liblsl's config (docs/LSL.md)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mocapstream.lsl import _pylsl
from mocapstream.lsl.channels import FIELDS, Layout, parse_label
from mocapstream.lsl.clock import ClockMap
from mocapstream.record import FLOAT_FIELDS, FRAME_DTYPE, LOST_UNKNOWN
from mocapstream.skeleton import AXIS_STUDIO, LEGACY, N_SEGMENTS


def _frames(draw: st.DrawFn, n: int) -> np.ndarray:
    frames = np.zeros(n, FRAME_DTYPE)
    frames["frame"] = draw(hnp.arrays(np.int64, n, elements=st.integers(-1, (1 << 32) - 1)))
    frames["avatar"] = 0
    frames["lost"] = draw(hnp.arrays(np.uint8, (n, N_SEGMENTS),
                                     elements=st.sampled_from([0, 1, LOST_UNKNOWN])))
    for field in FLOAT_FIELDS:
        shape = frames[field].shape
        frames[field] = draw(hnp.arrays(np.float32, shape, elements=st.floats(
            width=32, allow_nan=True, allow_infinity=True)))
    return frames


@st.composite
def batches(draw: st.DrawFn) -> np.ndarray:
    return _frames(draw, draw(st.integers(0, 5)))


@given(batches())
def test_records_to_samples_and_back_are_the_same_bits(frames: np.ndarray) -> None:
    layout = Layout.select()
    samples = layout.to_samples(frames)
    assert samples.dtype == np.float32 and samples.shape == (len(frames), 59 * 21 + 2)
    # a strided batch takes the per-field path, a contiguous one the one-gather path: the same
    assert layout.to_samples(frames[::2]).tobytes() == samples[::2].tobytes()
    back = layout.to_frames(samples)
    np.testing.assert_array_equal(back["frame"], frames["frame"])
    np.testing.assert_array_equal(back["lost"], frames["lost"])
    for field in FLOAT_FIELDS:  # NaN payloads and -0.0 included: the bits are the same
        assert back[field].view(np.uint32).tobytes() == frames[field].view(np.uint32).tobytes()


@given(batches(), st.sets(st.sampled_from(FIELDS), min_size=1),
       st.sets(st.sampled_from(AXIS_STUDIO.names), min_size=1))
def test_a_subset_carries_its_values_and_leaves_the_rest_nan_and_unknown(
    frames: np.ndarray, fields: set[str], segments: set[str]
) -> None:
    layout = Layout.select(fields, segments)
    back = layout.to_frames(layout.to_samples(frames))
    idx = sorted(AXIS_STUDIO.index(s) for s in segments)
    other = [i for i in range(N_SEGMENTS) if i not in idx]
    np.testing.assert_array_equal(back["frame"], frames["frame"])
    for field in FLOAT_FIELDS:
        if field in fields:
            np.testing.assert_array_equal(back[field][:, idx], frames[field][:, idx])
            assert np.isnan(back[field][:, other]).all()
        else:
            assert np.isnan(back[field]).all()
    if "lost" in fields:
        np.testing.assert_array_equal(back["lost"][:, idx], frames["lost"][:, idx])
    assert (back["lost"][:, other] == LOST_UNKNOWN).all()


def test_the_documented_order_and_labels() -> None:
    layout = Layout.select()
    assert layout.labels[:5] == ("Hips_Lost", "Hips_SensorQuat_X", "Hips_SensorQuat_Y",
                                 "Hips_SensorQuat_Z", "Hips_SensorQuat_W")
    assert layout.labels[21] == "RightUpLeg_Lost"
    assert layout.labels[-2:] == ("FrameNumberHigh", "FrameNumberLow")
    assert layout.labels.index("RightForeArm_JointPosi_X") == 15 * 21 + 1 + 4 + 3 + 3 + 3
    assert len(set(layout.labels)) == len(layout)
    # the order does not depend on the order a subset is given in
    assert Layout.select(["bone_quat", "lost"], ["RightHand", "Hips"]).labels == Layout.select(
        ["lost", "bone_quat"], ["Hips", "RightHand"]).labels
    with pytest.raises(ValueError, match="unknown field"):
        Layout.select(["speed"])
    with pytest.raises(ValueError, match="unknown segment"):
        Layout.select(None, ["Tail"])


def test_frame_numbers_survive_float32_as_two_channels() -> None:
    layout = Layout.select(["lost"], ["Hips"])
    frames = np.zeros(4, FRAME_DTYPE)
    frames["frame"] = [-1, (1 << 24) + 1, (1 << 32) - 1, 123_456_789]
    assert layout.to_frames(layout.to_samples(frames))["frame"].tolist() == frames[
        "frame"].tolist()
    assert float(np.float32((1 << 24) + 1)) != (1 << 24) + 1  # why one channel would not do


def test_a_foreign_stream_maps_by_label_and_its_junk_is_unknown() -> None:
    labels = ["Time", "RightHand_JointPosi_Z", "Hips_Lost", "Foo_Bar_X", "Hips_BoneQuat_Q"]
    layout, cols = Layout.from_labels(labels)
    assert cols == [1, 2] and not layout.has_frame_numbers
    samples = np.array([[9, 0.5, 1], [9, 0.25, 7]], np.float32)
    frames = layout.to_frames(samples[:, cols], avatar=3)
    assert frames["joint_posi"][:, AXIS_STUDIO.index("RightHand"), 2].tolist() == [0.5, 0.25]
    assert frames["lost"][:, 0].tolist() == [1, LOST_UNKNOWN]  # 7 is not a Lost value
    assert (frames["frame"] == -1).all() and (frames["avatar"] == 3).all()
    assert np.isnan(frames["bone_quat"]).all()
    assert parse_label("Spine3_Lost", LEGACY) is not None
    assert parse_label("Spine3_Lost", AXIS_STUDIO) is None


def test_local_clock_is_our_monotonic_clock() -> None:
    pylsl = pytest.importorskip("pylsl")
    # bracketed between two monotonic_ns reads, every time: one clock (docs/LSL.md)
    for _ in range(100):
        a = time.monotonic_ns()
        t = pylsl.local_clock()
        b = time.monotonic_ns()
        assert a / 1e9 <= t <= b / 1e9
    clock = ClockMap.measure(pylsl.local_clock)
    assert clock.same_clock and clock.offset_s == 0.0
    ns = np.array([0, 123_456_789_012_345, time.monotonic_ns()], np.int64)
    assert clock.to_lsl(ns).tolist() == (ns / 1e9).tolist()
    assert clock.to_mono_ns(clock.to_lsl(ns)).tolist() == ns.tolist()


def test_another_clock_is_measured_once_and_said() -> None:
    clock = ClockMap.measure(lambda: time.monotonic() + 1000.0)
    assert not clock.same_clock and clock.offset_s == pytest.approx(1000.0, abs=0.1)
    assert clock.to_lsl(np.array([5_000_000_000]))[0] == pytest.approx(1005.0, abs=0.1)


def test_liblsl_config_keeps_the_labs_settings_and_adds_a_quiet_log(tmp_path, monkeypatch):
    cfg = tmp_path / "lab.cfg"
    cfg.write_text("[multicast]\nResolveScope = machine\n")
    monkeypatch.setenv("LSLAPICFG", str(cfg))
    monkeypatch.chdir(tmp_path)
    assert _pylsl.config_file() == cfg
    content = _pylsl.config_content()
    assert content is not None and content.startswith("[multicast]\nResolveScope = machine\n")
    assert content.endswith(f"[log]\nlevel = {_pylsl.LOG_LEVEL}\n")
    cfg.write_text("[log]\nlevel = 0\n")  # the lab's own log level holds: left alone
    assert _pylsl.config_content() is None


def test_a_remote_publishers_stamps_keep_their_spacing_on_this_clock() -> None:
    """Frames received on another machine, read here in batches with varying delays: every
    stamp keeps its spacing from the others, anchored at the least delayed read."""
    from mocapstream.lsl.clock import RemoteClock

    remote = 5_000_000_000_000 + np.arange(40) * 4_166_667  # 240 Hz on the remote clock
    offset = -3_000_000_000_000  # this machine's clock is 3000 s behind
    delays = [9_000_000, 2_000_000, 30_000_000, 2_500_000]  # read 9, 2, 30, 2.5 ms late
    clock = RemoteClock()
    out = []
    for i, delay in zip(range(0, 40, 10), delays, strict=True):
        batch = remote[i:i + 10]
        out.append(clock.map(batch, int(batch[-1]) + offset + delay))
    got = np.concatenate(out)
    assert (np.diff(got) >= 0).all()
    # from the second batch on, anchored at the 2 ms read: exact spacing, 2 ms late, except
    # its first two frames, which would go back before the first batch's last (held there)
    want = remote + offset + 2_000_000
    assert np.array_equal(got[12:], want[12:])
    assert np.array_equal(got[10:12], np.maximum(want[10:12], got[9]))
    # the first batch (anchored at 9 ms, before a better read came) is not moved back
    assert np.array_equal(got[:10] - (remote[:10] + offset), np.full(10, 9_000_000))
    assert clock.anchors == 1
    # the publisher restarts on another machine: its clock jumps; anchored anew, never ahead
    jumped = remote[:5] - 4_000_000_000_000
    read = int(got[-1]) + 50_000_000
    again = clock.map(jumped, read)
    assert clock.anchors == 2 and (again <= read).all() and (np.diff(again) >= 0).all()
    assert np.array_equal(np.diff(again), np.diff(jumped))
    # a frame without a remote stamp gets the read time
    assert clock.map(np.array([0]), read + 10)[0] == read + 10
