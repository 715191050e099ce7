"""BVH motion files replayed as BVH frames: the real Axis Neuron take end to end (file -> BVH
binary, legacy skeleton -> Receiver -> the file's values), and small files written here."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from mocapstream import Receiver
from mocapstream.capture.bvh_file import read_bvh
from mocapstream.replay import CaptureError, ReplayServer
from mocapstream.skeleton import LEGACY

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
TAKE = REALDATA / "axis-neuron-legacy-take.bvh.gz"


def _expected(path: Path, names: tuple[str, ...]):
    """The file's own values, per wire joint, read straight off the channel columns."""
    motion = read_bvh(path)
    by_name = {j.name: j for j in motion.joints}
    n = motion.values.shape[0]
    euler = np.full((n, len(names), 3), np.nan, np.float32)
    hips = None
    for k, name in enumerate(names):
        j = by_name[name]
        rot = [j.first_channel + c for c, ch in enumerate(j.channels) if "rotation" in ch.lower()]
        euler[:, k] = motion.values[:, rot]
        if k == 0:
            pos = [j.first_channel + c for c, ch in enumerate(j.channels)
                   if "position" in ch.lower()]
            hips = motion.values[:, pos]
    return motion, euler, hips


@pytest.mark.skipif(not TAKE.is_file(), reason=f"real take not available ({TAKE} is absent)")
@pytest.mark.parametrize("fmt", ["bvh", "bvh-legacy"])
async def test_real_axis_neuron_take_end_to_end(fmt):
    _, euler, hips = _expected(TAKE, LEGACY.names)
    n = len(euler)
    assert n == 2156
    async with Receiver(udp=("127.0.0.1", 0), format=fmt, skeleton=LEGACY, capacity=4096) as rx:
        async with ReplayServer(TAKE, udp=rx.bound_address, format=fmt, speed=25) as srv:
            s = await srv.wait_done(30)
        await rx.wait_for_frames(n, timeout=10)
        got = rx.latest(n, avatar=0)
        st = rx.stats()["streams"][0]
    assert s["rate_hz"] == 125.0 and s["rate_origin"] == "BVH Frame Time"
    assert s["frames_sent"] == n and len(got) == n
    np.testing.assert_array_equal(got["euler"], euler)
    np.testing.assert_array_equal(got["translation"][:, 0], hips)
    np.testing.assert_array_equal(got["frame"], np.arange(n))
    assert st["gaps"] == st["duplicates"] == 0
    # Axis Neuron's header has no frame index: the receiver numbers the frames by arrival
    assert st["frame_numbers"] == ("sender" if fmt == "bvh" else "arrival")


@pytest.mark.skipif(not TAKE.is_file(), reason=f"real take not available ({TAKE} is absent)")
async def test_real_take_as_bvh_string_start_and_frames():
    _, euler, _ = _expected(TAKE, LEGACY.names)
    async with Receiver(udp=("127.0.0.1", 0), format="bvh-string", skeleton=LEGACY) as rx:
        async with ReplayServer(TAKE, udp=rx.bound_address, format="bvh-string", start=1000,
                                frames=200, fps=2000) as srv:
            await srv.wait_done(30)
        await rx.wait_for_frames(200, timeout=10)
        got = rx.latest(200, avatar=0)
    np.testing.assert_array_equal(got["euler"], euler[1000:1200])


def _small_bvh(tmp_path: Path, frames: int = 5) -> Path:
    """A tiny legacy-skeleton file written from the real take's hierarchy (or skipped)."""
    if not TAKE.is_file():
        pytest.skip(f"real take not available ({TAKE} is absent)")
    text = gzip.decompress(TAKE.read_bytes()).decode()
    head, _, body = text.partition("MOTION")
    lines = [ln for ln in body.splitlines() if ln.strip()]
    out = tmp_path / "small.bvh"
    out.write_text(head + f"MOTION\nFrames: {frames}\nFrame Time: 0.010\n"
                   + "\n".join(lines[2 : 2 + frames]) + "\n")
    return out


async def test_bvh_file_cannot_go_out_as_calc(tmp_path):
    path = _small_bvh(tmp_path)
    with pytest.raises(CaptureError, match="joint rotations only"):
        async with ReplayServer(path, udp=("127.0.0.1", 9)):
            pass


async def test_bvh_file_with_a_bad_first_frame_fails_before_sending(tmp_path):
    path = _small_bvh(tmp_path)
    lines = path.read_text().splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith("Frame Time")) + 1
    lines[i] = "1.0 2.0 oops"
    path.write_text("\n".join(lines) + "\n")
    from mocapstream.capture.bvh_file import BvhFormatError

    with pytest.raises(BvhFormatError, match="line"):
        async with ReplayServer(path, udp=("127.0.0.1", 9), format="bvh"):
            pass


def _write_studio_bvh(path: Path, n: int, seed: int = 0) -> tuple[np.ndarray, list[int]]:
    """An Axis Studio skeleton file (Neck1), every joint with translation, channels Z X Y:
    the other skeleton, another rotation order, and the with-displacement layout."""
    from mocapstream.skeleton import AXIS_STUDIO as S

    parents = S.bvh_parents
    children = {i: [c for c in range(len(parents)) if parents[c] == i] for i in range(59)}
    chans = "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
    out = ["HIERARCHY"]

    def emit(i: int, depth: int) -> None:
        pad = "  " * depth
        out.append(f"{pad}{'ROOT' if i == 0 else 'JOINT'} {S.names[i]}")
        out.append(pad + "{")
        out.append(f"{pad}  OFFSET {i * 0.5:.2f} 1.00 0.00")
        out.append(f"{pad}  {chans}")
        for c in children[i]:
            emit(c, depth + 1)
        if not children[i]:
            out.extend([pad + "  End Site", pad + "  {", pad + "    OFFSET 0 1 0", pad + "  }"])
        out.append(pad + "}")

    emit(0, 0)
    rng = np.random.default_rng(seed)
    values = rng.uniform(-90, 90, size=(n, 59 * 6)).round(4).astype(np.float32)
    out += ["MOTION", f"Frames: {n}", "Frame Time: 0.004167"]  # 240 Hz
    out += [" ".join(f"{v:.4f}" for v in row) for row in values]
    path.write_text("\n".join(out) + "\n")
    order = []  # file column order is the hierarchy's depth-first order
    for line in out:
        parts = line.split()
        if parts and parts[0] in ("ROOT", "JOINT"):
            order.append(S.names.index(parts[1]))
    return values.reshape(n, 59, 6), order


async def test_axis_studio_bvh_with_translation_and_another_channel_order(tmp_path):
    path = tmp_path / "studio.bvh"
    values, order = _write_studio_bvh(path, 40)
    trans = np.empty((40, 59, 3), np.float32)
    euler = np.empty((40, 59, 3), np.float32)
    for col, joint in enumerate(order):
        trans[:, joint] = values[:, col, :3]
        euler[:, joint] = values[:, col, 3:]  # Z X Y: the angles in the file's order
    async with Receiver(udp=("127.0.0.1", 0), format="bvh", rotation_order="ZXY") as rx:
        async with ReplayServer(path, udp=rx.bound_address, format="bvh", speed=4) as srv:
            s = await srv.wait_done(10)
        await rx.wait_for_frames(40, timeout=10)
        got = rx.latest(40, avatar=0)
    assert s["rate_hz"] == pytest.approx(240.0, rel=1e-3)
    np.testing.assert_array_equal(got["translation"], trans)
    np.testing.assert_array_equal(got["euler"], euler)
    np.testing.assert_array_equal(got["frame"], np.arange(40))
