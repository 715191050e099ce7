"""mocapstream's pytest plugin: test your own code against a replay, with no suit and no Axis
Studio (docs/TESTING.md).

Installed with mocapstream as the ``pytest11`` entry point ``mocapstream`` (``-p no:mocapstream``
turns it off). At load time it imports mocapstream itself (with numpy: about 0.1-0.2 s of a
pytest run's start) but not the replay, asyncio or any async framework; it needs neither
pytest-asyncio nor anyio, and its fixtures do nothing unless a test asks for them:

- ``mocap_replay``: a factory, ``mocap_replay(capture=None, format="calc", transport="udp",
  fps=None, speed=1.0, loop=False, faults=None, performers=1, ...)`` -> ``Replay``. The replay
  runs in a thread of its own (its own event loop), so sync and async tests alike can use it;
  every replay a test started is stopped at its teardown, passed or failed.
- ``mocap_capture``: the bundled captures and synthetic ones, as paths.
- ``assert_frames_match(received, sent)``: counts, gaps and values within a tolerance, with a
  diff that names the frames, segments and fields that differ.

Where the stream goes:

- UDP, ``udp=None`` (default): the fixture chooses a free port on 127.0.0.1 and gives it as
  ``replay.address``; the code under test binds it, and the replay starts sending once that
  port is bound (it looks every 5 ms, in /proc/net/udp on Linux, elsewhere by trying to bind it,
  for at most ``start_timeout``), so no frame goes out before anyone listens.
- UDP, ``udp=(host, port)``: the code under test is bound already (e.g. to port 0); the replay
  sends there at once.
- TCP: the replay listens on 127.0.0.1 (``replay.address``) and starts when ``wait_for_clients``
  (default 1) clients are connected, as Axis Studio's TCP output serves its clients.
"""

from __future__ import annotations

import contextlib
import errno
import os
import socket
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from .record import FRAME_DTYPE

if TYPE_CHECKING:
    import asyncio
    import concurrent.futures

# asyncio and concurrent.futures load on a replay's first use: the plugin loads in every pytest
# run where mocapstream is installed, and most of those never ask for a replay.

#: Frames and rate of the capture ``mocap_replay`` sends when given none: one second of the
#: synthetic walk (``capture.synthetic``, seed 0), performer ``k`` as avatar ``k``.
DEFAULT_SECONDS = 1.0
DEFAULT_RATE_HZ = 60.0
#: Longest wait for the code under test to bind the UDP port / connect, and for the replay to
#: open, before the replay gives up (``start_timeout``).
START_TIMEOUT_S = 10.0
#: Default of ``wait_done``'s timeout.
DONE_TIMEOUT_S = 60.0
#: The fields ``assert_frames_match`` compares by default (every value a frame carries).
VALUE_FIELDS = ("bone_quat", "joint_posi", "joint_velo", "sensor_quat", "sensor_gyro",
                "sensor_acce", "lost")


_PROC_UDP = ("/proc/net/udp", "/proc/net/udp6")


def _port_is_held(host: str, port: int) -> bool:
    """Someone has bound the UDP port: Linux lists it in /proc/net/udp (no race with the code
    under test binding it); elsewhere binding it here fails (a probe held for microseconds)."""
    tables = [p for p in _PROC_UDP if os.path.exists(p)]
    if tables:
        tag = f":{port:04X} "
        for table in tables:
            with open(table, encoding="ascii") as f:
                next(f, None)  # the header
                if any(tag in line.split(None, 2)[1] + " " for line in f if line.strip()):
                    return True
        return False
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host, port))
    except OSError as exc:
        return exc.errno == errno.EADDRINUSE
    finally:
        probe.close()
    return False


def _free_udp_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class Replay:
    """A replay running for a test: ``address``, ``frames`` (what it sends), ``wait_done()``,
    ``summary``, ``stop()``. Made by the ``mocap_replay`` fixture (or ``start_replay``)."""

    def __init__(self, captures: list[Any], frames: np.ndarray, *, transport: str,
                 udp: tuple[str, int] | None, start_timeout: float,
                 wait_for_clients: int, options: dict[str, Any]) -> None:
        import concurrent.futures

        if transport not in ("udp", "tcp"):
            raise ValueError(f"transport must be 'udp' or 'tcp', got {transport!r}")
        self.transport = transport
        #: the frames the replay sends (before any fault), every performer, FRAME_DTYPE
        self.frames = frames
        self._captures = captures
        self._options = options
        self._start_timeout = float(start_timeout)
        self._wait_for_clients = int(wait_for_clients)
        self._wait_bind = transport == "udp" and udp is None
        if transport == "udp":
            self._udp: tuple[str, int] | None = udp or ("127.0.0.1", _free_udp_port("127.0.0.1"))
            self.address: tuple[str, int] = self._udp
        else:
            self._udp = None
            self.address = ("127.0.0.1", 0)
        self._server: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop = threading.Event()
        self._opened = threading.Event()
        self._open_error: BaseException | None = None
        self._done: concurrent.futures.Future = concurrent.futures.Future()
        self._thread = threading.Thread(target=self._run, name="mocap-replay", daemon=True)
        self._thread.start()
        if transport == "tcp":  # the address is the listening socket's: wait for it
            self._opened.wait(self._start_timeout + 5)
            if self._open_error is not None:
                raise self._open_error
            if not self._opened.is_set():
                self.stop()
                raise TimeoutError("the replay did not open in time")

    # --- the replay's thread ---------------------------------------------------------------

    def _run(self) -> None:
        import asyncio

        try:
            summary = asyncio.run(self._main())
        except BaseException as exc:
            if not self._opened.is_set():
                self._open_error = exc
                self._opened.set()
            self._done.set_exception(exc)
        else:
            self._done.set_result(summary)

    async def _main(self) -> dict:
        import asyncio

        from .replay import ReplayServer

        self._loop = asyncio.get_running_loop()
        if self._wait_bind:
            assert self._udp is not None
            deadline = time.monotonic() + self._start_timeout
            while not _port_is_held(*self._udp):
                if self._stop.wait(0.005):
                    return {"ended": "stopped", "frames_sent": 0}
                if time.monotonic() > deadline:
                    raise TimeoutError(
                        f"nobody bound UDP {self._udp[0]}:{self._udp[1]} within "
                        f"{self._start_timeout:g} s: the code under test must listen on "
                        "replay.address (or pass udp=(host, port) of a bound receiver)")
        tcp = ("127.0.0.1", 0) if self.transport == "tcp" else None
        server = ReplayServer(self._captures, udp=self._udp, tcp_listen=tcp,
                              wait_for_clients=self._wait_for_clients if tcp else 0,
                              **self._options)
        async with server:
            self._server = server
            if server.tcp_address is not None:
                self.address = server.tcp_address
            self._opened.set()
            done = asyncio.ensure_future(server.wait_done())
            while not done.done():
                await asyncio.wait({done}, timeout=0.02)
                if self._stop.is_set():
                    break
            if done.done():
                return done.result()  # raises the replay's error
            done.cancel()
        return server.summary()

    # --- what a test uses ------------------------------------------------------------------

    @property
    def summary(self) -> dict:
        """``ReplayServer.summary()``: what was sent and injected so far (final once done)."""
        if self._done.done() and self._done.exception() is None:
            return self._done.result()
        server = self._server
        return {"ended": "not started", "frames_sent": 0} if server is None else server.summary()

    @property
    def done(self) -> bool:
        return self._done.done()

    def wait_done(self, timeout: float | None = DONE_TIMEOUT_S) -> Any:
        """Wait until every frame is sent; the summary. In a running asyncio loop (an async
        test) this returns an awaitable: ``summary = await replay.wait_done()``; elsewhere it
        blocks. Raises the replay's error (a bad capture, nobody bound the port), and
        ``TimeoutError`` after ``timeout`` s (with ``loop=True`` it never ends by itself)."""
        import asyncio

        try:
            asyncio.get_running_loop()
        except RuntimeError:
            return self._wait_sync(timeout)
        return self.wait_done_async(timeout)

    def _wait_sync(self, timeout: float | None) -> dict:
        import concurrent.futures

        # wait first, then take the result: the replay's own TimeoutError is not this one
        concurrent.futures.wait([self._done], timeout)
        if not self._done.done():
            raise TimeoutError(f"the replay did not end within {timeout:g} s")
        return self._done.result()

    async def wait_done_async(self, timeout: float | None = DONE_TIMEOUT_S) -> dict:
        """``wait_done`` for an asyncio loop (anyio's asyncio backend included)."""
        import asyncio

        await asyncio.wait({asyncio.wrap_future(self._done)}, timeout=timeout)
        if not self._done.done():
            raise TimeoutError(f"the replay did not end within {timeout:g} s")
        return self._done.result()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop sending (idempotent); the fixture's teardown calls it."""
        self._stop.set()
        self._thread.join(timeout)


def _synthetic(seconds: float, rate_hz: float, performers: int, seed: int) -> list[np.ndarray]:
    from .capture.synthetic import synthetic_frames

    return synthetic_frames(seconds, rate_hz, performers=performers, seed=seed)


def _read_all(capture: Any) -> list[np.ndarray]:
    """Every frame of a capture path, one array per avatar (the order the replay sends them)."""
    from .capture.open import open_capture

    with open_capture(capture) as cap:
        frames = np.concatenate(list(cap.frames(batch_size=4096)) or
                                [np.zeros(0, FRAME_DTYPE)])
    avatars = sorted(set(frames["avatar"].tolist())) or [0]
    return [frames[frames["avatar"] == a] for a in avatars]


def start_replay(capture: Any = None, format: str = "calc", transport: str = "udp",
                 fps: float | None = None, speed: float = 1.0, loop: bool = False,
                 faults: Any = None, performers: int = 1, *, udp: tuple[str, int] | None = None,
                 seconds: float = DEFAULT_SECONDS, seed: int = 0,
                 wait_for_clients: int = 1, start_timeout: float = START_TIMEOUT_S,
                 **replay_options: Any) -> Replay:
    """Start a replay (what the ``mocap_replay`` fixture calls; stop it with ``stop()``).

    ``capture``: a path (CSV, .csv.gz, MCAP, BVH), a FRAME_DTYPE array, or a list of either
    (one per performer); None: ``seconds`` of the synthetic walk at ``fps`` (default 60 Hz)
    for ``performers`` performers. ``faults``: a ``replay.faults.FaultConfig`` or a dict of its
    fields (``{"drop": 0.05, "seed": 1}``). Other keywords go to ``ReplayServer`` (``frames``,
    ``max_speed``, ``start``, ...).
    """
    from .codecs.registry import FORMATS

    if format not in FORMATS:  # said now, not after the code under test bound its port
        raise ValueError(f"unknown format {format!r}; one of {', '.join(FORMATS)}")
    if faults is not None and not hasattr(faults, "probabilities"):
        from .replay.faults import FaultConfig

        faults = FaultConfig(**faults)
    if capture is None:
        captures: list[Any] = _synthetic(seconds, fps or DEFAULT_RATE_HZ, performers, seed)
        fps = fps or DEFAULT_RATE_HZ
        per: list[np.ndarray] = captures
    else:
        given = list(capture) if isinstance(capture, (list, tuple)) else [capture]
        if performers != 1 and len(given) == 1:  # one capture, played by N performers
            given = given * performers
        captures = [c if isinstance(c, np.ndarray) else os.fspath(c) for c in given]
        per = []
        for c in captures:
            per.extend([c] if isinstance(c, np.ndarray) else _read_all(c))
    sent = []
    for k, arr in enumerate(per):
        a = np.array(arr, dtype=FRAME_DTYPE, copy=True)
        a["avatar"] = k  # capture k goes out as avatar k
        sent.append(a)
    frames_opt = replay_options.get("frames")
    if frames_opt is not None:
        sent = [a[:frames_opt] for a in sent]
    frames = np.concatenate(sent) if sent else np.zeros(0, FRAME_DTYPE)
    options = {"format": format, "fps": fps, "speed": speed, "loop": loop, "faults": faults,
               **replay_options}
    return Replay(captures, frames, transport=transport, udp=udp, start_timeout=start_timeout,
                  wait_for_clients=wait_for_clients, options=options)


class Captures:
    """The ``mocap_capture`` fixture: ``bundled(name)`` / ``names`` and ``synth(...)`` paths."""

    def __init__(self, tmp: Path) -> None:
        self._tmp = tmp

    @property
    def names(self) -> list[str]:
        """The bundled captures' file names."""
        from importlib import resources

        from .capture.kinds import CaptureError, capture_kind

        names = []
        for p in resources.files("mocapstream.fixtures").iterdir():
            with contextlib.suppress(CaptureError):
                capture_kind(p.name)  # a capture by its name (the kinds table says)
                names.append(p.name)
        return sorted(names)

    def bundled(self, name: str = "walk-60hz.csv.gz") -> Path:
        """A bundled capture's path (``names`` lists them)."""
        from .fixtures import path

        return path(name)

    def synth(self, seconds: float = DEFAULT_SECONDS, rate: float = DEFAULT_RATE_HZ, *,
              performers: int = 1, lost_bursts: int | None = None, seed: int = 0,
              suffix: str = ".mcap") -> Path:
        """A synthetic capture in the test's temporary directory (what ``mocapstream synth``
        writes for the same arguments); a CSV of several performers puts avatar k in
        ``<stem>.avatar<k><suffix>``."""
        from .capture.synthetic import write_synthetic

        rate_tag = f"{rate:g}".replace(".", "_")
        path = self._tmp / (f"synth-{rate_tag}hz-{performers}p-{lost_bursts}l-s{seed}"
                            f"-{seconds:g}s{suffix}")
        if not path.exists():
            write_synthetic(path, seconds, rate, performers=performers,
                            lost_bursts=lost_bursts, seed=seed)
        return path


# --- the assertion helper -------------------------------------------------------------------

_NOT_CARRIED = "(the received frames do not carry it)"


def _segment_names() -> tuple[str, ...]:
    from .skeleton import AXIS_STUDIO

    return AXIS_STUDIO.names


def _components(field: str) -> str:
    return "xyzw" if field.endswith("quat") else "xyz"


def frames_diff(received: np.ndarray, sent: np.ndarray, *, atol: float = 1e-4,
                fields: Sequence[str] | None = None, allow_gaps: bool = False,
                max_lines: int = 20) -> list[str]:
    """What differs between what was received and what was sent, as readable lines (empty:
    they match). Frames pair by (avatar, frame number). Reported: per avatar, frames missing
    (gaps), frames received twice or never sent; per paired frame, each field / segment /
    component further than ``atol`` apart (NaN equals NaN). A field the received frames do not
    carry at all (all NaN: the wire format has no such value, e.g. sensors over BVH) is skipped
    and said so. ``allow_gaps``: missing frames are not a difference (a lossy stream)."""
    received = np.asarray(received)
    sent = np.asarray(sent)
    lines: list[str] = []
    names = _segment_names()
    fields = list(VALUE_FIELDS if fields is None else fields)
    avatars = sorted(set(sent["avatar"].tolist()) | set(received["avatar"].tolist()))
    pairs_r: list[np.ndarray] = []
    pairs_s: list[np.ndarray] = []
    for a in avatars:
        s = sent[sent["avatar"] == a]
        r = received[received["avatar"] == a]
        s_num, r_num = s["frame"], r["frame"]
        uniq, counts = np.unique(r_num, return_counts=True)
        missing = np.setdiff1d(s_num, r_num)
        extra = np.setdiff1d(r_num, s_num)
        twice = uniq[counts > 1]
        if len(r) != len(s) and not (allow_gaps and len(extra) == 0 and len(twice) == 0):
            lines.append(f"avatar {a}: received {len(r)} frames, sent {len(s)}")
        if len(missing) and not allow_gaps:
            lines.append(f"avatar {a}: {len(missing)} frames sent but not received (gaps): "
                         f"{_ranges(missing)}")
        if len(extra):
            lines.append(f"avatar {a}: {len(extra)} frames received but never sent: "
                         f"{_ranges(extra)}")
        if len(twice):
            lines.append(f"avatar {a}: frames received more than once: {_ranges(twice)}")
        # pair each sent frame with the first reception of its number
        first_r = {int(n): i for i, n in reversed(list(enumerate(r_num.tolist())))}
        idx = [(i, first_r[int(n)]) for i, n in enumerate(s_num.tolist()) if int(n) in first_r]
        if idx:
            si, ri = (np.array(x) for x in zip(*idx, strict=True))
            pairs_s.append(s[si])
            pairs_r.append(r[ri])
    if pairs_s:
        ps, pr = np.concatenate(pairs_s), np.concatenate(pairs_r)
        value_lines: list[str] = []
        for field in fields:
            got = pr[field].astype(np.float64)
            want = ps[field].astype(np.float64)
            if field != "lost" and np.isnan(got).all():
                lines.append(f"{field}: not compared {_NOT_CARRIED}")
                continue
            both_nan = np.isnan(got) & np.isnan(want)
            bad = ~((np.abs(got - want) <= atol) | both_nan)
            if field == "lost":
                bad = (got != want) & (got != 255) & (want != 255)  # 255: Lost unknown
            if not bad.any():
                continue
            where = np.argwhere(bad)
            frames_bad = len(np.unique(where[:, 0]))
            segs = sorted(set(where[:, 1].tolist()))
            seg_text = ", ".join(names[i] if i < len(names) else str(i) for i in segs[:8])
            value_lines.append(
                f"{field}: {int(bad.sum())} values differ by more than {atol:g} in "
                f"{frames_bad} frames, segments {seg_text}{' ...' if len(segs) > 8 else ''}")
            for w in where[: max(1, max_lines // max(1, len(fields)))]:
                k, seg = int(w[0]), int(w[1])
                comp = "" if len(w) < 3 else f".{_components(field)[int(w[2])]}"
                g, e = got[tuple(w)], want[tuple(w)]
                value_lines.append(
                    f"  avatar {int(ps['avatar'][k])} frame {int(ps['frame'][k])} "
                    f"{names[seg] if seg < len(names) else seg}{comp}: received {g:.6g}, "
                    f"sent {e:.6g} (off by {abs(g - e):.3g})")
        lines.extend(value_lines)
    if all(ln.endswith(_NOT_CARRIED) for ln in lines):
        return []  # nothing but notes: a match
    return lines


def _ranges(numbers: np.ndarray, most: int = 8) -> str:
    """``3-7, 12, 40-41`` (the first ``most`` runs)."""
    nums = sorted(int(n) for n in numbers)
    runs: list[list[int]] = []
    for n in nums:
        if runs and n == runs[-1][1] + 1:
            runs[-1][1] = n
        else:
            runs.append([n, n])
    text = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:most])
    return text + (f", ... ({len(runs) - most} more runs)" if len(runs) > most else "")


def assert_frames_match(received: Any, sent: Any, *, atol: float = 1e-4,
                        fields: Sequence[str] | None = None, allow_gaps: bool = False) -> None:
    """Assert that the code under test received what the replay sent (``replay.frames``): the
    same frames per avatar, no gaps (unless ``allow_gaps``), values within ``atol``. The
    failure lists which avatars, frames, segments and fields differ (``frames_diff``)."""
    __tracebackhide__ = True
    if isinstance(received, (list, tuple)):
        received = (np.concatenate([np.asarray(x) for x in received]) if received
                    else np.zeros(0, FRAME_DTYPE))
    lines = frames_diff(np.asarray(received), np.asarray(sent), atol=atol, fields=fields,
                        allow_gaps=allow_gaps)
    if lines:
        raise AssertionError("received frames differ from the frames sent:\n  "
                             + "\n  ".join(lines))


# --- the fixtures ---------------------------------------------------------------------------

@pytest.fixture
def mocap_replay() -> Iterator[Any]:
    """A factory of replays on 127.0.0.1 (``start_replay``'s arguments); each is stopped at
    the test's teardown, passed or failed."""
    started: list[Replay] = []

    def factory(*args: Any, **kwargs: Any) -> Replay:
        replay = start_replay(*args, **kwargs)
        started.append(replay)
        return replay

    try:
        yield factory
    finally:
        for replay in started:
            with contextlib.suppress(Exception):
                replay.stop()


@pytest.fixture
def mocap_capture(tmp_path_factory: pytest.TempPathFactory) -> Captures:
    """Paths of the bundled captures (``bundled(name)``) and of synthetic ones (``synth()``)."""
    return Captures(tmp_path_factory.mktemp("mocap"))


__all__ = ["Captures", "Replay", "assert_frames_match", "frames_diff", "mocap_capture",
           "mocap_replay", "start_replay"]
