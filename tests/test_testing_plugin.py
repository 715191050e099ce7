"""The pytest plugin (mocapstream.testing) as a user's project meets it: pytester runs a sample
project whose tests use the fixtures in passing and failing tests, sync, pytest-asyncio and anyio;
the plugin's failures must say which frames, segments and fields differ."""

from __future__ import annotations

import importlib.util
import re
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from mocapstream.testing import assert_frames_match, frames_diff, start_replay

pytest_plugins = ["pytester"]

REPO = Path(__file__).resolve().parents[1]
README_TEST = REPO / "docs" / "examples" / "user_project" / "tests" / "test_replay.py"
TESTING_MD = REPO / "docs" / "TESTING.md"

INI = """
[pytest]
asyncio_mode = strict
asyncio_default_fixture_loop_scope = function
"""

SAMPLE = '''
import importlib.util
import re
import socket
import subprocess
import sys
import threading

import pytest

from mocapstream import Receiver
from mocapstream.testing import assert_frames_match


async def _receive(replay_kwargs, mocap_replay, transport="udp"):
    got = []
    if transport == "udp":
        async with Receiver(udp=("127.0.0.1", 0)) as rx:
            rx.on_frame(lambda f: got.append(f.copy()))
            replay = mocap_replay(udp=rx.bound_address, **replay_kwargs)
            summary = await replay.wait_done()
            await rx.wait_for_frames(summary["frames_sent"], timeout=5)
    else:
        replay = mocap_replay(transport="tcp", **replay_kwargs)
        async with Receiver(tcp=replay.address) as rx:
            rx.on_frame(lambda f: got.append(f.copy()))
            summary = await replay.wait_done()
            await rx.wait_for_frames(summary["frames_sent"], timeout=5)
    return replay, summary, got


@pytest.mark.asyncio
async def test_asyncio_udp_two_performers(mocap_replay):
    replay, summary, got = await _receive({"performers": 2, "speed": 8}, mocap_replay)
    assert summary["performers"] == 2 and len(replay.frames) == 120
    assert_frames_match(got, replay.frames)


@pytest.mark.skipif(importlib.util.find_spec("anyio") is None, reason="anyio not installed")
@pytest.mark.anyio
async def test_anyio_tcp(mocap_replay):
    replay, summary, got = await _receive({"speed": 8}, mocap_replay, "tcp")
    assert summary["frames_sent"] == 60
    assert_frames_match(got, replay.frames)


@pytest.fixture
def anyio_backend():
    return "asyncio"


@pytest.mark.asyncio
async def test_synthetic_capture_file(mocap_replay, mocap_capture):
    path = mocap_capture.synth(seconds=0.5, rate=120, performers=2, lost_bursts=2, seed=4)
    assert path.exists() and "walk-60hz.csv.gz" in mocap_capture.names
    assert mocap_capture.bundled().name == "walk-60hz.csv.gz"
    replay, summary, got = await _receive({"capture": path, "speed": 4}, mocap_replay)
    assert summary["rate_hz"] == 120 and len(replay.frames) == 120
    assert replay.frames["lost"].any()
    assert_frames_match(got, replay.frames)


@pytest.mark.asyncio
async def test_fails_with_gaps(mocap_replay):
    faults = {"drop": 0.2, "seed": 5}
    replay, summary, got = await _receive({"speed": 8, "faults": faults}, mocap_replay)
    assert summary["faults"]["dropped"] > 0
    assert_frames_match(got, replay.frames)


@pytest.mark.asyncio
async def test_fails_with_values(mocap_replay):
    replay, summary, got = await _receive({"speed": 8}, mocap_replay)
    got[0]["joint_posi"][0, 7, 2] += 0.5   # segment 7 of the first frame received
    assert_frames_match(got, replay.frames)


def test_fails_while_a_replay_loops(mocap_replay):
    replay = mocap_replay(loop=True)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(replay.address)
    sock.settimeout(5)
    sock.recv(65536)
    assert not replay.done
    assert False, "the test fails; the teardown must stop the replay"
'''


def _replay_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "mocap-replay" and t.is_alive()]


def test_a_sample_project_passes_and_fails_readably(pytester: pytest.Pytester) -> None:
    pytester.makeini(INI)
    pytester.makepyfile(test_sample=SAMPLE)
    (pytester.path / "test_readme.py").write_text(README_TEST.read_text())
    docs_example = re.findall(r"```python\n(.*?)```", TESTING_MD.read_text(), re.S)[0]
    (pytester.path / "test_docs_example.py").write_text(docs_example)
    result = pytester.runpytest("-p", "no:cacheprovider")
    outcomes = {k: v for k, v in result.parseoutcomes().items() if k in ("passed", "failed")}
    anyio = importlib.util.find_spec("anyio") is not None  # the test extra has it
    assert outcomes == {"passed": 5 if anyio else 4, "failed": 3}, result.stdout.str()
    out = result.stdout.str()
    for name in ("test_asyncio_udp_two_performers", "test_anyio_tcp",
                 "test_synthetic_capture_file", "test_my_app_gets_every_frame",
                 "test_my_pipeline_sees_every_frame"):
        assert f"FAILED test_sample.py::{name}" not in out and f"::{name} FAILED" not in out
    # the gaps: which avatar, how many, which frame numbers
    result.stdout.re_match_lines([r".*avatar 0: received \d+ frames, sent 60",
                                  r".*avatar 0: \d+ frames sent but not received \(gaps\): \d+"],
                                 consecutive=False)
    # the values: which field, segment (by name), component, frame
    result.stdout.re_match_lines([
        r".*joint_posi: 1 values differ by more than 0.0001 in 1 frames, segments Spine",
        r".*avatar 0 frame 0 Spine.z: received .*, sent .* \(off by 0.5\)"])
    result.stdout.fnmatch_lines(["*the test fails; the teardown must stop the replay*"])
    assert _replay_threads() == []  # every replay stopped at its test's teardown


def test_the_readme_test_needs_no_async_plugin(pytester: pytest.Pytester) -> None:
    pytester.makeini(INI)
    (pytester.path / "test_readme.py").write_text(README_TEST.read_text())
    result = pytester.runpytest("-p", "no:asyncio", "-p", "no:anyio", "-p", "no:cacheprovider",
                                # a project strict about leaks: an unclosed socket fails it
                                "-W", "error::ResourceWarning",
                                "-W", "error::pytest.PytestUnraisableExceptionWarning")
    result.assert_outcomes(passed=1)


def test_no_mocapstream_turns_the_plugin_off(pytester: pytest.Pytester) -> None:
    pytester.makeini(INI)
    (pytester.path / "test_readme.py").write_text(README_TEST.read_text())
    result = pytester.runpytest("-p", "no:mocapstream", "-p", "no:cacheprovider")
    result.assert_outcomes(errors=1)
    result.stdout.fnmatch_lines(["*fixture 'mocap_replay' not found*"])


def test_udp_nobody_binds_is_a_timeout_that_says_so() -> None:
    replay = start_replay(start_timeout=0.2)
    try:
        with pytest.raises(TimeoutError, match=r"nobody bound UDP 127\.0\.0\.1:"):
            replay.wait_done(timeout=10)
    finally:
        replay.stop()


def test_stop_ends_a_looping_replay_and_the_summary_says_stopped() -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5)
    replay = start_replay(udp=rx.getsockname(), loop=True)
    try:
        assert len(rx.recv(65536)) > 0
        assert not replay.done
    finally:
        replay.stop()
        rx.close()
    assert replay.done and replay.summary["ended"] == "stopped"
    assert replay.wait_done()["frames_sent"] >= 1


def test_a_bad_capture_raises_before_anything_is_sent(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("this,is,not\na,capture,file\n")
    with pytest.raises(Exception, match=r"bad\.csv"):
        start_replay(bad)


def _frames(n: int = 4) -> np.ndarray:
    from mocapstream.synth import generate

    return generate(n, seed=1, lost_bursts=False)


def test_frames_diff_counts_gaps_duplicates_and_strangers() -> None:
    sent = _frames(6)
    received = np.concatenate([sent[[0, 1, 1]], sent[4:]])
    stranger = sent[:1].copy()
    stranger["frame"] = 99
    lines = frames_diff(np.concatenate([received, stranger]), sent)
    assert "avatar 0: received 6 frames, sent 6" not in lines
    assert "avatar 0: 2 frames sent but not received (gaps): 2-3" in lines
    assert "avatar 0: 1 frames received but never sent: 99" in lines
    assert "avatar 0: frames received more than once: 1" in lines
    assert frames_diff(sent[[0, 2, 5]], sent, allow_gaps=True) == []


def test_frames_diff_skips_fields_the_wire_does_not_carry() -> None:
    sent = _frames()
    received = sent.copy()
    received["sensor_gyro"] = np.nan  # e.g. a BVH stream carries no sensors
    assert frames_diff(received, sent) == []
    received["bone_quat"][2, 0, 3] += 1e-3
    with pytest.raises(AssertionError) as err:
        assert_frames_match(received, sent, atol=1e-4)
    text = str(err.value)
    assert "bone_quat: 1 values differ by more than 0.0001 in 1 frames, segments Hips" in text
    assert "avatar 0 frame 2 Hips.w:" in text
    assert "sensor_gyro: not compared" in text
    assert_frames_match(received, sent, atol=1e-2)


def test_the_readme_shows_the_example_test_that_passes() -> None:
    """The README's section shows docs/examples/user_project's test, every line of it."""
    readme = (REPO / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, re.S)
    assert README_TEST.read_text() in blocks
    assert len(README_TEST.read_text().strip().splitlines()) <= 10


def test_the_plugin_imports_no_async_framework() -> None:
    """Loaded in every pytest run where mocapstream is installed: it must not pull in
    pytest-asyncio or anyio (a user may have neither, or want the other), nor asyncio and the
    replay until a test asks for one (a cheap import)."""
    code = ("import sys, mocapstream.testing; "
            "print([m for m in ('pytest_asyncio', 'anyio', 'asyncio', 'mocapstream.replay') "
            "if m in sys.modules])")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_an_unknown_format_is_said_when_the_replay_is_asked_for() -> None:
    """Not as a timeout after the code under test bound the port."""
    from mocapstream.testing import start_replay

    with pytest.raises(ValueError, match="unknown format 'nope'"):
        start_replay(seconds=0.1, format="nope")
