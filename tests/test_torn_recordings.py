"""A CSV recording cut mid-row (a recorder killed with SIGKILL) is still usable: replay, convert
and read_csv(allow_torn_tail=True) take every whole row and say the last one was dropped."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from mocapstream import CsvFormatError, read_csv, write_csv
from mocapstream.capture.csv import TornRowWarning
from mocapstream.capture.mcap import read_mcap
from mocapstream.cli import main
from mocapstream.live import Receiver
from mocapstream.record import concat
from mocapstream.replay import ReplayServer
from mocapstream.synth import generate

N = 20


@pytest.fixture
def torn(tmp_path):
    frames = generate(N, 60.0, seed=3)
    path = tmp_path / "take.csv"
    write_csv(path, frames)
    data = path.read_bytes()
    last_row = data.rstrip(b"\n").rfind(b"\n") + 1
    path.write_bytes(data[: last_row + (len(data) - last_row) // 2])  # half the last row
    return path, frames


def test_strict_reader_refuses_and_tolerant_reader_warns(torn) -> None:
    path, frames = torn
    with pytest.raises(CsvFormatError, match=f"line {N + 1}"):
        concat(read_csv(path))
    with pytest.warns(TornRowWarning, match="cut short"):
        reader = read_csv(path, allow_torn_tail=True)
        got = concat(reader)
    assert reader.torn_tail and len(got) == N - 1
    np.testing.assert_array_equal(got["joint_posi"], frames["joint_posi"][: N - 1])


def test_convert_takes_every_whole_row_and_warns(torn, tmp_path, capsys) -> None:
    path, frames = torn
    out = tmp_path / "take.mcap"
    assert main(["convert", str(path), str(out)]) == 0
    assert "cut short" in capsys.readouterr().err
    got = concat(read_mcap(out))
    assert got["frame"].tolist() == list(range(N - 1))
    np.testing.assert_array_equal(got["lost"], frames["lost"][: N - 1])


@pytest.mark.parametrize("child", [True, False], ids=["reader-process", "in-process"])
async def test_replay_sends_every_whole_row(torn, child, monkeypatch) -> None:
    from mocapstream.replay import sources

    monkeypatch.setattr(sources, "CHILD_READER", child)
    path, frames = torn
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TornRowWarning)
        async with Receiver(udp=("127.0.0.1", 0)) as rx:
            async with ReplayServer(path, udp=rx.bound_address, max_speed=True) as server:
                summary = await server.wait_done(timeout=30)
            await rx.wait_for_frames(N - 1, timeout=10)
            got = rx.latest(N)
    assert summary["frames_sent"] == N - 1
    assert got["frame"].tolist() == list(range(N - 1))
    np.testing.assert_array_equal(got["bone_quat"], frames["bone_quat"][: N - 1])
