"""The synthetic captures obey the physics they claim (see mocapstream.synth's module doc).

Derivative checks compare the record with finite differences of the record itself, so their
tolerances are the stencils' truncation error at the frame rate plus float32 rounding; they are
set at about three times the largest error seen over several seeds (numbers in the comments).
Sensor checks skip Lost frames: their values are interpolated, not physical, and are checked
against the interpolation instead.
"""

from __future__ import annotations

import gzip
import importlib.util

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream import quat, synth
from mocapstream.record import FLOAT_FIELDS, FRAME_DTYPE
from mocapstream.skeleton import AXIS_STUDIO, LEGACY

from .conftest import REPO

SOURCES = synth.sensor_sources()
SENSORS = synth.sensor_segments()

# Largest errors seen over 150 random seeds and start frames (60 Hz, 240 frames / 240 Hz, 480
# frames); the limits are a bit over twice those. At 240 Hz the float32 rounding of positions a
# few metres from the origin dominates (the generator's own derivatives are exact to ~1e-8).
#   velocity, 5-point stencil:            3.3e-3 / 8.4e-5 m/s      (|v| up to 5 m/s)
#   gyro, mean rate vs trapezoid:         5.1e-2 / 3.2e-3 rad/s    (|w| up to 7.6 rad/s)
#   acceleration, 5-point / 3-point:      4.7e-2 / 6.5e-2 m/s^2    (|a| up to 34 m/s^2)
#   bone length spread 9.5e-7 m, mounting rotation spread 1.3e-7 (float32 rounding).
TOLERANCES = {
    60.0: {"velocity": 8e-3, "gyro": 0.12, "acce": 0.1},
    240.0: {"velocity": 2.5e-4, "gyro": 8e-3, "acce": 0.15},
}


def lost_runs(lost: np.ndarray) -> list[tuple[int, int]]:
    """(first, end) of each run of Lost = 1 in one segment's column, end exclusive."""
    edges = np.diff(np.concatenate(([0], (lost == 1).astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()
    return list(zip(starts, ends, strict=True))


def velocity_error(frames: np.ndarray, rate: float) -> float:
    p = frames["joint_posi"].astype(np.float64)
    v = frames["joint_velo"].astype(np.float64)
    dpdt = (-p[4:] + 8 * p[3:-1] - 8 * p[1:-3] + p[:-4]) * (rate / 12)
    return float(np.abs(dpdt - v[2:-2]).max())


def gyro_error(frames: np.ndarray, rate: float) -> float:
    """Mean body rate from one sensor_quat to the next against the mean of the two gyro readings."""
    q = frames["sensor_quat"][:, SENSORS].astype(np.float64)
    g = frames["sensor_gyro"][:, SENSORS].astype(np.float64)
    good = frames["lost"][:, SENSORS] == 0
    mean_rate = quat.angular_velocity(q[:-1], q[1:], 1.0 / rate)
    err = np.abs(mean_rate - 0.5 * (g[:-1] + g[1:]))
    return float(err[good[:-1] & good[1:]].max())


def acce_error(frames: np.ndarray, rate: float) -> float:
    """Specific force in the sensor frame against R^T (p_ddot - g) of the sensor's joint."""
    p = frames["joint_posi"][:, SENSORS].astype(np.float64)
    q = frames["sensor_quat"][:, SENSORS].astype(np.float64)
    a = frames["sensor_acce"][:, SENSORS].astype(np.float64)
    good = frames["lost"][:, SENSORS] == 0
    if rate < 120:  # float32 rounding is small next to the truncation error: higher order
        p_ddot = (-p[4:] + 16 * p[3:-1] - 30 * p[2:-2] + 16 * p[1:-3] - p[:-4]) * (rate**2 / 12)
        k = 2
    else:
        p_ddot = (p[2:] - 2 * p[1:-1] + p[:-2]) * rate**2
        k = 1
    expected = quat.rotate(quat.conjugate(q[k:-k]), p_ddot - synth.GRAVITY)
    return float(np.abs(expected - a[k:-k])[good[k:-k]].max())


def mount_spread(frames: np.ndarray) -> float:
    """sensor_quat = bone_quat * m with m fixed per sensor: largest deviation of m over time."""
    bone = frames["bone_quat"][:, SENSORS].astype(np.float64)
    sensor = frames["sensor_quat"][:, SENSORS].astype(np.float64)
    mount = quat.canonical(quat.multiply(quat.conjugate(bone), sensor))
    good = frames["lost"][:, SENSORS] == 0
    first = np.array([mount[np.flatnonzero(good[:, j])[0], j] for j in range(len(SENSORS))])
    dev = np.abs(mount - first[None])
    return float(dev[good].max())


def bone_length_spread(frames: np.ndarray, skeleton=AXIS_STUDIO) -> float:
    parents = skeleton.parent_array()
    p = frames["joint_posi"].astype(np.float64)
    length = np.linalg.norm(p[:, 1:] - p[:, parents[1:]], axis=-1)
    return float((length.max(axis=0) - length.min(axis=0)).max())


def check_physics(frames: np.ndarray, rate: float) -> dict[str, float]:
    errors = {
        "velocity": velocity_error(frames, rate),
        "gyro": gyro_error(frames, rate),
        "acce": acce_error(frames, rate),
    }
    print(f"{rate:g} Hz max errors: " + ", ".join(f"{k} {v:.3g}" for k, v in errors.items()))
    for name, limit in TOLERANCES[rate].items():
        assert errors[name] < limit, (name, errors[name], limit)
    for field in ("bone_quat", "sensor_quat"):
        norm = np.linalg.norm(frames[field].astype(np.float64), axis=-1)
        assert np.abs(norm - 1).max() < 1e-6, field
    assert mount_spread(frames) < 1e-6
    assert bone_length_spread(frames) < 2e-6  # metres; float32 positions a few metres out
    for field in FLOAT_FIELDS:
        assert np.isfinite(frames[field]).all(), field
    return errors


def check_copies(frames: np.ndarray) -> None:
    """Segments without a sensor carry their nearest sensor ancestor's sensor fields and Lost."""
    derived = np.flatnonzero(SOURCES != np.arange(len(SOURCES)))
    assert len(derived) == 59 - 27
    for field in ("lost", "sensor_quat", "sensor_gyro", "sensor_acce"):
        np.testing.assert_array_equal(frames[field][:, derived], frames[field][:, SOURCES[derived]])


def check_lost_bursts(frames: np.ndarray, rate: float) -> int:
    """Every burst has good frames around it; its values interpolate them. Returns the count."""
    lost = frames["lost"]
    assert set(np.unique(lost).tolist()) <= {0, 1}
    longest = round(synth.LOST_MAX_SECONDS * rate)
    count = 0
    for seg in SENSORS:
        for first, end in lost_runs(lost[:, seg]):
            count += 1
            assert first >= 1 and end <= len(frames) - 1
            assert synth.LOST_MIN_FRAMES <= end - first <= longest
            a, b = first - 1, end
            u = (np.arange(first, end) - a) / (b - a)
            q = frames["sensor_quat"][:, seg].astype(np.float64)
            expect_q = quat.slerp(q[a], q[b], u)
            got_q = quat.canonical(q[first:end])
            assert np.abs(quat.canonical(expect_q) - got_q).max() < 2e-6
            for field in ("sensor_gyro", "sensor_acce"):
                x = frames[field][:, seg].astype(np.float64)
                expect = x[a] + u[:, None] * (x[b] - x[a])
                assert np.abs(expect - x[first:end]).max() < 1e-4 * (1 + np.abs(x).max()), field
    return count


@pytest.fixture(scope="module", params=[(60.0, 600), (240.0, 1200)], ids=["60Hz", "240Hz"])
def capture(request) -> tuple[np.ndarray, float]:
    rate, n = request.param
    return synth.generate(n, rate, seed=7), rate


def test_physics(capture) -> None:
    frames, rate = capture
    check_physics(frames, rate)


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_physics_over_seeds(seed: int) -> None:
    for rate, n in ((60.0, 600), (240.0, 1200)):
        check_physics(synth.generate(n, rate, seed=seed), rate)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**63 - 1), start=st.integers(0, 2**32))
def test_physics_any_seed(seed: int, start: int) -> None:
    for rate, n in ((60.0, 240), (240.0, 480)):
        frames = synth.generate(n, rate, seed=seed, start_frame=start)
        check_physics(frames, rate)
        check_copies(frames)
        check_lost_bursts(frames, rate)


def test_sensor_copies(capture) -> None:
    check_copies(capture[0])


def test_lost_bursts(capture) -> None:
    frames, rate = capture
    assert check_lost_bursts(frames, rate) >= 1
    # Lost sits only on sensor segments and the segments copying them.
    lost_any = frames["lost"].any(axis=0)
    assert np.array_equal(lost_any, lost_any[SOURCES])


def test_no_lost_bursts() -> None:
    frames = synth.generate(600, 60.0, seed=7, lost_bursts=False)
    assert not frames["lost"].any()
    with_bursts = synth.generate(600, 60.0, seed=7)
    for field in ("bone_quat", "joint_posi", "joint_velo"):  # bursts touch sensor fields only
        np.testing.assert_array_equal(frames[field], with_bursts[field])


def test_gravity_at_rest_direction() -> None:
    """World-frame specific force averages to +9.81 up, and the hips' reading stays near 1 g."""
    frames = synth.generate(1200, 240.0, seed=2, lost_bursts=False)
    q = frames["sensor_quat"][:, 0].astype(np.float64)
    world = quat.rotate(q, frames["sensor_acce"][:, 0].astype(np.float64))
    mean = world.mean(axis=0)
    assert abs(mean[1] - 9.81) < 0.2 and abs(mean[0]) < 1.0 and abs(mean[2]) < 1.0
    norm = np.linalg.norm(world, axis=-1)
    assert 6.0 < norm.min() and norm.max() < 14.0


def test_realistic_body() -> None:
    frames = synth.generate(600, 60.0, seed=3, lost_bursts=False)
    p = frames["joint_posi"].astype(np.float64)
    up = p[..., 1]
    names = AXIS_STUDIO.index
    assert 0.85 < up[:, names("Hips")].mean() < 1.0
    assert up[:, names("Head")].min() > 1.45
    assert up[:, names("RightFoot")].min() > 0.03 and up[:, names("LeftFoot")].max() < 0.35
    speed = np.linalg.norm(frames["joint_velo"][:, 0, [0, 2]], axis=-1)
    assert 1.0 < speed.mean() < 1.6  # a walk
    span = np.linalg.norm(synth.tpose_positions()[names("LeftHand")]
                          - synth.tpose_positions()[names("RightHand")])
    assert 1.3 < span < 1.5


def test_frames_avatar_and_times() -> None:
    frames = synth.generate(50, 60.0, avatar=3, start_frame=1000)
    assert frames.dtype == FRAME_DTYPE
    np.testing.assert_array_equal(frames["frame"], np.arange(1000, 1050))
    assert (frames["avatar"] == 3).all()
    assert not frames["recv_mono_ns"].any() and not frames["recv_wall_ns"].any()
    assert len(synth.generate(0)) == 0 and len(synth.generate(1)) == 1


def test_start_frame_continues_the_motion() -> None:
    whole = synth.generate(200, 60.0, seed=4, lost_bursts=False)
    tail = synth.generate(100, 60.0, seed=4, lost_bursts=False, start_frame=100)
    for field in FLOAT_FIELDS:  # equal up to the rounding of the phase split t0 + tau
        np.testing.assert_allclose(whole[field][100:], tail[field], rtol=1e-5, atol=1e-5)


def test_high_start_frame_keeps_the_physics() -> None:
    """A frame number near the wire's u32 limit (t ~ 2e7 s) costs no derivative precision."""
    start = 2**32 - 100
    frames = synth.generate(1200, 240.0, seed=9, start_frame=start)
    np.testing.assert_array_equal(frames["frame"], start + np.arange(1200))
    check_physics(frames, 240.0)


def _generate_elsewhere(out, seed: int, hash_seed: str) -> bytes:
    """``generate(300, 240.0, seed)``'s bytes, made by a fresh interpreter (its own hash seed,
    nothing shared with this process but the code)."""
    import os
    import subprocess
    import sys

    code = ("import sys; from mocapstream import synth; open(sys.argv[1], 'wb').write("
            "synth.generate(300, 240.0, seed=int(sys.argv[2])).tobytes())")
    subprocess.run([sys.executable, "-c", code, str(out), str(seed)], check=True, timeout=120,
                   env={**os.environ, "PYTHONHASHSEED": hash_seed})
    return out.read_bytes()


def test_deterministic_across_processes(tmp_path) -> None:
    """The same seed gives the same bytes in two other processes and in this one (so nothing
    per-process, such as the hash seed or import order, leaks in); another seed other data."""
    first = _generate_elsewhere(tmp_path / "a", 11, "1")
    second = _generate_elsewhere(tmp_path / "b", 11, "2")
    here = synth.generate(300, 240.0, seed=11)
    assert len(first) == 300 * FRAME_DTYPE.itemsize
    assert first == second == here.tobytes()
    other = synth.generate(300, 240.0, seed=12)
    assert not np.array_equal(here["joint_posi"], other["joint_posi"])
    assert not np.array_equal(here["bone_quat"], other["bone_quat"])


def test_legacy_skeleton() -> None:
    frames = synth.generate(240, 240.0, seed=1, skeleton=LEGACY)
    assert bone_length_spread(frames, LEGACY) < 2e-6
    assert velocity_error(frames, 240.0) < TOLERANCES[240.0]["velocity"]


def test_without_gloves_fingers_copy_the_hand() -> None:
    frames = synth.generate(60, 60.0, gloves=False)
    src = synth.sensor_sources(gloves=False)
    hand = AXIS_STUDIO.index("RightHand")
    assert src[AXIS_STUDIO.index("RightHandIndex3")] == hand
    np.testing.assert_array_equal(frames["sensor_quat"][:, AXIS_STUDIO.index("RightHandIndex1")],
                                  frames["sensor_quat"][:, hand])


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="n_frames"):
        synth.generate(-1)
    with pytest.raises(ValueError, match="rate_hz"):
        synth.generate(10, 0.0)


# --- the committed fixtures, read back through the CSV reader --------------------------------


def load_make_fixtures():
    script = REPO / "tools" / "make_fixtures.py"
    spec = importlib.util.spec_from_file_location("make_fixtures", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def make_fixtures():
    return load_make_fixtures()


def read_fixture(name: str) -> np.ndarray:
    from mocapstream.fixtures import path

    from mocapstream import read_csv
    from mocapstream.record import concat

    return concat(read_csv(path(name)))


@pytest.mark.parametrize("name", ["walk-60hz.csv.gz", "walk-240hz-lost.csv.gz"])
def test_committed_fixture(make_fixtures, name: str) -> None:
    spec = make_fixtures.FIXTURES[name]
    frames = read_fixture(name)
    rate = spec["rate_hz"]
    assert len(frames) == spec["n_frames"]
    np.testing.assert_array_equal(frames["frame"], np.arange(len(frames)))
    check_physics(frames, rate)
    check_copies(frames)
    bursts = check_lost_bursts(frames, rate)
    if "lost" in name:
        assert bursts >= 3
    # The file holds what the generator makes (to float32 rounding of platform maths).
    fresh = make_fixtures.build(name)
    np.testing.assert_array_equal(frames["lost"], fresh["lost"])
    for field in FLOAT_FIELDS:
        np.testing.assert_allclose(frames[field], fresh[field], rtol=0, atol=1e-5, err_msg=field)


def test_fixture_sizes(make_fixtures) -> None:
    from mocapstream.fixtures import path

    total = sum(path(name).stat().st_size for name in make_fixtures.FIXTURES)
    assert total < 4_500_000


def test_make_fixtures_is_byte_reproducible(make_fixtures, tmp_path, monkeypatch) -> None:
    """Same script, same bytes (short captures here; ``make_fixtures.py --check`` does the real
    ones against the committed files)."""
    small = {name: {**spec, "n_frames": 40} for name, spec in make_fixtures.FIXTURES.items()}
    monkeypatch.setattr(make_fixtures, "FIXTURES", small)
    first = make_fixtures.write_all(tmp_path / "a")
    second = make_fixtures.write_all(tmp_path / "b")
    for a, b in zip(first, second, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name
        with gzip.open(a) as f:
            assert f.readline().startswith(b"Frame-No,Hips-Sensor-Lost,")
