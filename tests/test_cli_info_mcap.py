"""``mocapstream info`` on MCAP recordings: frames per avatar, and a cut file said to be open."""

from __future__ import annotations

import json

import numpy as np

from mocapstream.capture.mcap import McapWriter
from mocapstream.cli import main
from mocapstream.record import empty_frames


def _frames(n: int, avatars: int) -> np.ndarray:
    f = empty_frames(n)
    f["frame"] = np.arange(n) // avatars
    f["avatar"] = np.arange(n) % avatars
    f["recv_wall_ns"] = 1_760_000_000_000_000_000 + np.arange(n) * 4_166_667
    f["lost"] = 0
    return f


def test_info_json_counts_frames_per_avatar(tmp_path, capsys) -> None:
    path = tmp_path / "take.mcap"
    with McapWriter(path, metadata={"source": "udp 127.0.0.1:7012"}) as w:
        w.write(_frames(300, avatars=3))
    assert main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 300
    assert info["per_avatar"] == {
        a: {"frames": 100, "rate_hz": 80.0} for a in ("0", "1", "2")  # each 3 x 4.17 ms
    }
    assert info["closed"] is True
    assert abs(info["duration_s"] - 299 * 4_166_667 / 1e9) < 1e-9


def test_info_says_a_cut_file_was_not_closed(tmp_path, capsys) -> None:
    path = tmp_path / "take.mcap"
    with McapWriter(path) as w:  # a chunk per flush, as the recorder writes
        for i in range(0, 50, 5):
            w.write(_frames(50, avatars=1)[i : i + 5])
            w.flush()
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    assert main(["info", str(cut)]) == 0
    out = capsys.readouterr().err
    assert "not closed" in out
    rows = [line.split() for line in out.splitlines()]
    shown = int(next(r[1] for r in rows if r and r[0] == "frames"))
    assert 0 < shown < 50


def test_info_on_a_missing_file_is_one_line_and_status_1(tmp_path, capsys) -> None:
    assert main(["info", str(tmp_path / "nope.mcap")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.mcap" in err[0]


def test_info_gives_the_rate_of_a_recording_without_frame_numbers(tmp_path, capsys) -> None:
    """Frame -1 throughout (a stream without frame indices, recorded before the receiver
    numbered them): the rate comes from the receive intervals, as replay takes it."""
    path = tmp_path / "take.mcap"
    f = _frames(200, avatars=1)
    f["frame"] = -1
    f["recv_wall_ns"] = 1_760_000_000_000_000_000 + np.arange(200) * 10_416_667  # 96 Hz
    with McapWriter(path) as w:
        w.write(f)
    assert main(["info", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["per_avatar"]["0"]["rate_hz"] == 96.0
    assert main(["info", str(path)]) == 0
    assert "avatar 0   200 frames at 96 Hz (receive times)" in capsys.readouterr().err
