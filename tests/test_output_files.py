"""Outputs: errors name the output, conversions appear only when complete, a recording replaces
an existing file only once its source is open, and losses before the recorder are said."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mocapstream.capture.csv import read_csv, write_csv
from mocapstream.capture.csv_columns import header_line
from mocapstream.capture.csv_text import format_rows
from mocapstream.capture.output_files import OutputError, StagedOutputs, check_output
from mocapstream.live.udp import kernel_drops

from .cli_helpers import ENV, free_port, start, wait_udp_bound
from .receiver_helpers import make_frames, packets


def run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mocapstream", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=ENV,
    )


def leftovers(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name.startswith("."))


def read_only_dir() -> Path:
    """A directory no one, root included, can create files in (sysfs' top)."""
    d = Path("/sys")
    try:
        fd = os.open(d / "mocapstream-probe", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except OSError:
        return d
    os.close(fd)  # pragma: no cover - an unusual machine
    os.unlink(d / "mocapstream-probe")
    pytest.skip("/sys is writable here")


# --- the Python pieces ---------------------------------------------------------------------


def test_check_output_names_the_output_for_each_kind_of_failure(tmp_path) -> None:
    cases = {
        tmp_path / "missing" / "take.csv": "does not exist",
        tmp_path: "is a directory",
        read_only_dir() / "take.mcap": "cannot create files",
    }
    for path, why in cases.items():
        with pytest.raises(OutputError) as err:
            check_output(path)
        assert str(err.value).startswith(str(path)) and why in str(err.value)
    existing = tmp_path / "old.csv"
    existing.write_text("x")
    with pytest.raises(FileExistsError, match="--overwrite"):
        check_output(existing)
    assert check_output(existing, overwrite=True) == existing
    assert leftovers(tmp_path) == []  # the write probe is gone again


def test_staged_outputs_appear_only_on_commit(tmp_path) -> None:
    final = tmp_path / "take.csv.gz"
    final.write_bytes(b"old")
    staging = StagedOutputs(overwrite=True)
    work = staging.stage(final)
    assert work.parent == tmp_path and work.name.endswith(".csv.gz") and work.name.startswith(".")
    work.write_bytes(b"new")
    assert final.read_bytes() == b"old"  # untouched until the new file is complete
    staging.commit()
    assert final.read_bytes() == b"new" and leftovers(tmp_path) == []

    staging = StagedOutputs(overwrite=True)
    staging.stage(final).write_bytes(b"half")
    staging.abort()
    assert final.read_bytes() == b"new" and leftovers(tmp_path) == []


def test_staged_outputs_refuse_a_file_that_appeared_meanwhile(tmp_path) -> None:
    final = tmp_path / "take.mcap"
    staging = StagedOutputs()
    staging.stage(final).write_bytes(b"ours")
    final.write_bytes(b"someone else's")
    with pytest.raises(FileExistsError):
        staging.commit()
    assert final.read_bytes() == b"someone else's" and leftovers(tmp_path) == []


def test_kernel_drops_counts_exactly_what_the_socket_lost() -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        if kernel_drops(rx) is None:
            pytest.skip("no /proc/net/udp on this system")
        assert kernel_drops(rx) == 0
        sent = 300
        for _ in range(sent):
            tx.sendto(b"x" * 1000, rx.getsockname())
        got = 0
        while True:
            try:
                rx.recv(2048)
            except BlockingIOError:
                break
            got += 1
        assert 0 < got < sent  # a 4 KiB buffer cannot hold 300 KB
        assert kernel_drops(rx) == sent - got  # loopback loses nothing else
    finally:
        rx.close()
        tx.close()


# --- convert ---------------------------------------------------------------------------------


def capture_csv(path: Path, n: int = 300) -> np.ndarray:
    frames = make_frames(n)
    write_csv(path, frames)
    return frames


def test_convert_that_fails_leaves_no_output_and_keeps_the_old_one(tmp_path) -> None:
    src = tmp_path / "bad.csv"
    frames = make_frames(3000)
    text = bytearray(header_line() + format_rows(frames).tobytes())
    lines = text.split(b"\n")
    lines[2500] = lines[2500].replace(b",", b",x", 1)  # a bad value deep in the file
    src.write_bytes(b"\n".join(lines))
    for out in ("out.csv", "out.mcap"):
        old = tmp_path / out
        old.write_bytes(b"previous conversion")
        r = run("convert", str(src), str(old), "--overwrite")
        assert r.returncode == 1 and "line 2501" in r.stderr and "Traceback" not in r.stderr
        assert old.read_bytes() == b"previous conversion"
        old.unlink()
        r = run("convert", str(src), str(old))
        assert r.returncode == 1 and not old.exists()
        assert leftovers(tmp_path) == []
    src.write_bytes(b"\n".join([*lines[:2500], b""]))  # mended: the retry needs no --overwrite
    r = run("convert", str(src), str(tmp_path / "out.mcap"))
    assert r.returncode == 0, r.stderr


#: ``mocapstream convert`` whose input stalls after its first batch until stdin closes, so that
#: a signal surely arrives mid-way.
STALLING_CONVERT = """
import sys
import mocapstream.capture.convert as convert

real = convert._batches


def stalling(*args, **kwargs):
    batches, estimate = real(*args, **kwargs)

    def gen():
        yield next(batches)
        sys.stdin.read()
        yield from batches

    return gen(), estimate


convert._batches = stalling
from mocapstream.cli import main

sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.parametrize("out", ["out.csv.gz", "out.mcap"])
def test_convert_interrupted_leaves_no_output(tmp_path, out, sig) -> None:
    src = tmp_path / "in.csv"
    capture_csv(src, 2100)
    dst = tmp_path / out
    dst.write_bytes(b"previous")
    proc = subprocess.Popen(
        [sys.executable, "-c", STALLING_CONVERT, "convert", str(src), str(dst), "--overwrite"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    try:
        deadline = time.monotonic() + 30
        while not any(p.name.endswith(".partial" + out[3:]) for p in tmp_path.iterdir()):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the conversion never started writing"
            time.sleep(0.02)  # polling for the working file
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=30)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    assert dst.read_bytes() == b"previous"
    assert leftovers(tmp_path) == []


def test_convert_output_errors_name_the_output(tmp_path) -> None:
    src = tmp_path / "in.csv"
    capture_csv(src, 10)
    # a directory that is not there or not writable: a failure (1); a directory as OUT, which
    # has no extension: a usage error (2)
    for dst, status in ((tmp_path / "no" / "out.mcap", 1), (tmp_path, 2),
                        (read_only_dir() / "out.csv", 1)):
        r = run("convert", str(src), str(dst) if dst != tmp_path else f"{dst}/")
        assert r.returncode == status and "Traceback" not in r.stderr
        assert str(dst) in r.stderr and str(src) not in r.stderr.replace(str(dst), "")


def test_convert_success_still_writes_every_avatar_file(tmp_path) -> None:
    from mocapstream.capture.mcap import McapWriter

    src = tmp_path / "two.mcap"
    with McapWriter(src) as w:
        w.write(make_frames(50, avatar=0))
        w.write(make_frames(40, avatar=3))
    r = run("convert", str(src), str(tmp_path / "out.csv"), "--json")
    assert r.returncode == 0, r.stderr
    files = json.loads(r.stdout)["files"]
    assert sorted(Path(p).name for p in files.values()) == ["out.avatar3.csv", "out.csv"]
    assert [len(np.concatenate(list(read_csv(p)))) for p in sorted(files.values())] == [40, 50]
    assert leftovers(tmp_path) == []


# --- record ----------------------------------------------------------------------------------


def test_record_overwrite_keeps_the_old_file_when_the_source_fails(tmp_path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        for name in ("old.mcap", "old.csv"):
            old = tmp_path / name
            old.write_bytes(b"yesterday's take")
            r = run("record", "--udp", f"127.0.0.1:{port}", "--out", str(old), "--overwrite")
            assert r.returncode == 1 and "cannot receive" in r.stderr, r.stderr
            assert old.read_bytes() == b"yesterday's take"
    assert leftovers(tmp_path) == []


def test_record_output_errors_come_first_and_name_the_output(tmp_path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))  # the source would fail too: the output is said first
        port = busy.getsockname()[1]
        for out, status in ((tmp_path / "no" / "take.csv", 1), (tmp_path, 2),
                            (read_only_dir() / "take.mcap", 1)):
            r = run("record", "--udp", f"127.0.0.1:{port}", "--out", str(out))
            assert r.returncode == status and "Traceback" not in r.stderr
            assert str(out) in r.stderr.splitlines()[0], r.stderr
            assert "cannot receive" not in r.stderr


def test_record_says_in_words_what_never_arrived(tmp_path) -> None:
    port = free_port()
    out = tmp_path / "take.csv"
    proc = start("record", "--udp", f"127.0.0.1:{port}", "--out", str(out), "--frames", "90")
    wait_udp_bound(port, proc)
    frames = make_frames(100)
    keep = np.ones(100, bool)
    keep[[10, 11, 12, 50, 70, 71, 72, 73, 74, 75]] = False  # 10 frames never sent
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for p in np.array(packets(frames), dtype=object)[keep]:
            tx.sendto(p, ("127.0.0.1", port))
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr  # a loss upstream is not the recorder's failure
    assert "INCOMPLETE: 10 frames never reached the recorder" in stderr
    assert len(np.concatenate(list(read_csv(out)))) == 90


def test_record_json_carries_the_loss_counts(tmp_path) -> None:
    port = free_port()
    out = tmp_path / "take.mcap"
    proc = start(
        "record", "--udp", f"127.0.0.1:{port}", "--out", str(out), "--frames", "95", "--json"
    )
    wait_udp_bound(port, proc)
    frames = make_frames(100)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for i, p in enumerate(packets(frames)):
            if i not in (3, 30, 31, 60, 99):
                tx.sendto(p, ("127.0.0.1", port))
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary["frames_written"] == 95
    assert summary["gaps"] == 4 and summary["complete"] is False  # 99 is not known missing
    assert summary["kernel_drops"] in (0, None)


def test_loss_words_say_where_frames_went() -> None:
    from mocapstream.cli.record import loss_words

    assert loss_words({"gaps": 0, "skipped_by_receiver": 0}) == []
    words = loss_words({"gaps": 1500, "kernel_drops": 1480, "dropped_by_zeromq": 0})
    assert len(words) == 1 and "1,500 frames never reached" in words[0]
    assert "kernel dropped 1,480 datagrams" in words[0]
    words = loss_words({"gaps": 7, "dropped_by_zeromq": 7, "skipped_by_receiver": 3})
    assert [w.split(":")[0] for w in words] == ["INCOMPLETE"] * 3
    assert "publisher dropped 7 frames" in words[1] and "3 frames arrived" in words[2]


def test_staged_files_get_the_mode_a_plain_open_would_give(tmp_path) -> None:
    old = os.umask(0o027)
    try:
        staging = StagedOutputs()
        staging.stage(tmp_path / "new.mcap").write_bytes(b"x")
        kept = tmp_path / "kept.csv"
        kept.write_bytes(b"old")
        os.chmod(kept, 0o644)
        overwrite = StagedOutputs(overwrite=True)
        overwrite.stage(kept).write_bytes(b"new")
        staging.commit()
        overwrite.commit()
    finally:
        os.umask(old)
    assert (tmp_path / "new.mcap").stat().st_mode & 0o777 == 0o640  # 0o666 less the umask
    assert kept.stat().st_mode & 0o777 == 0o644  # a replaced file keeps its mode


def test_kernel_drops_alone_are_said_too() -> None:
    from mocapstream.cli.record import loss_words

    words = loss_words({"gaps": 0, "kernel_drops": 12})
    assert len(words) == 1 and words[0].startswith("INCOMPLETE: the kernel dropped 12 datagrams")


def test_convert_of_a_capture_without_frames_writes_nothing_and_says_so(tmp_path) -> None:
    src = tmp_path / "empty.csv"
    src.write_bytes(header_line())
    for out in ("out.mcap", "out.csv"):
        r = run("convert", str(src), str(tmp_path / out))
        assert r.returncode == 1 and "holds no frames" in r.stderr, r.stderr
        assert not (tmp_path / out).exists() and leftovers(tmp_path) == []
