from __future__ import annotations

import faulthandler
import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

settings.register_profile(
    "default", deadline=None, suppress_health_check=[HealthCheck.too_slow], max_examples=50
)
settings.register_profile("thorough", deadline=None, max_examples=1000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


#: A test still running this long after its own pytest-timeout (120 s, or its marker's) is
#: stuck where that signal cannot reach (a thread blocked in C holding the GIL, a mutex wait):
#: every thread's stack is printed and the run ends, failed, rather than hanging until CI's
#: own limit with nothing said. The same bound covers the interpreter's exit after the run.
HARD_MARGIN_S = float(os.environ.get("MOCAPSTREAM_TEST_HARD_MARGIN_S", "180"))
_stderr: list[int] = []


def pytest_configure(config: pytest.Config) -> None:
    _stderr.append(os.dup(2))  # the terminal's, before pytest captures fd 2 for the tests


def _own_timeout(item: pytest.Item) -> float:
    marker = item.get_closest_marker("timeout")
    if marker is not None and marker.args:
        return float(marker.args[0])
    return float(item.config.getini("timeout") or 0)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    faulthandler.dump_traceback_later(_own_timeout(item) + HARD_MARGIN_S, exit=True,
                                      file=_stderr[0])
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


def pytest_unconfigure(config: pytest.Config) -> None:
    # not cancelled: a process that cannot exit (a thread or a ZeroMQ context that never ends)
    # says where it is stuck, and ends
    if _stderr:
        faulthandler.dump_traceback_later(HARD_MARGIN_S, exit=True, file=_stderr[0])


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return SHARED


@pytest.fixture(scope="session")
def realdata_dir() -> Path:
    d = SHARED / "realdata"
    if not d.is_dir():
        pytest.skip(f"real recordings not available ({d} is absent)")
    return d
