"""``mocapstream info``: the values it prints, JSON, --rate, and one clear line for bad files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mocapstream.capture.csv import write_csv
from mocapstream.capture.csv_info import csv_info, rate_from_name
from mocapstream.cli import main
from mocapstream.record import FRAME_DTYPE, LOST_UNKNOWN
from mocapstream.skeleton import AXIS_STUDIO


def capture(n: int = 100) -> np.ndarray:
    frames = np.zeros(n, dtype=FRAME_DTYPE)
    frames["frame"] = np.arange(n)
    frames["bone_quat"][..., 3] = 1.0
    # Hips lost in 10 of 100 frames, LeftHand in 25; RightFoot unknown in the last 20 frames
    frames["lost"][:10, AXIS_STUDIO.index("Hips")] = 1
    frames["lost"][50:75, AXIS_STUDIO.index("LeftHand")] = 1
    frames["lost"][80:, AXIS_STUDIO.index("RightFoot")] = LOST_UNKNOWN
    return frames


@pytest.fixture
def walk(tmp_path: Path) -> Path:
    frames = capture()
    frames["frame"][60:] += 5  # one gap: 59 -> 65, 5 frames missing
    p = tmp_path / "walk-120hz.csv"
    write_csv(p, frames)
    return p


def test_csv_info_values(walk: Path) -> None:
    info = csv_info(walk)
    assert info["frames"] == 100
    assert (info["first_frame"], info["last_frame"]) == (0, 104)
    assert (info["rate_hz"], info["rate_source"]) == (120.0, "file name")
    assert info["duration_s"] == pytest.approx(105 / 120)
    assert (info["gaps"], info["missing_frames"], info["gap_list"]) == (1, 5, [[59, 65]])
    assert info["out_of_order"] == 0
    assert info["lost_percent"]["Hips"] == 10.0
    assert info["lost_percent"]["LeftHand"] == 25.0
    assert info["lost_percent"]["RightFoot"] == 0.0  # of the 80 frames that say
    assert info["lost_percent"]["Head"] == 0.0
    assert info["lost_unknown_frames"] == 20
    assert info["lost_percent_all"] == pytest.approx(100 * 35 / (100 * 59 - 20), abs=1e-4)
    assert csv_info(walk, rate_hz=50)["duration_s"] == pytest.approx(105 / 50)


def test_rate_unknown_without_name_or_argument(tmp_path: Path) -> None:
    p = tmp_path / "take.csv"
    write_csv(p, capture(10))
    info = csv_info(p)
    assert info["rate_hz"] is None and info["duration_s"] is None
    assert rate_from_name("a-59.94Hz.csv.gz") == 59.94
    assert rate_from_name("session12.csv") is None
    assert rate_from_name("x-60hzz.csv") is None


def test_info_human_output(walk: Path, capsys) -> None:
    assert main(["info", str(walk)]) == 0
    out = capsys.readouterr().err
    assert "frames     100 (Frame-No 0 .. 104)" in out
    assert "rate       120 Hz (from the file name)" in out
    assert "duration   0.875 s" in out
    assert "gaps       1 (5 frames missing): 59->65" in out
    assert "20 frames with unknown Lost" in out
    assert "    Hips                10.0   " in out
    assert "LeftHand            25.0" in out


def test_info_json_and_rate(walk: Path, capsys) -> None:
    assert main(["info", str(walk), "--json", "--rate", "60"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 100 and info["rate_hz"] == 60.0 and info["rate_source"] == "argument"
    assert info["duration_s"] == pytest.approx(105 / 60)
    assert len(info["lost_pct_by_segment"]) == 59


def test_info_bad_file_one_line_exit_1(tmp_path: Path) -> None:
    p = tmp_path / "bad.csv"
    write_csv(p, capture(5))
    lines = p.read_text().splitlines()
    lines[3] = lines[3].replace("+", "?", 1)
    p.write_text("\n".join(lines) + "\n")
    result = subprocess.run(
        [sys.executable, "-m", "mocapstream", "info", str(p)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 1
    assert result.stdout == ""
    err = result.stderr.strip().splitlines()
    assert len(err) == 1
    assert str(p) in err[0] and "line 4" in err[0] and "Hips-Sensor-Quat-x" in err[0]
    missing = subprocess.run(
        [sys.executable, "-m", "mocapstream", "info", str(tmp_path / "nope.csv")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert missing.returncode == 1 and len(missing.stderr.strip().splitlines()) == 1


def test_info_on_bundled_fixture(capsys) -> None:
    from mocapstream.fixtures import path

    fixture = path("walk-60hz.csv.gz")  # must be installed with the package: no skip
    assert main(["info", str(fixture), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] > 0 and info["rate_hz"] == 60.0 and info["gaps"] == 0
    assert info["duration_s"] == pytest.approx(info["frames"] / 60.0)


def test_info_reports_a_torn_last_row(tmp_path: Path, capsys) -> None:
    p = tmp_path / "killed-240hz.csv"
    write_csv(p, capture(20))
    p.write_bytes(p.read_bytes()[:-3000])
    assert main(["info", str(p)]) == 0
    out = capsys.readouterr().err
    assert "frames     19 (Frame-No 0 .. 18)" in out and "cut short" in out
    assert csv_info(p)["torn_last_row"] is True


def test_csv_info_counts_frame_numbers_by_the_receivers_rule(tmp_path: Path, capsys) -> None:
    """Reordered rows fill the gaps they left, as the receiver counts them: 5 numbers missing
    are 5 missing frames, whatever the order of the others (one rule: ``framenumbers``)."""
    from mocapstream.framenumbers import FrameNumbers

    order = [n for n in range(100) if n not in (10, 30, 31, 50, 70)]
    for a in (20, 40, 60, 80):  # four pairs swapped
        i = order.index(a)
        order[i], order[i + 1] = order[i + 1], order[i]
    order.insert(order.index(90) + 1, 90)  # one repeat
    frames = capture(len(order))
    frames["frame"] = order
    p = tmp_path / "reordered-60hz.csv"
    write_csv(p, frames)
    info = csv_info(p, batch_size=16)
    rx = FrameNumbers()
    for n in order:
        rx.note(n)
    assert info["missing_frames"] == rx.gaps == 5
    assert (info["gaps"], info["reordered"], info["duplicates"]) == (
        rx.gap_events, rx.reordered, rx.duplicates) == (8, 4, 1)
    assert info["restarts"] == 0 and info["out_of_order"] == 5
    assert info["gap_list"][:2] == [[9, 11], [19, 21]]
    assert main(["info", str(p)]) == 0
    out = capsys.readouterr().err  # human text on stderr
    assert "gaps       8 (5 frames missing): 9->11, 19->21" in out
    assert "order      4 late (reordered), 1 duplicated, 0 restarts" in out


def test_info_shows_wall_times_as_dates(tmp_path, capsys) -> None:
    from mocapstream.capture.mcap import McapWriter
    from mocapstream.cli import main
    from mocapstream.record import empty_frames

    path = tmp_path / "take.mcap"
    with McapWriter(path) as w:
        w.write(empty_frames(3))
    assert main(["info", str(path)]) == 0
    err = capsys.readouterr().err
    line = next(x for x in err.splitlines() if "created_wall_ns" in x)
    assert line.split()[-1].startswith("20") and line.split()[-1].endswith("Z"), line


def test_info_sniffs_a_renamed_csv(tmp_path, capsys) -> None:
    from mocapstream.cli import main

    src = tmp_path / "take.txt"
    src.write_bytes((Path(__file__).parents[1] / "fixtures" / "walk-60hz.csv.gz").read_bytes())
    assert main(["info", str(src)]) == 0
