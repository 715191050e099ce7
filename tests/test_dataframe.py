"""``to_dataframe`` / ``from_dataframe``: the layout docs/DATAFRAME.md states, and records back
bit for bit (NaN payloads, -0.0, Lost unknown, receive times unknown), for any records."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import mocapstream
from mocapstream.capture.dataframe import RECV_MONO, RECV_WALL, column_labels
from mocapstream.capture.synthetic import synthetic_frames
from mocapstream.record import FRAME_DTYPE, LOST_UNKNOWN
from mocapstream.skeleton import AXIS_STUDIO, LEGACY

pd = pytest.importorskip("pandas")


def canonical(frames: np.ndarray) -> bytes:
    """The records' field bytes (padding zeroed: numpy's fancy indexing leaves it undefined)."""
    out = np.zeros(len(frames), dtype=FRAME_DTYPE)
    for name in FRAME_DTYPE.names:
        out[name] = frames[name]
    return out.tobytes()


def random_records(seed: int, n: int, nan_share: float) -> np.ndarray:
    """Records of random bytes (any float bits, any Lost), with canonical and payload NaNs, -0.0,
    Lost unknown and receive times unknown sprinkled in."""
    rng = np.random.default_rng(seed)
    raw = np.frombuffer(rng.bytes(n * FRAME_DTYPE.itemsize), dtype=FRAME_DTYPE).copy()
    out = np.zeros(n, dtype=FRAME_DTYPE)
    for name in FRAME_DTYPE.names:
        out[name] = raw[name]
    for name in ("sensor_quat", "joint_posi", "bone_quat"):
        bits = out[name].view(np.uint32)
        pick = rng.random(bits.shape) < nan_share
        bits[pick] = rng.choice(np.array([0x7FC00000, 0xFFC00001, 0x7F800001, 0x80000000],
                                         dtype=np.uint32), size=int(pick.sum()))
    out["lost"][rng.random(out["lost"].shape) < 0.3] = LOST_UNKNOWN
    out["recv_wall_ns"][rng.random(n) < 0.3] = 0
    out["recv_mono_ns"][rng.random(n) < 0.3] = 0
    return out


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 6), nan_share=st.sampled_from([0, 0.2]))
def test_any_records_come_back_bit_for_bit(seed: int, n: int, nan_share: float) -> None:
    frames = random_records(seed, n, nan_share)
    df = mocapstream.to_dataframe(frames)
    assert len(df) == n
    back = mocapstream.from_dataframe(df)
    assert canonical(back) == canonical(frames)


def test_the_layout_is_the_csv_names_in_a_multiindex() -> None:
    frames = synthetic_frames(1, 60, lost_bursts=2)[0]
    frames["lost"][3, :5] = LOST_UNKNOWN
    frames["joint_posi"][7, 9, 0] = np.nan
    frames["recv_wall_ns"][4] = 0
    df = mocapstream.to_dataframe(frames)
    assert df.index.names == ["avatar", "frame", "time"]
    assert df.columns.names == ["segment", "field", "component"]
    assert df.columns.to_list() == column_labels()
    assert df.shape == (60, 1 + 59 * 21)
    i = AXIS_STUDIO.index("RightForeArm")
    col = df[("RightForeArm", "Joint-Posi", "x")]
    assert col.dtype == np.float32
    assert col.to_numpy().tobytes() == frames["joint_posi"][:, i, 0].tobytes()
    assert np.isnan(df.xs(7, level="frame")[(AXIS_STUDIO.names[9], "Joint-Posi", "x")].iloc[0])
    assert df[("RightForeArm", "Bone-Quat", "w")].dtype == np.float32
    lost = df[("Hips", "Sensor-Lost", "")]
    assert str(lost.dtype) == "UInt8"
    assert lost.isna().to_numpy().tolist() == (frames["lost"][:, 0] == LOST_UNKNOWN).tolist()
    assert lost.dropna().isin([0, 1]).all()  # unknown is NA, never 0
    assert int(lost.fillna(0).sum()) == int((frames["lost"][:, 0] == 1).sum())
    time = df.index.get_level_values("time")  # the receive wall clock, in the index
    assert str(time.dtype) == "datetime64[ns, UTC]" and time.isna().sum() == 1
    assert pd.isna(time[4]) and time[0].value == frames["recv_wall_ns"][0]
    assert RECV_WALL not in df.columns and str(df[RECV_MONO].dtype) == "Int64"
    assert df[RECV_MONO].iloc[0] == frames["recv_mono_ns"][0]
    assert df.index.get_level_values("frame").to_numpy().tolist() == frames["frame"].tolist()


def test_several_avatars_are_rows_under_their_avatar() -> None:
    a, b = synthetic_frames(0.5, 60, performers=2)
    frames = np.concatenate([a, b])
    df = mocapstream.to_dataframe(frames)
    one = df.xs(1, level="avatar")
    assert len(one) == len(b)
    assert one[("Head", "Bone-Quat", "w")].to_numpy().tobytes() == \
        b["bone_quat"][:, AXIS_STUDIO.index("Head"), 3].tobytes()
    assert canonical(mocapstream.from_dataframe(df)) == canonical(frames)


def test_negative_zero_and_nan_payloads_survive() -> None:
    frames = synthetic_frames(0.1, 60)[0]
    frames["sensor_gyro"][0, 0, 0] = -0.0
    frames["sensor_gyro"][0, 0, 1:].view(np.uint32)[:] = [0x7FC0BEEF, 0xFFFFFFFF]
    back = mocapstream.from_dataframe(mocapstream.to_dataframe(frames))
    assert back["sensor_gyro"][0, 0].view(np.uint32).tolist() == [0x80000000, 0x7FC0BEEF,
                                                                 0xFFFFFFFF]


def test_legacy_names_and_missing_or_unknown_columns() -> None:
    frames = synthetic_frames(0.1, 60)[0]
    df = mocapstream.to_dataframe(frames, skeleton=LEGACY)
    assert ("Spine3", "Sensor-Lost", "") in df.columns
    assert canonical(mocapstream.from_dataframe(df)) == canonical(frames)  # detected
    part = df.drop(columns=[("Hips", "Joint-Posi", "x"), ("Head", "Sensor-Lost", "")])
    part = part.reset_index("time", drop=True)
    back = mocapstream.from_dataframe(part)
    assert np.isnan(back["joint_posi"][:, 0, 0]).all()
    assert (back["lost"][:, LEGACY.index("Head")] == LOST_UNKNOWN).all()
    assert (back["recv_wall_ns"] == 0).all()
    assert np.array_equal(back["joint_posi"][:, 0, 1], frames["joint_posi"][:, 0, 1])
    bad = df.copy()
    bad[("Tail", "Joint-Posi", "x")] = np.float32(0)
    with pytest.raises(ValueError, match="Tail"):
        mocapstream.from_dataframe(bad)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 8), cut=st.integers(0, 8))
def test_sorted_sliced_and_concatenated_frames_come_back_bit_for_bit(seed: int, n: int,
                                                                     cut: int) -> None:
    frames = random_records(seed, n, 0.2)
    df = mocapstream.to_dataframe(frames)
    order = np.lexsort((frames["recv_wall_ns"], frames["frame"], frames["avatar"]))
    assert canonical(mocapstream.from_dataframe(df.sort_index())) == canonical(frames[order])
    part = df.iloc[cut % n:]
    assert canonical(mocapstream.from_dataframe(part)) == canonical(frames[cut % n:])
    both = pd.concat([df, part])
    assert canonical(mocapstream.from_dataframe(both)) == \
        canonical(np.concatenate([frames, frames[cut % n:]]))
    assert canonical(mocapstream.from_dataframe(df.xs(frames["avatar"][0], level="avatar",
                                                      drop_level=False))) == \
        canonical(frames[frames["avatar"] == frames["avatar"][0]])


def test_the_dataframe_owns_its_data() -> None:
    """A one-record batch too: a receive buffer reused afterwards leaves the DataFrame as it was."""
    for n in (1, 3):
        frames = synthetic_frames(0.1, 60)[0][:n].copy()
        frames["recv_mono_ns"] = frames["recv_wall_ns"] = 5
        df = mocapstream.to_dataframe(frames)
        before = canonical(mocapstream.from_dataframe(df))
        frames["frame"] += 100
        frames["avatar"] = 7
        frames["recv_mono_ns"] = frames["recv_wall_ns"] = 9
        frames["lost"] = 1
        frames["joint_posi"] = 42.0
        assert canonical(mocapstream.from_dataframe(df)) == before
        assert df[("Hips", "Joint-Posi", "x")].iloc[0] != 42.0


def test_the_dataframe_is_not_fragmented() -> None:
    """The floats are one block: reset_index() (an input of from_dataframe) and inserting a
    column raise no PerformanceWarning ("highly fragmented"), which 1240 blocks did."""
    frames = synthetic_frames(0.1, 60, performers=2)[1]
    df = mocapstream.to_dataframe(frames)
    assert df._mgr.nblocks < 100
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        flat = df.reset_index()
        df[("Extra", "Col", "")] = 1.0
    assert canonical(mocapstream.from_dataframe(flat)) == canonical(frames)
    assert df.columns.is_unique and df[("Extra", "Col", "")].eq(1.0).all()


def test_index_levels_as_columns_and_what_is_refused() -> None:
    frames = synthetic_frames(0.1, 60, performers=2)[1]
    frames["recv_wall_ns"][2] = 0
    df = mocapstream.to_dataframe(frames)
    assert canonical(mocapstream.from_dataframe(df.reset_index())) == canonical(frames)
    assert canonical(mocapstream.from_dataframe(df.reset_index("time"))) == canonical(frames)
    renamed = df.rename_axis(index=["performer", "frame", "time"])
    with pytest.raises(ValueError, match="index levels must be named avatar, frame and time"):
        mocapstream.from_dataframe(renamed)
    dup = pd.concat([df, df[[("Hips", "Joint-Posi", "x")]]], axis=1)
    with pytest.raises(ValueError, match=r"duplicate column labels: \('Hips', 'Joint-Posi'"):
        mocapstream.from_dataframe(dup)
    with pytest.raises(TypeError, match="takes a pandas DataFrame, not ndarray"):
        mocapstream.from_dataframe(frames)
    with pytest.raises(TypeError, match="not Series"):
        mocapstream.from_dataframe(df[("Hips", "Joint-Posi", "x")])
    both = df.reset_index("avatar")
    both.index = df.index
    with pytest.raises(ValueError, match="avatar is both an index level and a column"):
        mocapstream.from_dataframe(both)


def test_a_segment_or_field_is_selected_as_a_slice_without_a_warning() -> None:
    import warnings

    frames = synthetic_frames(0.2, 60, performers=1)[0]
    df = mocapstream.to_dataframe(frames)
    assert [c[0] for c in df.columns[:3]] == ["Receive", "Hips", "Hips"]  # the CSV's order
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # pandas' PerformanceWarning: past lexsort depth
        elbow = df[("RightForeArm", "Joint-Posi")]
        arm = df["RightForeArm"]
    assert list(elbow.columns) == ["x", "y", "z"] and arm.shape == (len(frames), 21)
    i = AXIS_STUDIO.index("RightForeArm")
    assert elbow["y"].to_numpy().tobytes() == frames["joint_posi"][:, i, 1].tobytes()


def test_integer_columns_are_checked_never_wrapped_or_truncated() -> None:
    """A flat or reset_index() frame number, avatar, Lost or receive time that a cast would wrap
    or truncate (Avatar -1 -> 4294967295, 2**40 -> 0, Frame-No 0.7 -> 0) is refused by name, as
    are an NA avatar or frame number and a frame number under two names."""
    frames = synthetic_frames(0.1, 60)[0][:2].copy()
    flat = mocapstream.to_dataframe(frames).reset_index()
    flat.columns = ["Avatar" if c[0] == "avatar" else "Frame-No" if c[0] == "frame"
                    else "time" if c[0] == "time" else "-".join(x for x in c if x)
                    if c != RECV_MONO else "Recv-Mono-ns" for c in flat.columns]
    assert canonical(mocapstream.from_dataframe(flat)) == canonical(frames)
    bad: list[tuple[str, object, str]] = [
        ("Avatar", [-1, 0], r"column Avatar holds -1, outside the record's 0\.\.4294967295"),
        ("Avatar", [2**40, 0], r"column Avatar holds 1099511627776, outside"),
        ("Avatar", pd.array([1, None], dtype="Int64"), "column Avatar holds NA at row 1"),
        ("Frame-No", [0.7, 1.2], "column Frame-No is float64, not integers"),
        ("Frame-No", pd.array([None, 1], dtype="Int64"), "column Frame-No holds NA at row 0"),
        ("Frame-No", np.array([2**63, 0], dtype=np.uint64), "column Frame-No holds 9223372036"),
        ("Hips-Sensor-Lost", [256, 0], "column Hips-Sensor-Lost holds 256, outside the record's"),
        ("Hips-Sensor-Lost", [1.5, 0.0], "column Hips-Sensor-Lost is float64"),
        ("Recv-Mono-ns", [1.5, 2.0], "column Recv-Mono-ns is float64, not integers"),
    ]
    for name, values, message in bad:
        df = flat.copy()
        df[name] = values
        with pytest.raises(ValueError, match=message):
            mocapstream.from_dataframe(df)
    both = flat.assign(frame=flat["Frame-No"])
    with pytest.raises(ValueError, match="columns Frame-No and frame are both frame"):
        mocapstream.from_dataframe(both)
    idx = mocapstream.to_dataframe(frames).rename(index={0: 2**40}, level="avatar")
    with pytest.raises(ValueError, match="column index level avatar holds 1099511627776"):
        mocapstream.from_dataframe(idx)
