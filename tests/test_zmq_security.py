"""CURVE keys, allow directories and address filters, over real ZeroMQ on 127.0.0.1.

"Receives none" is shown in the same run as "receives all": the frames go out once the
authorised subscriber is in and the publisher counted the others' refusals; once the authorised
one has every frame, the refused ones have none.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import stat
import threading
import time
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
        # libzmq sees a plain client as a mechanism mismatch, or (when the client spots it
        # first and hangs up) as NO_DETAIL with EPIPE: either path is "no-key"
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
        assert set(s["refused_by_reason"]) == {"unlisted-key", "no-key"}, s  # no bad-handshake
        assert s["refused"] == sum(s["refused_by_reason"].values())
        assert s["refused_distinct"] == 2  # (unlisted-key, the stranger's key), (no-key, "")
        stranger_key = load_public(keys["stranger"][0]).decode()
        lines = [r.getMessage() for r in caplog.records if r.name == "mocapstream.zmq.security"]
        assert len(lines) == 2, lines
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


# --- review fixes: bad key files, the watcher, refusal reasons, modes, IPv4-mapped ----------

OVERFLOW = 'curve\n    public-key = "' + "#" * 40 + '"\n'  # Z85 characters, a value over 2**32


def close_within(pub: Publisher, seconds: float = 10.0) -> bool:
    """close() in a thread: True when it returned (a hang fails the test, not the run)."""
    t = threading.Thread(target=pub.close, args=(0,), daemon=True)
    t.start()
    t.join(seconds)
    return not t.is_alive()


def test_a_key_in_z85_characters_that_overflows_is_a_key_file_error(tmp_path: Path) -> None:
    bad = tmp_path / "overflow.key"
    bad.write_text(OVERFLOW)
    with pytest.raises(KeyFileError, match=r"overflow\.key: the public key is not valid Z85"):
        load_public(bad)


def test_a_bad_key_file_at_start_is_skipped_and_counted(keys: dict, tmp_path: Path) -> None:
    allow = tmp_path / "allow"
    (allow / "overflow.key").write_text(OVERFLOW)
    pub = Publisher(ANY, curve_secret=keys["server"][1], curve_allow=allow)
    try:
        s = pub.stats()
        assert (s["allowed_keys"], s["bad_key_files"]) == (1, 1)
    finally:
        assert close_within(pub)


def test_a_bad_key_file_dropped_in_never_stops_the_watcher(
    keys: dict, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="mocapstream.zmq.security")
    allow = tmp_path / "allow"
    pub = Publisher(ANY, curve_secret=keys["server"][1], curve_allow=allow)
    assert pub.security is not None
    try:
        (allow / "overflow.key").write_text(OVERFLOW)
        assert pub.security.wait(lambda s: s["bad_key_files"] == 1, 10), pub.stats()
        shutil.copy(keys["stranger"][0], allow / "stranger.key")  # a good key, after it
        assert pub.security.wait(lambda s: s["allowed_keys"] == 2, 10), pub.stats()
        assert pub.stats()["bad_key_files"] == 1  # still there, still skipped
        now = subscribe_blocking(pub.endpoint, curve_secret=keys["stranger"][1],
                                 curve_server_key=keys["server"][0])
        assert pub.wait_for_subscriber(10)
        pub.publish(frames(10))
        np.testing.assert_array_equal(read_all(now, 10)["frame"], np.arange(10))
        now.close()
        lines = [r.getMessage() for r in caplog.records]
        assert sum("overflow.key" in m for m in lines) == 1, lines  # logged once
    finally:
        assert close_within(pub)


def test_an_error_in_the_watcher_is_logged_and_the_watch_goes_on(
    keys: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mocapstream.zmq import security

    allow = tmp_path / "allow"
    pub = Publisher(ANY, curve_secret=keys["server"][1], curve_allow=allow)
    assert pub.security is not None
    real, calls = security.scan_allow_dir, []

    def fails_once(directory):  # type: ignore[no-untyped-def]
        calls.append(directory)
        if len(calls) == 1:
            raise RuntimeError("a surprise")
        return real(directory)

    monkeypatch.setattr(security, "scan_allow_dir", fails_once)
    try:
        shutil.copy(keys["stranger"][0], allow / "stranger.key")
        assert pub.security.wait(lambda s: s["allowed_keys"] == 2, 10), pub.stats()
        assert pub.stats()["watch_errors"] == 1 and len(calls) >= 2
    finally:
        assert close_within(pub)


def test_close_returns_when_the_watcher_is_already_gone(keys: dict, tmp_path: Path) -> None:
    pub = Publisher(ANY, curve_secret=keys["server"][1], curve_allow=tmp_path / "allow")
    sec = pub.security
    assert sec is not None and sec._watcher is not None and sec._stop is not None
    import time

    import zmq

    sec._stop.send(b"stop")  # the watcher ends as if it had died: no peer for the next stop
    sec._watcher.join(10)
    assert not sec._watcher.is_alive()
    deadline = time.monotonic() + 10  # its end of the pipe goes away in libzmq's reaper thread
    while sec._stop.getsockopt(zmq.EVENTS) & zmq.POLLOUT and time.monotonic() < deadline:
        threading.Event().wait(0.01)
    assert not sec._stop.getsockopt(zmq.EVENTS) & zmq.POLLOUT  # a blocking send would hang
    assert close_within(pub)


def test_one_plain_client_is_one_reason_and_refusals_are_attempts(keys: dict,
                                                                  tmp_path: Path) -> None:
    """libzmq reports a plain client as a mechanism mismatch or, when the client hung up
    first, as NO_DETAIL with EPIPE: both are "no-key", not "bad-handshake" (a wrong server
    key); the same reason again is another attempt, not another distinct refusal."""
    import errno

    import zmq

    from mocapstream.zmq.security import ServerSecurity

    for value in (errno.EPIPE, errno.ECONNRESET):
        sec = ServerSecurity(curve_secret=keys["server"][1], curve_allow=tmp_path / "allow")
        sec._monitor_event(zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL, value)
        assert sec.stats()["refused_by_reason"] == {"no-key": 1}
    sec = ServerSecurity(curve_secret=keys["server"][1], curve_allow=tmp_path / "allow")
    for _ in range(3):  # three attempts, of one reason and no peer named: one distinct
        sec._monitor_event(zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL,
                           zmq.PROTOCOL_ERROR_ZMTP_MECHANISM_MISMATCH)
    sec._monitor_event(zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL,
                       zmq.PROTOCOL_ERROR_ZMTP_CRYPTOGRAPHIC)  # another server key
    s = sec.stats()
    assert s["refused_by_reason"] == {"no-key": 3, "bad-handshake": 1}
    assert (s["refused"], s["refused_distinct"]) == (4, 2)


def test_a_wrong_server_key_is_retried_by_libzmq_and_each_attempt_counted(
    keys: dict, tmp_path: Path
) -> None:
    """What the docs say of ``refused``: handshake attempts, not clients."""
    pub = Publisher(ANY, curve_secret=keys["server"][1], curve_allow=tmp_path / "allow")
    wrong = subscribe_blocking(pub.endpoint, curve_secret=keys["good"][1],
                               curve_server_key=keys["stranger"][0])  # not the server's key
    try:
        assert pub.wait_for_refusals(3, 20, reason="bad-handshake"), pub.stats()
        assert pub.stats()["refused_distinct"] == 1
    finally:
        wrong.close()
        pub.close(0)


def test_the_mode_checked_is_the_mode_of_the_file_read(
    keys: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Read then check (two looks at a path) would pass a 0644 secret made 0600 in between."""
    import zmq.auth

    secret = keys["server"][1]
    os.chmod(secret, 0o644)
    real = zmq.auth.load_certificate

    def chmod_after_reading(path):  # type: ignore[no-untyped-def]
        out = real(path)
        os.chmod(path, 0o600)
        return out

    monkeypatch.setattr(zmq.auth, "load_certificate", chmod_after_reading)
    with pytest.raises(KeyFileError, match="0644"):
        load_secret(secret)


def test_a_symlinked_secret_is_judged_by_its_target(keys: dict, tmp_path: Path) -> None:
    secret = keys["server"][1]
    link = tmp_path / "link.key_secret"
    link.symlink_to(secret)
    assert load_secret(link) == load_secret(secret)
    os.chmod(secret, 0o640)
    with pytest.raises(KeyFileError, match="0640"):
        load_secret(link)


def test_on_windows_the_mode_bits_are_not_checked(keys: dict,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """There st_mode is 0o666 whatever the ACL: checking it would refuse every secret."""
    from mocapstream.zmq import keys as keys_module

    secret = keys["server"][1]
    os.chmod(secret, 0o666)
    monkeypatch.setattr(keys_module, "CHECK_SECRET_MODE", False)  # what os.name == "nt" sets
    assert len(load_secret(secret)[1]) == 40


def _ipv6_loopback() -> bool:
    if not socket.has_ipv6:
        return False
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_STREAM) as s:
            s.bind(("::1", 0))
    except OSError:
        return False
    return True


def test_ipv4_mapped_addresses_are_the_ipv4_address() -> None:
    from mocapstream.zmq.security import normal_address, parse_addresses

    assert parse_addresses(["::ffff:127.0.0.1", "[::1]", "10.0.0.5"]) == [
        "127.0.0.1", "::1", "10.0.0.5"]
    assert normal_address("::ffff:10.0.0.5") == "10.0.0.5"
    assert normal_address("::1") == "::1" and normal_address("not-an-ip") == "not-an-ip"


@pytest.mark.skipif(not _ipv6_loopback(), reason="no IPv6 loopback on this machine")
def test_allow_an_ipv4_address_on_a_dual_stack_bind_lets_it_in() -> None:
    """Bound on [::], an IPv4 client is ::ffff:127.0.0.1 to ZAP: it is 127.0.0.1."""
    pub = Publisher("tcp://[::]:*", allow=["127.0.0.1", "::1"], allow_remote=True)
    port = pub.endpoint.rsplit(":", 1)[1]
    v4 = subscribe_blocking(f"tcp://127.0.0.1:{port}")
    v6 = subscribe_blocking(f"tcp://[::1]:{port}")
    try:
        assert pub.wait_for_subscriber(10) and pub.wait_for_subscriber(10), pub.stats()
        pub.publish(frames(50))
        for sub in (v4, v6):
            np.testing.assert_array_equal(read_all(sub, 50)["frame"], np.arange(50))
        assert pub.stats()["refused"] == 0
    finally:
        v4.close()
        v6.close()
        pub.close(0)


def test_a_surprise_in_the_refusal_accounting_leaves_the_zap_handler_answering(
    keys: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The ZAP handler's thread runs our accounting: an exception there must not end it (a
    dead handler lets no one in, and its TERMINATE at close would block)."""
    from mocapstream.zmq import security

    def fails(self, *args):  # type: ignore[no-untyped-def]
        raise RuntimeError("a surprise in the accounting")

    monkeypatch.setattr(security.ServerSecurity, "_zap_refused", fails)
    pub = Publisher(ANY, curve_secret=keys["server"][1], curve_allow=tmp_path / "allow")
    assert pub.security is not None
    stranger = subscribe_blocking(pub.endpoint, curve_secret=keys["stranger"][1],
                                  curve_server_key=keys["server"][0])
    try:
        assert pub.security.wait(lambda s: s.get("watch_errors", 0) >= 1, 10), pub.stats()
        assert pub.security.zap_alive()
        shutil.copy(keys["good"][0], tmp_path / "allow" / "good.key")  # listed: gets in
        good = subscribe_blocking(pub.endpoint, curve_secret=keys["good"][1],
                                  curve_server_key=keys["server"][0])
        try:
            assert pub.wait_for_subscriber(10), pub.stats()
        finally:
            good.close()
    finally:
        stranger.close()
        assert close_within(pub)


def test_a_zap_handler_that_died_is_said_once_and_close_returns(
    keys: dict, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.ERROR, logger="mocapstream.zmq.security")
    pub = Publisher(ANY, curve_secret=keys["server"][1], curve_allow=tmp_path / "allow")
    sec = pub.security
    assert sec is not None and sec._auth is not None and sec.zap_alive()
    sec._auth.stop_serving(10)  # its thread ends, as on an error inside zmq.auth
    assert not sec.zap_alive()
    assert sec.wait(lambda s: s.get("zap_stopped") is True, 10), pub.stats()
    assert sum("ZAP handler stopped" in r.getMessage() for r in caplog.records) == 1
    # no handler answers now: everyone is refused (libzmq's default would let them all in)
    subs = [subscribe_blocking(pub.endpoint, curve_secret=keys[k][1],
                               curve_server_key=keys["server"][0]) for k in ("good", "stranger")]
    try:
        assert pub.wait_for_refusals(2, 10, reason="zap-stopped"), pub.stats()
        assert not pub.wait_for_subscriber(0.5)
        pub.publish(frames(20), name="Alice")
        assert [received_now(s) for s in subs] == [0, 0]
        assert pub.stats()["accepted"] == 0
    finally:
        for s in subs:
            s.close()
        assert close_within(pub)


def test_a_zap_request_that_raises_is_answered_and_the_next_one_served(
    keys: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A REP socket must reply before it can take the next request: a handler that raised is
    answered 500 (that client refused) and the thread goes on serving."""
    from mocapstream.zmq import security

    real, calls = security._Authenticator._authenticate_curve, []

    async def fails_once(self, domain, client_key):  # type: ignore[no-untyped-def]
        calls.append(client_key)
        if len(calls) == 1:
            raise RuntimeError("a surprise in zmq.auth")
        return await real(self, domain, client_key)

    monkeypatch.setattr(security._Authenticator, "_authenticate_curve", fails_once)
    allow = tmp_path / "allow"
    pub = Publisher(ANY, curve_secret=keys["server"][1], curve_allow=allow)
    assert pub.security is not None
    first = subscribe_blocking(pub.endpoint, curve_secret=keys["stranger"][1],
                               curve_server_key=keys["server"][0])
    try:
        assert pub.security.wait(lambda s: s.get("watch_errors", 0) == 1, 10), pub.stats()
        good = subscribe_blocking(pub.endpoint, curve_secret=keys["good"][1],
                                  curve_server_key=keys["server"][0])
        try:
            assert pub.wait_for_subscriber(10), pub.stats()
            assert pub.security.zap_alive() and len(calls) >= 2
            assert pub.stats()["refused_by_reason"]["check-failed"] == 1  # the 500 is counted
        finally:
            good.close()
    finally:
        first.close()
        assert close_within(pub)


def test_a_fifo_named_like_a_key_is_skipped_and_never_blocks(keys: dict, tmp_path: Path) -> None:
    allow = tmp_path / "allow"
    os.mkfifo(allow / "pipe.key")  # present at start: opening it must not block the constructor
    done: list[Publisher] = []
    t = threading.Thread(target=lambda: done.append(
        Publisher(ANY, curve_secret=keys["server"][1], curve_allow=allow)), daemon=True)
    t.start()
    t.join(10)
    assert done, "the constructor blocked on a FIFO"
    pub = done[0]
    try:
        assert pub.stats()["bad_key_files"] == 1 and pub.stats()["allowed_keys"] == 1
        os.mkfifo(allow / "later.key")  # and one dropped in while running: the watch goes on
        shutil.copy(keys["stranger"][0], allow / "stranger.key")
        assert pub.security is not None
        assert pub.security.wait(lambda s: s["allowed_keys"] == 2 and s["bad_key_files"] == 2,
                                 10), pub.stats()
    finally:
        assert close_within(pub)


def test_a_zap_request_of_too_few_frames_is_answered_and_the_next_one_served(
    keys: dict, tmp_path: Path
) -> None:
    import zmq

    pub = Publisher(ANY, curve_secret=keys["server"][1], curve_allow=tmp_path / "allow")
    peer = pub._ctx.socket(zmq.DEALER)  # a broken ZAP client in the publisher's context
    peer.connect("inproc://zeromq.zap.01")
    good = None
    try:
        peer.send_multipart([b"", b"1.0"])  # a REP socket left unanswered takes nothing more
        assert peer.poll(10_000), "no answer to a short request"
        assert peer.recv_multipart()[3] == b"400"
        good = subscribe_blocking(pub.endpoint, curve_secret=keys["good"][1],
                                  curve_server_key=keys["server"][0])
        assert pub.wait_for_subscriber(10), pub.stats()
    finally:
        peer.close(0)
        if good is not None:
            good.close()
        assert close_within(pub)


def test_close_returns_while_a_security_thread_is_stuck(
    keys: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A ZAP thread stuck outside ZeroMQ (in our accounting here) must not hold close(): its
    context is then ended in the background."""
    from mocapstream.zmq import security

    inside, release = threading.Event(), threading.Event()

    def stuck(self, *args):  # type: ignore[no-untyped-def]
        inside.set()
        release.wait(30)

    monkeypatch.setattr(security.ServerSecurity, "_zap_refused", stuck)
    pub = Publisher(ANY, curve_secret=keys["server"][1], curve_allow=tmp_path / "allow")
    stranger = subscribe_blocking(pub.endpoint, curve_secret=keys["stranger"][1],
                                  curve_server_key=keys["server"][0])
    try:
        assert inside.wait(10)
        stranger.close()
        assert close_within(pub, 15)  # the ZAP thread's join gives up after 5 s
    finally:
        release.set()


class _SlowHandler(logging.Handler):
    """A log sink that takes its time (a network or disk handler): what it is given is noted
    only once it has been written."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.written: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        time.sleep(0.2)  # the write itself, not a wait for an outcome
        self.written.append(record.getMessage())


def test_what_a_count_waits_for_has_been_logged_when_the_wait_returns() -> None:
    """Refusals and a stopped ZAP handler are logged before their counts move, so a caller
    woken by a count finds the line already written, however slow the log sink."""
    slow = _SlowHandler()
    logger = logging.getLogger("mocapstream.zmq.security")
    logger.addHandler(slow)
    pub = Publisher(ANY, allow=["10.9.9.9"])
    sub = subscribe_blocking(pub.endpoint)
    try:
        assert pub.wait_for_refusals(1, 10, reason="address"), pub.stats()
        assert sum("not in the allowed addresses" in m for m in slow.written) == 1, slow.written
        assert pub.security is not None and pub.security._auth is not None
        pub.security._auth.stop_serving(10)
        assert pub.security.wait(lambda s: s.get("zap_stopped") is True, 10)
        assert sum("ZAP handler stopped" in m for m in slow.written) == 1, slow.written
    finally:
        logger.removeHandler(slow)
        sub.close()
        assert close_within(pub)


class _HeldHandler(logging.Handler):
    """A log sink stuck in its write (a full pipe) until released."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.writing = threading.Event()
        self.go_on = threading.Event()  # (not .release: that is Handler's lock method)

    def emit(self, record: logging.LogRecord) -> None:
        self.writing.set()
        self.go_on.wait(20)


def test_a_stuck_log_sink_holds_up_no_stats_call() -> None:
    """The refusal is logged outside the lock stats() and wait() take: a publisher's stats
    (the CLI's view, on the receiver's event loop) never wait on a log handler."""
    held = _HeldHandler()
    logger = logging.getLogger("mocapstream.zmq.security")
    logger.addHandler(held)
    pub = Publisher(ANY, allow=["10.9.9.9"])
    sub = subscribe_blocking(pub.endpoint)
    try:
        assert held.writing.wait(10)  # the refusal's line is being written, and stays so
        got: list[dict] = []
        t = threading.Thread(target=lambda: got.append(pub.stats()), daemon=True)
        t.start()
        t.join(10)
        assert got and got[0]["security"] == "addresses", "stats() waited on the log sink"
        assert got[0]["refused"] == 0  # not counted before its line is written
        held.go_on.set()
        assert pub.wait_for_refusals(1, 10, reason="address"), pub.stats()
        assert "watch_errors" not in pub.stats()
    finally:
        held.go_on.set()
        logger.removeHandler(held)
        sub.close()
        assert close_within(pub)


@pytest.mark.parametrize("form", ["blocking", "async"])
async def test_a_subscriber_refused_then_listed_gets_in_without_a_restart(
    keys: dict, tmp_path: Path, form: str
) -> None:
    """libzmq never tries a ZAP refusal again: the subscriber itself connects again (backing
    off) while it is read, so once its key is in the allow directory its frames arrive."""
    allow = tmp_path / "allow"
    pub = Publisher(ANY, curve_secret=keys["server"][1], curve_allow=allow)
    opts = {"curve_secret": keys["stranger"][1], "curve_server_key": keys["server"][0]}
    sub = subscribe_blocking(pub.endpoint, **opts) if form == "blocking" else None
    try:
        if sub is None:
            from mocapstream.zmq import subscribe

            sub = subscribe(pub.endpoint, **opts)
        assert pub.wait_for_refusals(1, 10, reason="unlisted-key")
        if form == "blocking":
            with pytest.raises(TimeoutError):  # read: it sees its refusal, plans a new try
                sub.read(1, timeout=0.3)
        else:
            with pytest.raises(TimeoutError):
                await sub.read(1, timeout=0.3)
        assert sub.stats()["refused"] >= 1
        shutil.copy(keys["stranger"][0], allow / "stranger.key")
        assert pub.security is not None
        assert pub.security.wait(lambda s: s["allowed_keys"] == 2, 10)
        got: list[np.ndarray] = []
        waited: list[bool] = []

        def publish_once_in() -> None:
            waited.append(pub.wait_for_subscriber(20))
            if waited[-1]:
                pub.publish(frames(10))

        sender = threading.Thread(target=publish_once_in, daemon=True)
        sender.start()
        if form == "blocking":
            got.append(read_all(sub, 10, timeout=20))
        else:
            have = 0
            while have < 10:
                got.append(await sub.read(10 - have, timeout=20))
                have += len(got[-1])
        sender.join(20)
        assert waited == [True]
        np.testing.assert_array_equal(np.concatenate(got)["frame"], np.arange(10))
        # it got in by its own try (libzmq never tries a ZAP refusal again; the same test
        # fails with every read timing out on the code before the retry), not by a reconnect
        st = sub.stats()
        assert st["refused_retries"] >= 1 and st["reconnects"] == 0, st
        assert pub.stats()["accepted"] == 1
    finally:
        if sub is not None:
            sub.close()
        pub.close(0)


def test_a_count_from_a_second_thread_waits_for_the_first_threads_line() -> None:
    """Two security threads meeting the same kind of trouble at once: the second one's count
    does not move before the first one's line is written."""
    from mocapstream.zmq.security import ServerSecurity

    held = _HeldHandler()
    logger = logging.getLogger("mocapstream.zmq.security")
    logger.addHandler(held)
    sec = ServerSecurity(allow=["10.9.9.9"])
    try:
        first = threading.Thread(target=sec._watch_error, args=(RuntimeError("a"),), daemon=True)
        first.start()
        assert held.writing.wait(10)  # the first one is writing its line, and stays so
        second = threading.Thread(target=sec._watch_error, args=(RuntimeError("b"),),
                                  daemon=True)
        second.start()
        assert not sec.wait(lambda s: s.get("watch_errors", 0) >= 1, 0.3)  # nothing counted
        held.go_on.set()
        assert sec.wait(lambda s: s.get("watch_errors", 0) == 2, 10)
        first.join(10)
        second.join(10)
    finally:
        held.go_on.set()
        logger.removeHandler(held)
