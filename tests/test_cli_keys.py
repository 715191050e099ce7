"""``mocapstream keys generate`` and the CURVE options of publish, subscribe and record --zmq,
as the command line and as real processes on 127.0.0.1."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import socket
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from mocapstream.cli import main
from mocapstream.cli.contract import EXIT_FAILURE, EXIT_USAGE
from mocapstream.synth import generate
from mocapstream.zmq import subscribe
from mocapstream.zmq.keys import load_public, load_secret

from .cli_helpers import ENV, free_port


def test_keys_generate_writes_a_pair_with_an_owner_only_secret(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    assert main(["keys", "generate", str(tmp_path / "k"), "--name", "lab1", "--json"]) == 0
    out, err = capfd.readouterr()
    got = json.loads(out)
    assert (got["command"], got["type"], got["name"]) == ("keys", "summary", "lab1")
    public, secret = Path(got["public"]), Path(got["secret"])
    assert (public, secret) == (tmp_path / "k" / "lab1.key", tmp_path / "k" / "lab1.key_secret")
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    assert load_public(public).decode() == got["public_key"] == load_secret(secret)[0].decode()
    # an existing pair is kept unless --overwrite
    assert main(["keys", "generate", str(tmp_path / "k"), "--name", "lab1"]) == EXIT_USAGE
    _, err = capfd.readouterr()
    assert err.count("\n") == 1 and "--overwrite" in err, err
    assert load_public(public).decode() == got["public_key"]
    assert main(["keys", "generate", str(tmp_path / "k"), "--name", "lab1", "--overwrite"]) == 0
    out, _ = capfd.readouterr()
    assert str(secret) in out and "keep it on this machine" in out
    assert load_public(public).decode() != got["public_key"]


def test_keys_generate_into_a_file_says_it_is_not_a_directory(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    file = tmp_path / "notes.txt"
    file.write_text("keep me\n")
    for extra in ([], ["--overwrite"]):  # --overwrite does not make a file a directory
        assert main(["keys", "generate", str(file), "--name", "lab1", *extra]) == EXIT_USAGE
        _, err = capfd.readouterr()
        assert err.count("\n") == 1 and f"{file}: not a directory" in err, err
        assert "--overwrite" not in err
    assert file.read_text() == "keep me\n"


@pytest.mark.parametrize("name, says", [("", "an empty key name"), ("  ", "an empty key name"),
                                         ("../x", "give a plain file name")])
def test_keys_generate_refuses_a_name_that_is_no_file_name(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], name: str, says: str
) -> None:
    assert main(["keys", "generate", str(tmp_path / "k"), "--name", name]) == EXIT_USAGE
    _, err = capfd.readouterr()
    assert err.count("\n") == 1 and says in err, err
    assert not (tmp_path / "k").exists() or list((tmp_path / "k").iterdir()) == []


def test_publish_skips_a_bad_key_file_in_the_allow_directory(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """A public key in Z85 characters whose value overflows (``struct.error`` in z85.decode)
    is one skipped file, not a traceback."""
    assert main(["keys", "generate", str(tmp_path), "--name", "server"]) == 0
    allow = tmp_path / "allow"
    allow.mkdir()
    (allow / "overflow.key").write_text('curve\n    public-key = "' + "#" * 40 + '"\n')
    capfd.readouterr()
    status = main(["publish", "--udp", "127.0.0.1:0", "--bind", "tcp://127.0.0.1:0",
                   "--curve-secret", str(tmp_path / "server.key_secret"),
                   "--curve-allow", str(allow), "--duration", "0.1", "--json"])
    out, err = capfd.readouterr()
    assert status == 0 and "Traceback" not in err, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["published"]["bad_key_files"] == 1
    assert summary["published"]["allowed_keys"] == 0


def test_publish_refuses_a_secret_others_can_read(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    assert main(["keys", "generate", str(tmp_path), "--name", "server"]) == 0
    (tmp_path / "allow").mkdir()
    secret = tmp_path / "server.key_secret"
    os.chmod(secret, 0o644)
    capfd.readouterr()
    status = main(["publish", "--udp", "127.0.0.1:0", "--bind", "tcp://0.0.0.0:0",
                   "--curve-secret", str(secret), "--curve-allow", str(tmp_path / "allow")])
    _, err = capfd.readouterr()
    assert status == EXIT_FAILURE
    assert err.count("\n") == 1 and err.startswith("mocapstream publish: ") and "0644" in err
    # and a server key that is really a secret, on the subscribing side
    os.chmod(secret, 0o600)
    status = main(["subscribe", "tcp://127.0.0.1:9", "--curve-secret", str(secret),
                   "--curve-server-key", str(secret)])
    _, err = capfd.readouterr()
    assert status == EXIT_FAILURE and "is a secret key file" in err and err.count("\n") == 1


def _cli(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "mocapstream", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV)


async def test_a_curve_publisher_on_every_interface_serves_listed_keys_only(
    tmp_path: Path
) -> None:
    """publish binds 0.0.0.0 with CURVE and without --bind-any; subscribe and record --zmq with
    a listed key get their frames; a plain subscriber is refused and publish's JSON counts it."""
    from mocapstream import ReplayServer

    for name in ("server", "viewer"):
        assert main(["keys", "generate", str(tmp_path / name), "--name", name]) == 0
    allow = tmp_path / "allow"
    allow.mkdir()
    shutil.copy(tmp_path / "viewer" / "viewer.key", allow)
    client = ["--curve-secret", str(tmp_path / "viewer" / "viewer.key_secret"),
              "--curve-server-key", str(tmp_path / "server" / "server.key")]
    udp, zport = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    url = f"tcp://127.0.0.1:{zport}"
    pub = _cli("publish", "--udp", f"127.0.0.1:{udp}", "--bind", f"tcp://0.0.0.0:{zport}",
               "--curve-secret", str(tmp_path / "server" / "server.key_secret"),
               "--curve-allow", str(allow), "--json")
    watcher = _cli("subscribe", url, "--frames", "300", "--json", *client)
    rec = _cli("record", "--zmq", url, "--frames", "300", "--out", str(tmp_path / "t.mcap"),
               "--json", *client)
    try:
        line = await asyncio.wait_for(asyncio.to_thread(pub.stderr.readline), 30)
        assert "CURVE: 1 keys allowed" in line, line
        async with ReplayServer(generate(480, 240.0, seed=3), udp=("127.0.0.1", udp),
                                fps=1000.0, loop=True):
            plain = subscribe(url)  # no key: refused, and nothing arrives
            out, err = await asyncio.to_thread(watcher.communicate, timeout=60)
            assert watcher.returncode == 0, err
            rout, rerr = await asyncio.to_thread(rec.communicate, timeout=60)
            assert rec.returncode == 0, rerr

            def refused() -> dict:  # publish's progress lines, until one counts the refusal
                for text in pub.stdout:
                    published = json.loads(text).get("published", {})
                    if published.get("refused_by_reason", {}).get("no-key"):
                        return published
                raise AssertionError("publish ended without counting the refusal")

            published = await asyncio.wait_for(asyncio.to_thread(refused), 60)
            assert plain.stats()["received"] == 0
            plain.close()
    finally:
        pub.terminate()
        watcher.kill()
        rec.kill()
        rest, perr = pub.communicate(timeout=30)
    assert pub.returncode == 0, perr
    assert published["security"] == "curve" and published["allowed_keys"] == 1
    summary = json.loads(rest.strip().splitlines()[-1])
    assert summary["type"] == "summary" and summary["published"]["refused"] >= 1
    watched = json.loads(out.strip().splitlines()[-1])
    assert watched["receiver"]["frames"] >= 300 and watched["receiver"]["dropped"] == 0
    assert watched["receiver"]["refused_by_publisher"] == 0
    recorded = json.loads(rout.strip().splitlines()[-1])
    assert recorded["frames"] == 300
