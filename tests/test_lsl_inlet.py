"""The inlet: an LSL stream back into records, ``record --lsl`` and ``listen --lsl``
(docs/LSL.md)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from mocapstream import open_capture
from mocapstream.lsl.channels import Layout
from mocapstream.lsl.inlet import predicate
from mocapstream.record import LOST_UNKNOWN, concat

from .cli_helpers import ENV, free_port
from .lsl_helpers import CAPTURE_240, capture_frames, udp_source_id
from .test_lsl_outlet import BLOCKED, lsl_command, replay, stop


def test_predicate() -> None:
    assert predicate("mocapstream Alice") == (
        "name='mocapstream Alice' or source_id='mocapstream Alice'")
    assert predicate("type='MoCap'") == "type='MoCap'"


def test_record_lsl_writes_the_capture_the_outlet_carried(tmp_path) -> None:
    expected = capture_frames(CAPTURE_240)
    port = free_port()
    out = tmp_path / "take.mcap"
    proc = lsl_command(port)
    player = rec = None
    try:
        player = replay(port, CAPTURE_240)
        rec = subprocess.run(
            [sys.executable, "-m", "mocapstream", "record", "--lsl", udp_source_id(port),
             "--out", str(out), "--frames", str(len(expected)), "--json"],
            capture_output=True, text=True, env=ENV, timeout=120,
        )
        assert player.wait(timeout=60) == 0
    finally:
        stop(proc)
        if player is not None and player.poll() is None:
            player.kill()
    assert rec.returncode == 0, rec.stderr
    summary = json.loads(rec.stdout.strip().splitlines()[-1])
    assert summary["frames"] == len(expected) and summary["gaps"] == 0 and summary["complete"]
    with open_capture(out) as cap:
        got = concat(cap.frames(1024))
    np.testing.assert_array_equal(got["frame"], expected["frame"])
    np.testing.assert_array_equal(got["lost"], expected["lost"])
    for field in ("sensor_quat", "sensor_gyro", "sensor_acce", "joint_velo", "joint_posi",
                  "bone_quat"):
        np.testing.assert_array_equal(got[field], expected[field])
    assert (np.diff(got["recv_mono_ns"]) >= 0).all() and (got["recv_mono_ns"] > 0).all()


def test_record_lsl_of_a_subset_keeps_the_rest_nan_and_lost_unknown(tmp_path) -> None:
    expected = capture_frames(CAPTURE_240)
    port = free_port()
    out = tmp_path / "take.csv.gz"
    proc = lsl_command(port, "--fields", "joint_posi", "--segments", "Hips")
    layout = Layout.select(["joint_posi"], ["Hips"])
    player = None
    try:
        player = replay(port, CAPTURE_240)
        rec = subprocess.run(
            [sys.executable, "-m", "mocapstream", "record", "--lsl",
             udp_source_id(port, 0, layout), "--out", str(out), "--frames", "100"],
            capture_output=True, text=True, env=ENV, timeout=120,
        )
        assert player.wait(timeout=60) == 0
    finally:
        stop(proc)
        if player is not None and player.poll() is None:
            player.kill()
    assert rec.returncode == 0, rec.stderr
    with open_capture(out) as cap:
        got = concat(cap.frames(1024))
    assert len(got) == 100
    np.testing.assert_array_equal(got["joint_posi"][:, 0], expected["joint_posi"][:100, 0])
    assert np.isnan(got["joint_posi"][:, 1:]).all() and np.isnan(got["bone_quat"]).all()
    assert (got["lost"] == LOST_UNKNOWN).all()  # not carried: unknown, never 0


def test_no_stream_is_one_line_and_status_1() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "mocapstream", "record", "--lsl", "no such stream here",
         "--out", "/tmp/never-written.mcap", "--frames", "1"],
        capture_output=True, text=True, env=ENV, timeout=120,
    )
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no LSL stream matches" in lines[0], proc.stderr


def test_record_lsl_without_pylsl_is_a_one_line_hint(tmp_path) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", BLOCKED, "record", "--lsl", "x", "--out", str(tmp_path / "a.mcap")],
        capture_output=True, text=True, env=ENV, timeout=60)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        "mocapstream record: record --lsl needs pylsl: python3 -m pip install 'mocapstream[lsl]'"]
    assert not (tmp_path / "a.mcap").exists()


def test_listen_lsl_shows_the_stream_with_its_counts() -> None:
    expected = capture_frames(CAPTURE_240)
    port = free_port()
    proc = lsl_command(port)
    player = None
    try:
        player = replay(port, CAPTURE_240)
        seen = subprocess.run(
            [sys.executable, "-m", "mocapstream", "listen", "--lsl", udp_source_id(port),
             "--frames", str(len(expected)), "--json"],
            capture_output=True, text=True, env=ENV, timeout=120,
        )
        assert player.wait(timeout=60) == 0
    finally:
        stop(proc)
        if player is not None and player.poll() is None:
            player.kill()
    assert seen.returncode == 0, seen.stderr
    from mocapstream.cli.report import validate

    lines = [json.loads(line) for line in seen.stdout.strip().splitlines()]
    assert all(not validate(line) for line in lines)
    summary = lines[-1]
    assert summary["type"] == "summary" and summary["frames"] == len(expected)
    assert summary["gaps"] == 0
    avatar = summary["per_avatar"]["0"]
    assert avatar["frames"] == len(expected)
    want = 100 * (expected["lost"] == 1).sum() / expected["lost"].size
    assert avatar["lost_pct"] == round(want, 3)


def test_record_lsl_of_another_programs_mocap_stream_maps_its_labels(tmp_path) -> None:
    """Any LSL MoCap stream labelled our way records, without frame numbers (-1, nothing
    counted) and with its other channels left out."""
    from .lsl_helpers import pylsl

    info = pylsl.StreamInfo("other mocap", "MoCap", 3, 100, "float32", "other-mocap-test")
    chans = info.desc().append_child("channels")
    for label in ("Hips_JointPosi_Y", "Hips_Lost", "Trigger"):
        chans.append_child("channel").append_child_value("label", label)
    outlet = pylsl.StreamOutlet(info)
    out = tmp_path / "other.csv"
    rec = subprocess.Popen(
        [sys.executable, "-m", "mocapstream", "record", "--lsl", "other mocap", "--out",
         str(out), "--frames", "5", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        assert outlet.wait_for_consumers(60), "record never connected"
        outlet.push_chunk([[0.5 * i, i % 2, 99.0] for i in range(5)])
        stdout, stderr = rec.communicate(timeout=60)
    finally:
        if rec.poll() is None:
            rec.kill()
    assert rec.returncode == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["frames"] == 5 and summary["gaps"] == 0
    with open_capture(out) as cap:
        got = concat(cap.frames(1024))
    assert got["joint_posi"][:, 0, 1].tolist() == [0.0, 0.5, 1.0, 1.5, 2.0]
    assert got["lost"][:, 0].tolist() == [0, 1, 0, 1, 0]
    assert (got["lost"][:, 1:] == LOST_UNKNOWN).all() and np.isnan(got["bone_quat"]).all()
