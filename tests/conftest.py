from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

# every test and the run's exit bounded where pytest-timeout cannot reach (tests/watchdog.py)
from .watchdog import (  # noqa: F401 (hooks, found by name)
    pytest_configure,
    pytest_enter_pdb,
    pytest_exception_interact,
    pytest_runtest_call,
    pytest_runtest_protocol,
    pytest_runtest_setup,
    pytest_runtest_teardown,
    pytest_unconfigure,
)

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

settings.register_profile(
    "default", deadline=None, suppress_health_check=[HealthCheck.too_slow], max_examples=50
)
settings.register_profile("thorough", deadline=None, max_examples=1000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return SHARED


@pytest.fixture(scope="session")
def realdata_dir() -> Path:
    d = SHARED / "realdata"
    if not d.is_dir():
        pytest.skip(f"real recordings not available ({d} is absent)")
    return d
