"""The suite's hard bound (tests/watchdog.py): a run stuck where pytest-timeout cannot reach
ends with every thread's stack, in a subprocess pytest with a margin of 2 s."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from .watchdog import own_timeout

REPO = Path(__file__).resolve().parents[1]

STUCK_IN_C = """
    import ctypes
    import pytest

    def sleep_in_c(seconds):  # holds the GIL: pytest-timeout's signal handler cannot run
        ctypes.CDLL(None).sleep(seconds)

    @pytest.fixture
    def stuck_teardown():
        yield
        sleep_in_c(30)

    @pytest.mark.timeout(1)
    def test_fails_then_sticks_in_teardown(stuck_teardown):
        assert False, "a failure first: pytest's faulthandler plugin cancels the watchdog"
"""


def run(tmp_path: Path, source: str, *args: str) -> subprocess.CompletedProcess:
    (tmp_path / "test_case.py").write_text(textwrap.dedent(source))
    (tmp_path / "conftest.py").write_text("from tests.watchdog import *  # noqa\n")
    env = {**os.environ, "MOCAPSTREAM_TEST_HARD_MARGIN_S": "2",
           "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--rootdir",
         str(tmp_path), str(tmp_path / "test_case.py"), *args],
        capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path,
    )


def test_a_failed_test_stuck_in_its_teardown_is_ended_with_its_stacks(tmp_path: Path) -> None:
    r = run(tmp_path, STUCK_IN_C)
    assert r.returncode != 0
    assert "Timeout (0:00:0" in r.stderr, r.stderr[-2000:]
    assert "in sleep_in_c" in r.stderr and "in stuck_teardown" in r.stderr


def test_an_exit_that_never_comes_is_ended_with_its_stacks(tmp_path: Path) -> None:
    r = run(tmp_path, """
        import threading

        def test_leaves_a_thread_that_never_ends():
            threading.Thread(target=threading.Event().wait, name="forever").start()
    """)
    assert r.returncode != 0 and "1 passed" in r.stdout
    assert "Timeout (0:00:0" in r.stderr and "in _shutdown" in r.stderr, r.stderr[-2000:]


@pytest.mark.parametrize("marker, option, expected", [
    ("@pytest.mark.timeout(7)", None, 7.0),
    ("@pytest.mark.timeout(timeout=9)", None, 9.0),
    ("@pytest.mark.timeout(0)", None, 0.0),
    ("", "33", 33.0),
])
def test_a_tests_own_timeout_is_read_as_pytest_timeout_reads_it(
    pytester: pytest.Pytester, marker: str, option: str | None, expected: float
) -> None:
    pytester.makeini("[pytest]\nasyncio_default_fixture_loop_scope = function\n")
    pytester.makepyfile(f"""
        import pytest
        {marker}
        def test_x():
            pass
    """)
    args = [] if option is None else [f"--timeout={option}"]
    items, _ = pytester.inline_genitems(*args)
    assert own_timeout(items[0]) == expected


pytest_plugins = ["pytester"]
