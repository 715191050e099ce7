"""CURVE keys, allow directories and address filters, over real ZeroMQ on 127.0.0.1.

"Receives none" is shown in the same run as "receives all": the frames go out once the
authorised subscriber is in and the publisher counted the others' refusals; once the authorised
one has every frame, the refused ones have none.
"""

from __future__ import annotations

import logging
import os
import shutil
import stat
from pathlib import Path

import numpy as np
import pytest

from mocapstream.record import empty_frames
from mocapstream.zmq import Publisher, subscribe_blocking
from mocapstream.zmq.keys import KeyFileError, generate_keys, load_public, load_secret

ANY = "tcp://127.0.0.1:*"


def frames(n: int) -> np.ndarray:
    f = empty_frames(n)
    f["frame"] = np.arange(n)
    f["recv_wall_ns"] = 1_000 + np.arange(n)
    f["joint_posi"] = np.arange(n)[:, None, None] * 0.25
    f["bone_quat"] = np.random.default_rng(7).normal(size=f["bone_quat"].shape)
    return f


def read_all(sub, n: int, timeout: float = 10.0) -> np.ndarray:
    parts, have = [], 0
    while have < n:
        b = sub.read(n - have, timeout=timeout)
        parts.append(b)
        have += len(b)
    return np.concatenate(parts)


def received_now(sub) -> int:
    """What a subscription holds without waiting (a drain, no timeout to hope on)."""
    try:
        return len(sub.read(1 << 20, timeout=0))
    except TimeoutError:
        return 0


@pytest.fixture
def keys(tmp_path: Path) -> dict[str, tuple[Path, Path]]:
    """A server pair, a listed client, an unlisted client; allow dir holds the listed key."""
    out = {
        "server": generate_keys(tmp_path / "server", "server"),
        "good": generate_keys(tmp_path / "good", "good"),
        "stranger": generate_keys(tmp_path / "stranger", "stranger"),
    }
    allow = tmp_path / "allow"
    allow.mkdir()
    shutil.copy(out["good"][0], allow / "good.key")
    return out


def test_key_files_have_owner_only_secrets_whatever_the_umask(tmp_path: Path) -> None:
    old = os.umask(0)  # everything world-writable by default: the code must not rely on it
    try:
        public, secret = generate_keys(tmp_path / "k", "lab1")
    finally:
        os.umask(old)
    assert (public.name, secret.name) == ("lab1.key", "lab1.key_secret")
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    assert stat.S_IMODE(public.stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "k").stat().st_mode) == 0o700
    pub, sec = load_secret(secret)
    assert load_public(public) == pub and len(sec) == 40
    assert sorted(p.name for p in (tmp_path / "k").iterdir()) == ["lab1.key", "lab1.key_secret"]
    with pytest.raises(FileExistsError):
        generate_keys(tmp_path / "k", "lab1")
    assert load_public(public) == pub  # kept
    generate_keys(tmp_path / "k", "lab1", overwrite=True)
    assert load_public(public) != pub
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600


def test_only_the_listed_key_receives_and_refusals_are_counted_and_logged_once(
    keys: dict, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="mocapstream.zmq.security")
    server_pub = keys["server"][0]
    pub = Publisher(ANY, curve_secret=keys["server"][1], curve_allow=tmp_path / "allow")
    good = subscribe_blocking(pub.endpoint, curve_secret=keys["good"][1],
                              curve_server_key=server_pub)
    stranger = subscribe_blocking(pub.endpoint, curve_secret=keys["stranger"][1],
                                  curve_server_key=server_pub)
    plain = subscribe_blocking(pub.endpoint)
    try:
        assert pub.wait_for_subscriber(10)
        assert pub.wait_for_refusals(1, 10, reason="unlisted-key")
        assert pub.wait_for_refusals(1, 10, reason="no-key"), str(pub.stats())
        sent = frames(500)
        pub.publish(sent[:250], name="Alice")
        pub.publish(sent[250:], name="Alice")
        got = read_all(good, 500)
        np.testing.assert_array_equal(got["frame"], sent["frame"])
        np.testing.assert_array_equal(got["joint_posi"], sent["joint_posi"])
        np.testing.assert_array_equal(got["bone_quat"], sent["bone_quat"])
        assert good.stats()["dropped"] == 0 and good.stats()["refused"] == 0
        assert received_now(stranger) == 0 and stranger.stats()["received"] == 0
        assert received_now(plain) == 0 and plain.stats()["received"] == 0
        for refused in (stranger, plain):  # each saw its refusal (a monitor event, queued)
            with pytest.raises(TimeoutError):
                refused.read(1, timeout=0.5)
            assert refused.stats()["refused"] >= 1 and refused.stats()["received"] == 0
        # the same stranger again: counted again, not logged again
        again = subscribe_blocking(pub.endpoint, curve_secret=keys["stranger"][1],
                                   curve_server_key=server_pub)
        assert pub.wait_for_refusals(2, 10, reason="unlisted-key")
        again.close()
        s = pub.stats()
        assert s["security"] == "curve" and s["allowed_keys"] == 1
        assert s["refused_by_reason"]["unlisted-key"] >= 2
        assert s["refused_by_reason"]["no-key"] >= 1
        assert s["refused"] == sum(s["refused_by_reason"].values())
        stranger_key = load_public(keys["stranger"][0]).decode()
        lines = [r.getMessage() for r in caplog.records]
        assert sum(stranger_key in m for m in lines) == 1, lines
        assert sum("without CURVE keys" in m for m in lines) == 1, lines
        assert not any(load_public(keys["good"][0]).decode() in m for m in lines)
    finally:
        for s in (good, stranger, plain):
            s.close()
        pub.close(0)


def test_a_key_added_to_the_allow_directory_is_let_in_without_a_restart(
    keys: dict, tmp_path: Path
) -> None:
    allow = tmp_path / "allow"
    server_pub = keys["server"][0]
    pub = Publisher(ANY, curve_secret=keys["server"][1], curve_allow=allow)
    try:
        first = subscribe_blocking(pub.endpoint, curve_secret=keys["stranger"][1],
                                   curve_server_key=server_pub)
        assert pub.wait_for_refusals(1, 10, reason="unlisted-key")
        first.close()
        shutil.copy(keys["stranger"][0], allow / "stranger.key")
        assert pub.security is not None
        assert pub.security.wait(lambda s: s["allowed_keys"] == 2, 10)
        assert pub.stats()["key_reloads"] >= 1
        now = subscribe_blocking(pub.endpoint, curve_secret=keys["stranger"][1],
                                 curve_server_key=server_pub)
        assert pub.wait_for_subscriber(10)
        pub.publish(frames(10))
        np.testing.assert_array_equal(read_all(now, 10)["frame"], np.arange(10))
        now.close()
        (allow / "stranger.key").unlink()  # and taken away again
        assert pub.security.wait(lambda s: s["allowed_keys"] == 1, 10)
    finally:
        pub.close(0)


def test_a_secret_others_can_read_is_refused_before_any_socket(keys: dict,
                                                                tmp_path: Path) -> None:
    secret = keys["server"][1]
    os.chmod(secret, 0o644)
    with pytest.raises(KeyFileError, match="0644"):
        Publisher(ANY, curve_secret=secret, curve_allow=tmp_path / "allow")
    with pytest.raises(KeyFileError, match="chmod 600"):
        subscribe_blocking("tcp://127.0.0.1:9", curve_secret=secret,
                           curve_server_key=keys["good"][0])
    os.chmod(secret, 0o640)
    with pytest.raises(KeyFileError, match="0640"):
        load_secret(secret)


def test_key_file_mistakes_are_typed_errors_naming_the_file(keys: dict, tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.key"
    garbage.write_text("not a certificate\n")
    os.chmod(garbage, 0o600)
    short = tmp_path / "short.key"
    short.write_text('curve\n    public-key = "abc"\n')
    cases = [
        (lambda: load_secret(tmp_path / "missing.key_secret"), "no such key file"),
        (lambda: load_secret(garbage), "not a ZeroMQ certificate"),
        (lambda: load_secret(keys["good"][0]), "holds no secret key"),  # a public file
        (lambda: load_public(keys["good"][1]), "is a secret key file"),  # a secret as server key
        (lambda: load_public(short), "not a 40-character"),
        (lambda: load_public(tmp_path), "is a directory"),
        (lambda: Publisher(ANY, curve_secret=keys["server"][1], curve_allow=garbage),
         "not a directory"),
    ]
    for call, words in cases:
        with pytest.raises(KeyFileError, match=words):
            call()
    with pytest.raises(ValueError, match="go together"):
        Publisher(ANY, curve_secret=keys["server"][1])
    with pytest.raises(ValueError, match="go together"):
        subscribe_blocking("tcp://127.0.0.1:9", curve_secret=keys["good"][1])


def test_with_curve_any_address_binds_without_allow_remote(keys: dict, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not a loopback"):
        Publisher("tcp://0.0.0.0:*")
    pub = Publisher("tcp://0.0.0.0:*", curve_secret=keys["server"][1],
                    curve_allow=tmp_path / "allow")
    try:
        assert pub.endpoint.startswith("tcp://0.0.0.0:")
    finally:
        pub.close(0)


def test_without_security_nothing_is_added() -> None:
    import threading

    before = threading.active_count()
    pub = Publisher(ANY)
    try:
        assert pub.security is None
        assert threading.active_count() == before
        assert set(pub.stats()) == {"endpoint", "frames_sent", "messages_sent", "sndhwm"}
        with pytest.raises(ValueError, match="refuses nobody"):
            pub.wait_for_refusals(1, 0)
    finally:
        pub.close(0)


def test_allow_lets_listed_addresses_in_and_refuses_the_others() -> None:
    pub = Publisher(ANY, allow=["127.0.0.1"])
    port = pub.endpoint.rsplit(":", 1)[1]
    inside = subscribe_blocking(pub.endpoint)
    outside = subscribe_blocking(f"tcp://127.0.0.2:0;127.0.0.1:{port}")  # from 127.0.0.2
    try:
        assert pub.wait_for_subscriber(10)
        assert pub.wait_for_refusals(1, 10, reason="address")
        pub.publish(frames(100))
        np.testing.assert_array_equal(read_all(inside, 100)["frame"], np.arange(100))
        assert received_now(outside) == 0 and outside.stats()["received"] == 0
        s = pub.stats()
        assert s["security"] == "addresses" and s["allowed_addresses"] == ["127.0.0.1"]
        assert s["refused_by_reason"] == {"address": s["refused"]}
    finally:
        inside.close()
        outside.close()
        pub.close(0)


def test_allow_without_the_address_refuses_it() -> None:
    pub = Publisher(ANY, allow=["10.9.9.9"])
    sub = subscribe_blocking(pub.endpoint)
    try:
        assert pub.wait_for_refusals(1, 10, reason="address")
        assert not pub.wait_for_subscriber(0)
    finally:
        sub.close()
        pub.close(0)
    with pytest.raises(ValueError, match="not an IP address"):
        Publisher(ANY, allow=["lab-pc"])
