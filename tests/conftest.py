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


#: A test still running after this long is stuck where pytest-timeout's signal cannot reach (a
#: thread blocked in C holding the GIL, a mutex wait): every thread's stack is printed and the
#: run ends, failed, rather than hanging until CI's own limit with nothing said.
HARD_TIMEOUT_S = float(os.environ.get("MOCAPSTREAM_TEST_HARD_TIMEOUT_S", "300"))
_stderr: list[int] = []


def pytest_configure(config: pytest.Config) -> None:
    _stderr.append(os.dup(2))  # the terminal's, before pytest captures fd 2 for the tests


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    faulthandler.dump_traceback_later(HARD_TIMEOUT_S, exit=True, file=_stderr[0])
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return SHARED


@pytest.fixture(scope="session")
def realdata_dir() -> Path:
    d = SHARED / "realdata"
    if not d.is_dir():
        pytest.skip(f"real recordings not available ({d} is absent)")
    return d
