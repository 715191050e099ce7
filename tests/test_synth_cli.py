"""``mocapstream synth`` and ``capture.synthetic``: the same seed gives the same bytes, another
seed other bytes; --performers N gives N avatars, --lost-bursts K exactly K Lost bursts per
performer; every kind written reads back with open_capture."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import mocapstream
from mocapstream import LOST_UNKNOWN, synth
from mocapstream.cli import main


def _synth(out: Path, *args: str) -> int:
    return main(["synth", "--out", str(out), "--overwrite", *args])


def _bursts(frames: np.ndarray) -> int:
    """Runs of Lost = 1 on the segments with a sensor of their own (the copies repeat them)."""
    lost = frames["lost"][:, synth.sensor_segments()].astype(np.int8)
    edges = np.diff(np.concatenate([np.zeros((1, lost.shape[1]), np.int8), lost]), axis=0)
    return int((edges == 1).sum())


def _read(path: Path) -> np.ndarray:
    with mocapstream.open_capture(path) as cap:
        return np.concatenate(list(cap.frames(batch_size=4096)))


@pytest.mark.parametrize("suffix", [".mcap", ".csv.gz", ".csv"])
def test_the_same_seed_gives_the_same_bytes_another_seed_others(tmp_path: Path,
                                                                suffix: str) -> None:
    a, b, c = (tmp_path / f"{n}{suffix}" for n in "abc")
    assert _synth(a, "--seconds", "0.5", "--seed", "3") == 0
    assert _synth(b, "--seconds", "0.5", "--seed", "3") == 0
    assert _synth(c, "--seconds", "0.5", "--seed", "4") == 0
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()


@pytest.mark.parametrize("suffix", [".mcap", ".csv.gz", ".csv"])
def test_performers_and_lost_bursts_read_back_from_every_kind(tmp_path: Path,
                                                              suffix: str) -> None:
    out = tmp_path / f"take{suffix}"
    assert _synth(out, "--seconds", "2", "--rate", "240", "--performers", "3",
                  "--lost-bursts", "5", "--seed", "9") == 0
    if suffix == ".mcap":
        frames = _read(out)
    else:  # a CSV holds one avatar: the others go to <stem>.avatar<k><ext>
        stem = out.name[: -len(suffix)]
        frames = np.concatenate([_read(out)] + [
            _read(out.with_name(f"{stem}.avatar{k}{suffix}")) for k in (1, 2)])
        for k in (1, 2):  # the dataset CSV carries no avatar index: the file says it
            frames["avatar"][480 * k: 480 * (k + 1)] = k
    assert sorted(set(frames["avatar"].tolist())) == [0, 1, 2]
    want = synth.generate(480, 240.0, seed=(9, 1), avatar=1, lost_bursts=5)
    for k in range(3):
        mine = frames[frames["avatar"] == k]
        assert len(mine) == 480
        assert np.array_equal(mine["frame"], np.arange(480))
        assert _bursts(mine) == 5
    mine = frames[frames["avatar"] == 1]
    np.testing.assert_allclose(mine["bone_quat"], want["bone_quat"], atol=1e-6)
    np.testing.assert_array_equal(mine["lost"], want["lost"])


def test_an_exact_burst_count_leaves_the_default_draw_alone() -> None:
    """``lost_bursts=True`` draws as before (the committed fixtures stay what they were)."""
    a = synth.generate(600, 60.0, seed=2)
    assert 1 <= _bursts(a)
    assert _bursts(synth.generate(600, 60.0, seed=2, lost_bursts=0)) == 0
    assert _bursts(synth.generate(600, 60.0, seed=2, lost_bursts=7)) == 7
    assert np.array_equal(a["lost"], synth.generate(600, 60.0, seed=2)["lost"])


def test_bvh_output_holds_the_motion_without_lost(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture) -> None:
    """synth writes BVH too (the BVH writer exists): each performer's file, the motion read
    back as the records' bone orientations; Lost flags are not in it (unknown)."""
    out = tmp_path / "take.bvh"
    assert _synth(out, "--seconds", "1", "--performers", "2", "--json") == 0
    body = json.loads(capsys.readouterr().out)
    assert body["files"] == {"0": str(out), "1": str(tmp_path / "take.avatar1.bvh")}
    from mocapstream import open_capture
    from mocapstream.capture.synthetic import synthetic_frames
    from mocapstream.quat import canonical

    want = synthetic_frames(1.0, 60.0, performers=2)[1]
    with open_capture(tmp_path / "take.avatar1.bvh") as cap:
        assert cap.rate_hz == 60.0
        got = np.concatenate(list(cap.frames()))
    assert len(got) == 60 and (got["lost"] == LOST_UNKNOWN).all()
    np.testing.assert_allclose(canonical(got["bone_quat"]), canonical(want["bone_quat"]),
                               atol=3e-6)


def test_json_summary(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "t.mcap"
    assert _synth(out, "--seconds", "1", "--rate", "120", "--performers", "2", "--json") == 0
    body = json.loads(capsys.readouterr().out)
    assert body["command"] == "synth" and body["frames"] == 240
    assert body["frames_per_performer"] == 120 and body["files"] == {"0": str(out),
                                                                     "1": str(out)}
    with mocapstream.open_capture(out) as cap:
        assert cap.rate_hz == 120 and cap.avatars == [0, 1]


def test_another_performers_existing_file_is_not_replaced(tmp_path: Path, capsys) -> None:
    keep = tmp_path / "c.avatar1.csv"
    keep.write_text("keep\n")
    assert main(["synth", "--seconds", "1", "--performers", "2", "--out",
                 str(tmp_path / "c.csv")]) == 2
    assert keep.read_text() == "keep\n"
    assert "c.avatar1.csv exists" in capsys.readouterr().err


@pytest.mark.parametrize(("args", "words"), [
    (["--seed", "-1"], "--seed: must not be negative"),
    (["--lost-bursts", "500"], "500 Lost bursts do not fit in 60 frames"),
    (["--rate", "10000", "--seconds", "3600"], "is more than 2000000"),
])
def test_what_cannot_be_made_is_a_usage_error(tmp_path: Path, capsys, args, words) -> None:
    out = tmp_path / "x.mcap"
    assert main(["synth", "--seconds", "1", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
    assert not out.exists()


def test_a_csv_whose_name_does_not_state_its_rate_gets_a_note(tmp_path: Path, capsys) -> None:
    """A dataset CSV has no receive times: at a rate readers would not assume (60), the name is
    the only place for it, and synth says so."""
    assert _synth(tmp_path / "s120.csv", "--seconds", "0.5", "--rate", "120") == 0
    assert ("mocapstream synth: note: a CSV carries no rate: readers take 60 Hz unless its name "
            "states it (e.g. s120-120hz.csv) or are told (--rate, --fps)\n"
            ) in capsys.readouterr().err
    for name, rate in (("s-120hz.csv", "120"), ("s.csv", "60"), ("s.mcap", "120")):
        assert _synth(tmp_path / name, "--seconds", "0.5", "--rate", rate) == 0
        assert "note" not in capsys.readouterr().err
    with mocapstream.open_capture(tmp_path / "s-120hz.csv") as cap:
        assert cap.rate_hz == 120
