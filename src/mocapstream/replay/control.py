"""The replay server's answers to MocapApi's remote commands (docs/PROTOCOL.md, "Remote commands").

Each TCP client gets a ``ClientControl``: it cuts the command frames out of what the client sends
(``codecs.framer``), answers each with a Response then a Result (``TimeStamp`` always present),
and acts where a command means something for a replay: ``StopCapture`` pauses the stream to that
client and ``StartCapture`` resumes it. Recording is the server's, as in Axis Studio
(``Takes``): ``StartRecored`` from any client starts the one take, which records every packet
the server streams to ``<record_dir>/<TakeName>.mcap`` whoever is connected, until
``StopRecored`` from any client or the end of the replay; ``RecordStarted`` / ``RecordFinished``
go to every connected client. The other known commands are acknowledged and logged; an unknown
one, or one we refuse, gets a Result with code ``command.FAILURE`` and a message. Runs on the
event loop; a take is written by its own thread (the sending thread only queues packets, up to
``TAKE_QUEUE_PACKETS``) and closed in a worker thread, so the loop never waits for the disk.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..codecs import command as cmd
from ..codecs.errors import DecodeError
from ..codecs.framer import Framer
from ..codecs.registry import FORMATS

log = logging.getLogger("mocapstream.replay")

#: The file a take is recorded to, in ``record_dir``.
TAKE_SUFFIX = ".mcap"
#: Packets a take queues for its writer thread at most; one more is dropped and counted
#: (``dropped``, said in RecordFinished and the summary) rather than held.
TAKE_QUEUE_PACKETS = 4096


def _timestamp() -> float:
    return time.time()


def take_problem(name: Any) -> str | None:
    """Why ``name`` cannot name a take file (None: it can). A take is a plain file name in the
    record directory: no path separators, no ``..``, not empty."""
    if not isinstance(name, str) or not name.strip():
        return "TakeName must be a non-empty string"
    if "/" in name or "\\" in name or ".." in name or "\0" in name:
        return f"TakeName {name!r} must be a plain file name (no path separators, no '..')"
    return None


class TakeRecorder:
    """Writes the packets the server streams to an MCAP capture, on its own thread.

    ``put`` (the sending thread) never waits: at most ``max_queued`` packets wait for the
    writer; one more is dropped and counted in ``dropped``. ``close`` waits for the writer and
    the file, so call it off the event loop (``Takes`` does, in a worker thread)."""

    def __init__(self, path: Path, format: str, *, max_queued: int | None = None) -> None:
        from ..capture.open import create_capture

        self.path = path
        self.codec = FORMATS[format]
        self.max_queued = TAKE_QUEUE_PACKETS if max_queued is None else int(max_queued)
        if self.max_queued < 1:
            raise ValueError(f"max_queued must be at least 1, got {max_queued!r}")
        self.sink = create_capture(path)  # refuses an existing file
        self.frames = 0  # written (the writer thread)
        self.undecodable = 0
        self.offered = 0  # packets put (the sending thread)
        self.dropped = 0  # of those, dropped: the queue was full
        self._items: deque[tuple[bytes, int, int]] = deque()
        self._cv = threading.Condition()
        self._closing = False
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="mocapstream-take", daemon=True)
        self._thread.start()

    @property
    def queued(self) -> int:
        return len(self._items)

    def put(self, packet: bytes) -> None:
        """Queue one packet as streamed, or count it dropped when the queue is full."""
        mono, wall = time.monotonic_ns(), time.time_ns()
        with self._cv:
            self.offered += 1
            if self._closing or len(self._items) >= self.max_queued:
                self.dropped += 1
                return
            self._items.append((packet, mono, wall))
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._items and not self._closing:
                    self._cv.wait()
                if not self._items:  # closing, and all written
                    return
                batch = list(self._items)
                self._items.clear()
            if self._error is None:
                try:
                    self._write(batch)
                except BaseException as exc:  # a full disk: said in RecordFinished, no crash
                    self._error = exc

    def _write(self, batch: list[tuple[bytes, int, int]]) -> None:
        from ..codecs.bvh_convert import pose_array_to_frames

        codec = self.codec
        for packet, mono, wall in batch:
            try:
                recs = codec.decode(packet, allow_nonfinite=True)
            except DecodeError:  # a damaged packet (--faults): streamed, but not a frame
                self.undecodable += 1
                continue
            if codec.poses:
                recs = pose_array_to_frames(recs, skeleton=codec.skeleton())
            recs["recv_mono_ns"] = mono
            recs["recv_wall_ns"] = wall
            self.sink.write(recs)
            self.frames += len(recs)

    def close(self) -> str | None:
        """Write what is queued, finish the file; the error that stopped the writing, if any.
        Blocks until the file is complete: not for the event loop."""
        with self._cv:
            self._closing = True
            self._cv.notify()
        self._thread.join()
        try:
            self.sink.close()
        except Exception as exc:
            self._error = self._error or exc
        return None if self._error is None else str(self._error)


class Takes:
    """The server's recording: at most one take at a time, whoever started it.

    ``start`` and ``stop`` run on the event loop. The fan-out hands the recorder every packet
    it streams (``TcpFanout.set_recorder``), with clients or without; ``stop`` detaches it at
    once and closes the file in a worker thread, then says ``RecordFinished`` to every client.
    """

    def __init__(self, format: str, record_dir: Path | None, fanout: Any) -> None:
        self.format = format
        self.record_dir = record_dir
        self.fanout = fanout
        self.recorder: TakeRecorder | None = None
        self.take: str | None = None
        self.started_by: str | None = None
        self.finished: list[dict] = []
        self._closing: set[asyncio.Future] = set()

    def start(self, name: Any, by: str) -> tuple[int, str]:
        """StartRecored: the Result's code and message (RecordStarted is sent on success)."""
        if self.record_dir is None:
            return cmd.FAILURE, "recording is off: the replay was started without --record-dir"
        if self.recorder is not None:
            return cmd.FAILURE, (f"already recording take {self.take!r} (started by "
                                 f"{self.started_by}): StopRecored ends it first")
        problem = take_problem(name)
        if problem is not None:
            return cmd.FAILURE, problem
        path = self.record_dir / f"{name}{TAKE_SUFFIX}"
        try:
            rec = TakeRecorder(path, self.format)
        except (OSError, ValueError) as exc:
            return cmd.FAILURE, f"cannot record to {path}: {exc}"
        self.recorder, self.take, self.started_by = rec, name, by
        self.fanout.set_recorder(rec)
        log.info("replay: recording take %r to %s (started by %s)", name, path, by)
        self.notify_all(cmd.Notify("RecordStarted", {"TakeName": name, "Path": str(path)}),
                        after=True)
        return cmd.SUCCESS, f"recording to {path}"

    def stop(self, reason: str, *,
             then: Callable[[dict], None] | None = None) -> asyncio.Future | None:
        """End the take (None: none is running): detached now, closed in a worker thread; the
        future gives the RecordFinished body once the file is complete. ``then(body)`` runs
        before RecordFinished is sent (the StopRecored Result goes first to its client)."""
        rec, name = self.recorder, self.take
        if rec is None:
            return None
        self.fanout.set_recorder(None)
        self.recorder = self.take = self.started_by = None
        loop = asyncio.get_running_loop()

        async def finish() -> dict:
            error = await loop.run_in_executor(None, rec.close)
            body = self._finished(name, rec, error, reason)
            if then is not None:
                then(body)
            self.notify_all(cmd.Notify("RecordFinished", body))
            return body

        fut = asyncio.ensure_future(finish())
        self._closing.add(fut)
        fut.add_done_callback(self._closing.discard)
        return fut

    async def wait_closed(self, reason: str) -> None:
        """End the running take, if any, and wait for every take being closed (server stop)."""
        self.stop(reason)
        while pending := [f for f in self._closing if not f.done()]:
            await asyncio.gather(*pending, return_exceptions=True)

    def close_now(self, reason: str) -> None:
        """The last resort when there is no loop to wait on: close the take here."""
        rec, name = self.recorder, self.take
        if rec is None:
            return
        self.fanout.set_recorder(None)
        self.recorder = self.take = self.started_by = None
        self._finished(name, rec, rec.close(), reason)

    def _finished(self, name: str | None, rec: TakeRecorder, error: str | None,
                  reason: str) -> dict:
        body: dict = {"TakeName": name, "Path": str(rec.path), "Frames": rec.frames,
                      "Dropped": rec.dropped}
        if error:
            body["Error"] = error
        self.finished.append({"take": name, "path": str(rec.path), "frames": rec.frames,
                              "packets": rec.offered, "dropped": rec.dropped,
                              "undecodable": rec.undecodable, "error": error, "ended": reason})
        level = logging.WARNING if error or rec.dropped else logging.INFO
        log.log(level, "replay: take %r ended (%s): %d frames to %s, %d dropped%s", name,
                reason, rec.frames, rec.path, rec.dropped, f", error: {error}" if error else "")
        return body

    def notify_all(self, note: cmd.Notify, *, after: bool = False) -> None:
        """Send ``note`` to every connected client (``after``: once the current read's replies
        are out, so that the client that asked gets its Result first)."""
        def send() -> None:
            for control in list(self.fanout.controls):
                control.notify(note)

        if after:
            asyncio.get_running_loop().call_soon(send)
        else:
            send()

    def as_dict(self) -> dict:
        rec = self.recorder
        return {"recording": self.take,
                "frames": None if rec is None else rec.frames,
                "dropped": None if rec is None else rec.dropped}


class ClientControl:
    """Commands from one client: cut, answered, acted on, counted."""

    def __init__(self, client: Any, format: str, takes: Takes) -> None:
        self.client = client
        self.format = format
        self.takes = takes
        # a client sends command frames only: cut them with a binary framer whatever the
        # stream's format (a text format's framer cuts at "||")
        self._framer = Framer(format if not FORMATS[format].text else
                              next(c.name for c in FORMATS.values() if not c.text))
        self.commands: Counter[str] = Counter()  # received, by name
        self.replies: Counter[str] = Counter()  # sent, by Type
        self.failures = 0  # Results with a failure code
        self.errors: Counter[str] = Counter()  # undecodable command frames, by kind

    @property
    def address(self) -> str:
        addr = self.client.address
        return f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) else str(addr)

    def feed(self, data: bytes) -> list[bytes]:
        """What the client sent -> the reply frames to send back now, in order (a StopRecored's
        Result follows once its take's file is complete)."""
        self._framer.feed(data)
        out: list[bytes] = []
        for frame in self._framer.take_commands():
            try:
                msg = cmd.decode_message(frame)
            except DecodeError as exc:
                self.errors[exc.kind] += 1
                log.warning("replay: undecodable command frame from %s (%s)",
                            self.address, exc.kind)
                continue
            if not isinstance(msg, cmd.Command):
                self.errors["not-a-command"] += 1
                continue
            out += self._answer(msg)
        for kind, n in self._framer.errors.items():
            self.errors[kind] = n
        return out

    def _reply(self, msg: cmd.Message) -> bytes:
        self.replies[type(msg).__name__] += 1
        if isinstance(msg, cmd.Result) and not msg.ok:
            self.failures += 1
        return cmd.encode_message(msg)

    def notify(self, note: cmd.Notify) -> None:
        """A notification to this client (the server's recording changed)."""
        if not self.client.closed:
            self.client.send_reply(self._reply(note))

    def _result(self, c: cmd.Command, code: int, message: str) -> bytes:
        log.info("replay: %s from %s (Index %d): code %d, %s", c.name, self.address, c.index,
                 code, message)
        return self._reply(cmd.Result(c.name, c.index, code, message, _timestamp()))

    def _answer(self, c: cmd.Command) -> list[bytes]:
        self.commands[c.name] += 1
        out = [self._reply(cmd.Response(c.name, c.index))]
        code, message = cmd.SUCCESS, "ok"
        if c.name not in cmd.COMMANDS:
            code, message = cmd.FAILURE, f"unknown command {c.name!r}"
        elif c.name == "StopCapture":
            self.client.set_paused(True)
            message = "stream paused"
        elif c.name == "StartCapture":
            self.client.set_paused(False)
            message = "stream resumed"
        elif c.name == "StartRecored":
            code, message = self.takes.start(c.fields.get("TakeName"), self.address)
        elif c.name == "StopRecored":
            name = self.takes.take
            if self.takes.stop(f"StopRecored from {self.address}",
                               then=lambda body: self._stopped(c, name, body)) is not None:
                return out  # the Result follows once the file is complete
            code, message = cmd.FAILURE, "not recording"
        out.append(self._result(c, code, message))
        return out

    def _stopped(self, c: cmd.Command, name: str | None, body: dict) -> None:
        if body.get("Error"):
            code, message = cmd.FAILURE, f"take {name!r} failed: {body['Error']}"
        else:
            code, message = cmd.SUCCESS, f"recorded {body['Frames']} frames to {body['Path']}"
            if body["Dropped"]:
                message += f" ({body['Dropped']} dropped: the writer fell behind)"
        if not self.client.closed:
            self.client.send_reply(self._result(c, code, message))

    def as_dict(self) -> dict:
        return {"commands": dict(self.commands), "replies": dict(self.replies),
                "failures": self.failures, "errors": dict(self.errors)}


def totals(controls: list[ClientControl], takes: Takes | None = None) -> dict:
    """The summary's ``tcp.commands``: every command and reply, summed over the clients, and
    the server's takes."""
    commands: Counter[str] = Counter()
    replies: Counter[str] = Counter()
    errors: Counter[str] = Counter()
    for c in controls:
        commands.update(c.commands)
        replies.update(c.replies)
        errors.update(c.errors)
    return {"received": sum(commands.values()), "by_command": dict(commands),
            "replies": dict(replies), "failures": sum(c.failures for c in controls),
            "errors": dict(errors),
            "takes": [] if takes is None else list(takes.finished),
            "recording": None if takes is None else takes.take}


__all__ = ["TAKE_QUEUE_PACKETS", "TAKE_SUFFIX", "ClientControl", "TakeRecorder", "Takes",
           "take_problem", "totals"]
