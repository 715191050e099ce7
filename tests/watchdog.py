"""A hard bound on every test and on the run's exit, where pytest-timeout cannot reach.

pytest-timeout's signal fails a test stuck in Python code, but not one stuck in C holding the
GIL or in a mutex wait (a ZeroMQ context that never terminates, a thread join in C): such a
run hangs until CI's own limit with nothing said. faulthandler's watchdog is a C thread that
needs no GIL: when a test is still running ``HARD_MARGIN_S`` past its own timeout, every
thread's stack goes to the terminal's stderr and the process ends, failed.

There is one watchdog per process, and pytest's own faulthandler plugin cancels it whenever an
exception is reported (so does a pytester run inside a test): each phase of a test re-arms it
with the time its test has left, and so does a report of an exception (unless pdb was
entered). After the run, a process started as pytest itself gets the same bound to exit.
"""

from __future__ import annotations

import faulthandler
import os
import sys
import time

import pytest

#: How long past its own timeout a test may run before the watchdog ends the run.
HARD_MARGIN_S = max(1.0, float(os.environ.get("MOCAPSTREAM_TEST_HARD_MARGIN_S", "180")))
#: The bound of a test that has no timeout of its own (``timeout(0)``, pytest-timeout absent).
NO_TIMEOUT_BOUND_S = 1800.0

_state: dict = {"fd": None, "deadline": None, "pdb": False}


def own_timeout(item: pytest.Item) -> float:
    """The test's pytest-timeout in seconds as pytest-timeout reads it (marker, argument or
    keyword; then --timeout, PYTEST_TIMEOUT, the ini value); 0 when it has none."""
    marker = item.get_closest_marker("timeout")
    if marker is not None:
        value = marker.args[0] if marker.args else marker.kwargs.get("timeout")
        if value is not None:
            return float(value)
    option = item.config.getoption("timeout", None)
    if option is not None:
        return float(option)
    if os.environ.get("PYTEST_TIMEOUT"):
        return float(os.environ["PYTEST_TIMEOUT"])
    try:
        return float(item.config.getini("timeout") or 0)
    except ValueError:  # pytest-timeout not loaded: no such ini key
        return 0.0


def _arm() -> None:
    deadline, fd = _state["deadline"], _state["fd"]
    if deadline is None or fd is None or _state["pdb"]:
        return
    faulthandler.dump_traceback_later(max(1.0, deadline - time.monotonic()), exit=True,
                                      file=fd)


def pytest_configure(config: pytest.Config) -> None:
    if _state["fd"] is None:
        _state["fd"] = os.dup(2)  # the terminal's, before pytest captures fd 2 for the tests


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    own = own_timeout(item)
    bound = own + HARD_MARGIN_S if own > 0 else NO_TIMEOUT_BOUND_S
    _state["deadline"] = time.monotonic() + bound
    try:
        yield
    finally:
        _state["deadline"] = None
        faulthandler.cancel_dump_traceback_later()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item: pytest.Item):
    _arm()
    yield
    _arm()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item: pytest.Item):
    _arm()
    yield
    _arm()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item: pytest.Item, nextitem: pytest.Item | None):
    _arm()
    yield
    _arm()


@pytest.hookimpl(trylast=True)
def pytest_exception_interact() -> None:
    _arm()  # after pytest's faulthandler plugin cancelled it


@pytest.hookimpl(tryfirst=True)
def pytest_enter_pdb() -> None:
    _state["pdb"] = True  # someone is at the debugger: no bound


def pytest_unconfigure(config: pytest.Config) -> None:
    # a process that is pytest itself and cannot exit (a thread or a ZeroMQ context that never
    # ends) says where it is stuck, and ends; a script that called pytest.main() goes on
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    started_as_pytest = (getattr(spec, "name", "") in ("pytest", "pytest.__main__")
                         or os.path.basename(sys.argv[0]) in ("pytest", "py.test"))
    if started_as_pytest and _state["fd"] is not None and not _state["pdb"]:
        faulthandler.dump_traceback_later(HARD_MARGIN_S, exit=True, file=_state["fd"])
