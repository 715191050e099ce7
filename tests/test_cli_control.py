"""``mocapstream control`` against a real replay server on loopback: every action, the Result
printed, exit 0 on success and 1 on a failure code (docs/CLI.md, "control")."""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from mocapstream import open_capture
from mocapstream.cli import main
from mocapstream.replay import ReplayServer
from mocapstream.synth import generate

SOURCE = generate(300, 60.0, seed=2)


@pytest.fixture()
def replay(tmp_path) -> Iterator[dict]:
    """A looping replay server on its own thread and loop, recording takes to tmp_path."""
    ready = threading.Event()
    box: dict = {"record_dir": tmp_path}

    def serve() -> None:
        async def main_() -> None:
            box["stop"] = stop = asyncio.Event()
            async with ReplayServer(SOURCE, tcp_listen=("127.0.0.1", 0),
                                    fps=200, loop=True, record_dir=tmp_path) as srv:
                host, port = srv.tcp_address
                box["server"], box["address"] = srv, f"{host}:{port}"
                box["loop"] = asyncio.get_running_loop()
                ready.set()
                await stop.wait()
                box["summary"] = srv.summary()

        asyncio.run(main_())

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    assert ready.wait(10)
    yield box
    box["loop"].call_soon_threadsafe(box["stop"].set)
    t.join(10)
    assert not t.is_alive()


@pytest.mark.parametrize("action, name", [
    ("start-capture", "StartCapture"),
    ("start-capture --device-radio 2471", "StartCapture"),
    ("stop-capture", "StopCapture"),
    ("stop-capture --extra PowerOff", "StopCapture"),
    ("zero-position --avatar Avatar00", "ZeroPosition"),
    ("calibrate --avatar Avatar00", "CalibrateMotion"),
    ("resume-original-posture --avatar Avatar00", "ResumeOriginalPosture"),
    ("stop-recording", "StopRecored"),  # not recording: a failure code
])
def test_each_action_prints_its_result(replay, capsys, action, name):
    status = main(["control", "--tcp", replay["address"], *action.split()])
    out, err = capsys.readouterr()
    if name == "StopRecored":
        assert status == 1 and out == "StopRecored (Index 1): code 1: not recording\n"
        assert err == "mocapstream control: StopRecored failed with code 1: not recording\n"
    else:
        assert status == 0, err
        assert out.startswith(f"{name} (Index 1): code 0: ") and err == ""


def _until(cond, timeout: float = 20.0) -> None:
    """Wait for a condition the server's threads make true."""
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "the condition never held"
        time.sleep(0.005)


def test_a_take_started_from_the_command_line_records_until_stop_from_another(replay, capsys):
    """Recording is the server's: the connection that started the take is long gone while it
    records, and a second ``control`` run (another connection) stops it."""
    addr, srv = replay["address"], replay["server"]
    assert main(["control", "--tcp", addr, "start-recording", "--take", "walk1"]) == 0
    out = capsys.readouterr().out.splitlines()
    path = replay["record_dir"] / "walk1.mcap"
    assert out[0] == f"StartRecored (Index 1): code 0: recording to {path}"
    assert out[1].startswith("RecordStarted: ")
    assert json.loads(out[1].split(": ", 1)[1]) == {"TakeName": "walk1", "Path": str(path)}
    _until(lambda: srv.clients == 0)  # the starting connection has ended...
    _until(lambda: (srv.recording() or {}).get("frames", 0) >= 120)  # ...the take goes on
    # one take at a time, whoever asks
    assert main(["control", "--tcp", addr, "start-recording", "--take", "walk2"]) == 1
    assert "already recording take 'walk1'" in capsys.readouterr().out
    assert main(["control", "--tcp", addr, "--json", "stop-recording"]) == 0
    got = json.loads(capsys.readouterr().out)
    finished = got["notifications"][0]
    assert got["result"]["Code"] == 0 and finished["Type"] == "Notify"
    body = finished["RecordFinished"]
    n = body["Frames"]
    assert body == {"TakeName": "walk1", "Path": str(path), "Frames": n, "Dropped": 0}
    assert n >= 120 and f"recorded {n} frames" in got["result"]["Message"]
    assert srv.recording() is None and not (replay["record_dir"] / "walk2.mcap").exists()
    with open_capture(path) as cap:
        frames = np.concatenate(list(cap.frames()))
    assert len(frames) == n
    assert np.all(np.diff(frames["frame"]) == 1), "a take holds every frame streamed"
    idx = frames["frame"] % len(SOURCE)  # looping continues the numbers
    np.testing.assert_array_equal(frames["bone_quat"], SOURCE["bone_quat"][idx])
    np.testing.assert_array_equal(frames["joint_posi"], SOURCE["joint_posi"][idx])
    takes = srv.summary()["tcp"]["commands"]["takes"]
    assert [(t["take"], t["frames"], t["dropped"], t["error"]) for t in takes] == [
        ("walk1", n, 0, None)]
    assert takes[0]["ended"].startswith("StopRecored from 127.0.0.1:")
    assert main(["control", "--tcp", addr, "--json", "stop-recording"]) == 1  # not recording
    got = json.loads(capsys.readouterr().out)
    assert got["result"]["Code"] == 1 and got["notifications"] == []


def test_a_refused_take_name_is_status_1_and_writes_nothing(replay, capsys):
    assert main(["control", "--tcp", replay["address"], "start-recording", "--take",
                 "../x"]) == 1
    out, err = capsys.readouterr()
    assert "code 1" in out and len(err.strip().splitlines()) == 1
    assert list(replay["record_dir"].iterdir()) == []


def test_json_output_and_the_summary_counts(replay, capsys):
    assert main(["control", "--tcp", replay["address"], "--json", "calibrate", "--avatar",
                 "A"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert {k: got["result"][k] for k in ("Type", "Command", "Code")} == {
        "Type": "Result", "Command": "CalibrateMotion", "Code": 0}
    assert isinstance(got["result"]["TimeStamp"], float)
    counted = replay["server"].summary()["tcp"]["commands"]
    assert counted["by_command"] == {"CalibrateMotion": 1}
    assert counted["replies"] == {"Response": 1, "Result": 1}
    assert np.isfinite(got["result"]["TimeStamp"])
