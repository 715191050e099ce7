from __future__ import annotations

import numpy as np

import mocapstream
from mocapstream.record import (
    FLOAT_FIELDS,
    FLOATS_PER_SEGMENT,
    FRAME_DTYPE,
    LOST_UNKNOWN,
    as_frames,
    concat,
    empty_frames,
    lost_rate,
    segment,
)


def test_dtype_layout() -> None:
    assert mocapstream.FRAME_DTYPE is FRAME_DTYPE
    assert FLOATS_PER_SEGMENT == 20
    assert FRAME_DTYPE["lost"].shape == (59,) and FRAME_DTYPE["lost"].base == np.uint8
    shapes = {name: FRAME_DTYPE[name].shape for name in FLOAT_FIELDS}
    assert shapes == {
        "sensor_quat": (59, 4),
        "sensor_gyro": (59, 3),
        "sensor_acce": (59, 3),
        "joint_velo": (59, 3),
        "joint_posi": (59, 3),
        "bone_quat": (59, 4),
    }
    assert all(FRAME_DTYPE[name].base == np.float32 for name in FLOAT_FIELDS)
    # Aligned: every float field starts on a 4-byte boundary, every int64 on 8.
    assert all(FRAME_DTYPE.fields[n][1] % 4 == 0 for n in FLOAT_FIELDS)
    assert FRAME_DTYPE.itemsize % 8 == 0


def test_views_are_views_not_copies() -> None:
    frames = empty_frames(5)
    bq = frames["bone_quat"]
    assert bq.shape == (5, 59, 4)
    bq[2, 15] = (0, 0, 0, 1)
    elbow = segment(frames, "RightForeArm")
    assert elbow["bone_quat"].shape == (5, 4)
    assert elbow["bone_quat"][2].tolist() == [0, 0, 0, 1]
    elbow["joint_posi"][:] = 1.5
    assert np.all(frames["joint_posi"][:, 15] == 1.5)
    assert np.isnan(frames["joint_posi"][:, 14]).all()


def test_empty_frames_are_absent_not_zero() -> None:
    f = empty_frames(3)
    assert (f["lost"] == LOST_UNKNOWN).all()
    assert all(np.isnan(f[name]).all() for name in FLOAT_FIELDS)
    z = empty_frames(2, fill_nan=False)
    assert (z["lost"] == 0).all() and (z["bone_quat"] == 0).all()


def test_as_frames_and_concat() -> None:
    f = empty_frames(4)
    f["frame"] = np.arange(4)
    assert as_frames(f[1])["frame"].tolist() == [1]
    joined = concat([f[:2], f[2:]])
    assert joined["frame"].tolist() == [0, 1, 2, 3]
    assert concat([]).dtype == FRAME_DTYPE


def test_lost_rate_ignores_unknown() -> None:
    f = empty_frames(4, fill_nan=False)
    f["lost"][:, 0] = [1, 0, 1, 0]
    f["lost"][:, 1] = LOST_UNKNOWN
    f["lost"][:, 2] = [1, LOST_UNKNOWN, 0, 0]
    r = lost_rate(f)
    assert r[0] == 0.5
    assert np.isnan(r[1])
    assert abs(r[2] - 1 / 3) < 1e-12
    assert r[3] == 0.0


def test_by_avatar_splits_in_order_of_first_appearance() -> None:
    from mocapstream.record import by_avatar

    f = empty_frames(6)
    f["avatar"] = [3, 1, 3, 0, 1, 3]
    f["frame"] = np.arange(6)
    got = [(a, part["frame"].tolist()) for a, part in by_avatar(f)]
    assert got == [(3, [0, 2, 5]), (1, [1, 4]), (0, [3])]
    one = empty_frames(4)
    one["avatar"] = 2
    [(a, part)] = list(by_avatar(one))
    assert a == 2 and np.shares_memory(part, one)  # one avatar: handed on, not copied
    assert list(by_avatar(empty_frames(0))) == []
