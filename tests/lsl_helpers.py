"""LSL in tests: resolve an outlet, pull every sample it sends, with deadlines (never a sleep)."""

from __future__ import annotations

import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from mocapstream import open_capture
from mocapstream.lsl.channels import Layout
from mocapstream.lsl.outlet import source_id
from mocapstream.record import concat

from .conftest import REPO

pytest.importorskip("pylsl")
from mocapstream.lsl._pylsl import load

pylsl = load("the tests")  # liblsl's log quieted here too

CAPTURE_240 = REPO / "fixtures" / "walk-240hz-lost.csv.gz"
CAPTURE_60 = REPO / "fixtures" / "walk-60hz.csv.gz"


def capture_frames(path: object) -> np.ndarray:
    with open_capture(path) as cap:
        return concat(cap.frames(1024))


def udp_source_id(port: int, avatar: int = 0, layout: Layout | None = None) -> str:
    return source_id(f"udp://127.0.0.1:{port}", "calc", avatar, layout or Layout.select())


def resolve(sid: str, timeout: float = 30.0) -> object:
    found = pylsl.resolve_byprop("source_id", sid, minimum=1, timeout=timeout)
    assert found, f"no LSL stream with source_id {sid!r} within {timeout} s"
    return found[0]


def open_inlet(info: object, timeout: float = 30.0) -> object:
    inlet = pylsl.StreamInlet(info, max_buflen=60, recover=True)
    inlet.open_stream(timeout=timeout)
    return inlet


def pull(inlet: object, count: int, channels: int, timeout: float = 60.0) -> tuple[
    np.ndarray, np.ndarray
]:
    """Exactly ``count`` samples (or fewer if the deadline passes) and their time stamps."""
    buf = np.empty((count, channels), np.float32)
    stamps: list[float] = []
    deadline = time.monotonic() + timeout
    while len(stamps) < count and time.monotonic() < deadline:
        view = buf[len(stamps):]
        _, ts = inlet.pull_chunk(timeout=0.5, max_samples=len(view), dest_obj=view)
        stamps.extend(ts)
    return buf[: len(stamps)], np.asarray(stamps, np.float64)


def desc_xml(inlet: object) -> ET.Element:
    return ET.fromstring(inlet.info(timeout=10).as_xml())
