"""``mocapstream convert`` as a user runs it: the progress bar, the converted frames, overwrite."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mocapstream import read_csv, write_csv
from mocapstream.capture.mcap import read_mcap
from mocapstream.record import FRAME_DTYPE, concat
from mocapstream.synth import generate

N = 2500  # more than one read batch (1024 for CSV): the bar is updated more than once
BAR = "\r\x1b[K"


def convert(*args: str) -> subprocess.CompletedProcess:
    # stdout and stderr are pipes: no TTY, so a bar is drawn only on --progress
    # bytes, decoded here: text mode would turn the bar's carriage returns into newlines
    r = subprocess.run(
        [sys.executable, "-m", "mocapstream", "convert", *args], capture_output=True, timeout=60
    )
    return subprocess.CompletedProcess(r.args, r.returncode, r.stdout.decode(), r.stderr.decode())


def assert_same_frames(got: np.ndarray, sent: np.ndarray) -> None:
    assert len(got) == len(sent)
    for name in FRAME_DTYPE.names:
        if name in ("recv_mono_ns", "recv_wall_ns"):
            continue
        np.testing.assert_array_equal(got[name], sent[name], err_msg=name)


@pytest.fixture
def capture_csv(tmp_path: Path) -> tuple[Path, np.ndarray]:
    frames = generate(N, 240.0, seed=11)
    path = tmp_path / "in.csv"
    write_csv(path, frames)
    return path, concat(list(read_csv(path)))


def last_bar(stderr: str) -> str:
    """The bar's final state: the text after its last redraw, up to the end of its line."""
    assert BAR in stderr, repr(stderr)
    return stderr.rsplit(BAR, 1)[1].split("\n", 1)[0]


def test_csv_to_mcap_with_progress_ends_at_the_frame_count(tmp_path, capture_csv) -> None:
    src, frames = capture_csv
    out = tmp_path / "out.mcap"
    r = convert(str(src), str(out), "--progress")
    assert r.returncode == 0, r.stderr
    # a CSV has no frame count up front: the bar counts frames, ending at all of them
    assert re.fullmatch(r"2,500 frames [\d,]+/s", last_bar(r.stderr)), repr(r.stderr)
    assert r.stderr.endswith(f"converted {N} frames: {src} -> {out}\n"), repr(r.stderr)
    assert_same_frames(concat(list(read_mcap(out, strict=True))), frames)


def test_mcap_to_csv_with_progress_ends_at_100_percent(tmp_path, capture_csv) -> None:
    src, frames = capture_csv
    mid = tmp_path / "mid.mcap"
    assert convert(str(src), str(mid)).returncode == 0
    out = tmp_path / "back.csv.gz"
    r = convert(str(mid), str(out), "--progress", "--json")
    assert r.returncode == 0, r.stderr
    final = last_bar(r.stderr)
    assert re.fullmatch(r"\[#{30}\] 100% 2,500 frames [\d,]+/s", final), repr(final)
    summary = json.loads(r.stdout)
    assert summary["frames"] == N and summary["per_avatar"]["0"]["frames"] == N
    assert summary["files"] == {"0": str(out)}
    assert summary["input_closed"] is True
    assert_same_frames(concat(list(read_csv(out))), frames)


def test_without_progress_and_without_a_tty_there_is_no_bar(tmp_path, capture_csv) -> None:
    src, frames = capture_csv
    out = tmp_path / "out.mcap"
    r = convert(str(src), str(out))
    assert r.returncode == 0, r.stderr
    assert r.stderr == f"converted {N} frames: {src} -> {out}\n"
    assert "\r" not in r.stderr and "\x1b" not in r.stderr and r.stdout == ""
    assert_same_frames(concat(list(read_mcap(out, strict=True))), frames)


@pytest.mark.parametrize("name", ["existing.csv", "existing.mcap"])
def test_an_existing_output_is_refused_unless_overwrite(tmp_path, capture_csv, name) -> None:
    src, frames = capture_csv
    out = tmp_path / name
    out.write_bytes(b"keep me\n")
    r = convert(str(src), str(out), "--progress")
    assert r.returncode == 2
    lines = r.stderr.splitlines()
    assert lines == [f"mocapstream convert: {out} exists (pass --overwrite to replace it)"], repr(
        r.stderr
    )
    assert r.stdout == ""
    assert out.read_bytes() == b"keep me\n"

    r = convert(str(src), str(out), "--overwrite", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["frames"] == N
    got = read_mcap(out, strict=True) if name.endswith(".mcap") else read_csv(out)
    assert_same_frames(concat(list(got)), frames)


@pytest.mark.parametrize("out", ["take.mcap", "take.parquet"])
def test_a_given_rate_is_recorded_for_an_input_that_states_none(tmp_path, capture_csv,
                                                                out) -> None:
    """in.csv states no rate (none in its name, no receive times): ``--rate 240`` is the
    output's recorded rate, read back by open_capture (and so replay and info); without it
    nothing is recorded and the rate stays unknown, never a silent 60."""
    from mocapstream import open_capture

    src, _ = capture_csv
    given, plain = tmp_path / f"given-{out}", tmp_path / f"plain-{out}"
    assert convert(str(src), str(given), "--rate", "240").returncode == 0
    assert convert(str(src), str(plain)).returncode == 0
    with open_capture(given) as cap:
        assert (cap.rate_hz, cap.rate_origin) == (240.0, "recorded rate")
    with open_capture(plain) as cap:
        assert cap.rate_hz is None
    # and it goes along through further conversions, MCAP and Parquet alike, and spaces the
    # log times of an MCAP made from them at 1/240 s (not 60 Hz)
    for again in ("again.mcap", "again.parquet"):
        assert convert(str(given), str(tmp_path / again)).returncode == 0
        with open_capture(tmp_path / again) as cap:
            assert (cap.rate_hz, cap.rate_origin) == (240.0, "recorded rate"), again
        if again.endswith(".parquet"):
            assert convert(str(tmp_path / again), str(tmp_path / "back.mcap")).returncode == 0
    for made in [given, tmp_path / "again.mcap", tmp_path / "back.mcap"] * (out == "take.mcap"):
        from mcap.reader import make_reader

        with open(made, "rb") as fh:
            times = [m.log_time for _, _, m in make_reader(fh).iter_messages()
                     if m.channel_id == 1][:50]
        assert len(times) == 50, made  # the frames' channel (the capture's first)
        assert set(np.diff(times).tolist()) <= {4_166_666, 4_166_667}, made
