"""The UDP sender filter (``--allow-from``, ``Receiver(sources=)``): its parsing and verdicts,
then real datagrams on loopback from allowed and unlisted source addresses."""

from __future__ import annotations

import ipaddress
import json
import logging
import socket

import pytest
from hypothesis import given
from hypothesis import strategies as st

from mocapstream.live import Receiver
from mocapstream.live.source_filter import NAMED_LIMIT, SourceFilter, parse_entries

from .cli_helpers import free_port, start, wait_udp_bound
from .receiver_helpers import assert_frames_equal, make_frames, packets


def send_from(port: int, *senders: tuple[str, object]) -> None:
    """Each (source address, frames) in turn: its Calc packets from a socket bound to that
    address, to 127.0.0.1:port."""
    for host, frames in senders:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind((host, 0))
            for p in packets(frames):
                s.sendto(p, ("127.0.0.1", port))



def test_entries_are_addresses_networks_and_names() -> None:
    f = SourceFilter(["10.0.0.5, 10.0.1.0/24", "fd00::/64", "localhost"])
    assert f.entries == ["10.0.0.5", "10.0.1.0/24", "fd00::/64", "localhost"]
    shown = f.stats()["allow_from"]
    assert shown[:3] == ["10.0.0.5", "10.0.1.0/24", "fd00::/64"]
    assert "127.0.0.1" in shown  # what localhost resolved to
    assert f.describe().startswith("10.0.0.5, 10.0.1.0/24, fd00::/64, localhost (")
    for yes in ("10.0.0.5", "10.0.1.77", "fd00::1234", "127.0.0.1"):
        assert f.allows(yes), yes
    for no in ("10.0.0.6", "10.0.2.1", "fd01::1", "192.168.1.1", "not-an-address"):
        assert not f.allows(no), no


def test_an_ipv4_sender_on_a_dual_stack_socket_matches_its_ipv4_entry() -> None:
    f = SourceFilter(["10.0.0.5", "192.168.4.0/24"])
    assert f.allows("::ffff:10.0.0.5") and f.allows("::ffff:192.168.4.9")
    assert not f.allows("::ffff:10.0.0.6")
    mapped = SourceFilter(["::ffff:10.0.0.0/120"])  # a mapped network is its IPv4 network
    assert mapped.allows("10.0.0.200") and mapped.allows("::ffff:10.0.0.1")
    scoped = SourceFilter(["fe80::1"])
    assert scoped.allows("fe80::1%eth0")  # the scope is not compared
    one = SourceFilter("10.0.0.5,10.0.0.6")  # a string is entries, not characters
    assert one.entries == ["10.0.0.5", "10.0.0.6"] and one.allows("10.0.0.6")


@pytest.mark.parametrize("bad, says", [
    ("10.0.0.0/33", "'10.0.0.0/33' is not a network"),
    ("nosuch.invalid", "'nosuch.invalid' is not an IP address or network, and does not resolve"),
    (" , ", "no sender given"),
    ("::ffff:10.0.0.0/8", "reaches beyond the IPv4-mapped addresses"),
])
def test_a_bad_entry_is_a_value_error_naming_it(bad: str, says: str) -> None:
    with pytest.raises(ValueError, match=says):
        parse_entries([bad])


def test_refusals_are_counted_by_sender_then_together() -> None:
    f = SourceFilter(["10.0.0.5"])
    firsts = [f.refused(f"10.1.0.{i}") for i in range(NAMED_LIMIT + 3)]
    names = [f"10.1.0.{i}" for i in range(NAMED_LIMIT + 1)]
    assert firsts == [*names, None, None]  # the overflow said once
    assert f.refused("10.1.0.0") is None and f.refused("::ffff:10.1.0.1") is None
    assert SourceFilter(["10.0.0.5"]).refused("::ffff:10.1.0.9") == "10.1.0.9"  # as IPv4
    assert f.refused_from["10.1.0.0"] == 2 and f.refused_from["10.1.0.1"] == 2
    assert len(f.refused_from) == NAMED_LIMIT and f.refused_other == 3
    assert f.stats()["filtered_other"] == 3


ipv4 = st.integers(0, 2**32 - 1).map(lambda n: str(ipaddress.IPv4Address(n)))
network = st.tuples(st.integers(0, 2**32 - 1), st.integers(0, 32)).map(
    lambda t: ipaddress.IPv4Network((t[0], t[1]), strict=False))


@given(st.lists(network, min_size=1, max_size=4), st.lists(ipv4, min_size=1, max_size=20))
def test_verdicts_are_membership_and_the_cache_never_changes_one(nets, addresses) -> None:
    f = SourceFilter([str(n) for n in nets])
    for a in addresses + addresses:  # the second round comes from the cache
        expected = any(ipaddress.IPv4Address(a) in n for n in nets)
        assert f.allows(a) is expected
        assert f.allows(f"::ffff:{a}") is expected


async def test_only_allowed_senders_reach_a_dual_stack_receiver(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """On ``[::]`` an IPv4 sender's address is ``::ffff:127.0.0.2``: it must match
    ``127.0.0.2``; other senders are dropped, counted by address and said once each."""
    caplog.set_level(logging.WARNING, logger="mocapstream.live")
    sent = make_frames(6)
    try:
        rx = Receiver(udp=("::", 0), sources=["127.0.0.2"])
        await rx.start()
    except OSError as exc:  # pragma: no cover - a host without IPv6
        pytest.skip(f"no dual-stack socket here ({exc})")
    try:
        send_from(rx.bound_address[1], ("127.0.0.1", sent), ("127.0.0.3", sent),
                  ("127.0.0.2", sent))
        await rx.wait_for_frames(6, timeout=5)
        udp = rx.stats()["receiver"]["udp"]
        assert_frames_equal(rx.latest(6), sent)
    finally:
        await rx.close()
    assert rx.stats()["receiver"]["frames"] == 6
    assert udp["filtered"] == 12
    assert udp["filtered_from"] == {"127.0.0.1": 6, "127.0.0.3": 6}
    assert udp["allow_from"] == ["127.0.0.2"]
    said = [r.getMessage() for r in caplog.records if "not in allow-from" in r.getMessage()]
    assert len(said) == 2 and any("127.0.0.3" in m for m in said), said


async def test_a_network_entry_takes_its_senders() -> None:
    sent = make_frames(4)
    async with Receiver(udp=("127.0.0.1", 0), sources=["127.0.0.0/30"]) as rx:
        send_from(rx.bound_address[1], ("127.0.0.9", sent), ("127.0.0.2", sent))
        await rx.wait_for_frames(4, timeout=5)
        assert rx.stats()["receiver"]["frames"] == 4
        assert rx.stats()["receiver"]["udp"]["filtered_from"] == {"127.0.0.9": 4}


def test_receiver_refuses_a_bad_entry_or_a_filter_without_udp() -> None:
    with pytest.raises(ValueError, match="not a network"):
        Receiver(udp=("127.0.0.1", 0), sources=["10.0.0.0/40"])
    with pytest.raises(ValueError, match="no UDP socket"):
        Receiver(udp=None, tcp=("127.0.0.1", 7001), sources=["10.0.0.5"])


@pytest.mark.parametrize("host", ["127.0.0.1", "[::]"])
def test_listen_allow_from_drops_and_reports_unlisted_senders(host: str) -> None:
    """On a dual-stack ``[::]`` socket too: there the senders are ``::ffff:127.0.0.x``."""
    port = free_port()
    proc = start("listen", "--udp", f"{host}:{port}", "--allow-from", "127.0.0.2",
                 "--json", "--frames", "5", "--interval", "0.2")
    try:
        wait_udp_bound(port, proc)
        frames = make_frames(5)
        send_from(port, ("127.0.0.1", frames), ("127.0.0.2", frames))
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    last = json.loads(out.strip().splitlines()[-1])
    assert last["streams"]["0"]["frames"] == 5
    assert last["receiver"]["udp"]["filtered_from"] == {"127.0.0.1": 5}
    assert "UDP datagrams from 127.0.0.1 dropped: not in allow-from (127.0.0.2)" in err


@pytest.mark.parametrize("command, args, says", [
    ("listen", ["--tcp", "127.0.0.1:7001"], "it does not apply to --tcp"),
    ("listen", ["--lsl", "nosuchstream"], "it does not apply to --lsl"),
    ("listen", ["--tcp", "127.0.0.1:7001", "--source", "10.0.0.6"],  # --allow-from's old name
     "it does not apply to --tcp"),
    ("record", ["--zmq", "tcp://127.0.0.1:5555", "--frames", "1"],
     "it does not apply to --zmq"),
    ("record", ["--udp", "127.0.0.1:0", "--frames", "1"], None),
    ("publish", ["--udp", "127.0.0.1:0", "--frames", "1"], None),
    ("publish", ["--tcp", "127.0.0.1:7001", "--frames", "1"], "it does not apply to --tcp"),
    ("foxglove", ["--zmq", "tcp://127.0.0.1:5555"], "it does not apply to --zmq"),
    ("lsl", ["--tcp", "127.0.0.1:7001"], "it does not apply to --tcp"),
])
def test_allow_from_mistakes_are_usage_errors(command: str, args: list[str],
                                              says: str | None) -> None:
    entries = ["10.0.0.0/40"] if says is None else ["10.0.0.5"]
    proc = start(command, *args, "--allow-from", *entries)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, (out, err)
    assert (says or "'10.0.0.0/40' is not a network") in err
    assert len(err.strip().splitlines()) == 1, err


def test_publish_says_a_bad_allow_from_before_it_binds() -> None:
    """The --bind port is taken: a bad --allow-from is still the error said (status 2), as
    nothing was bound yet; before, the bind failed first (status 1)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        proc = start("publish", "--udp", "127.0.0.1:0", "--bind", f"tcp://127.0.0.1:{port}",
                     "--allow-from", "10.0.0.0/40", "--frames", "1")
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, (out, err)
    assert "'10.0.0.0/40' is not a network" in err and "cannot bind" not in err


def test_record_keeps_only_the_allowed_senders_frames(tmp_path) -> None:
    """The filter reaches the recorder's receiver: another sender's frames (numbers 100-104)
    are not in the recording, the allowed one's (0-4) are, values intact."""
    from mocapstream import read_csv
    from mocapstream.record import concat

    port = free_port()
    out = tmp_path / "take.csv"
    proc = start("record", "--udp", f"127.0.0.1:{port}", "--allow-from", "127.0.0.0/31",
                 "--out", str(out), "--frames", "5")
    try:
        wait_udp_bound(port, proc)
        mine, theirs = make_frames(5), make_frames(5, start=100)
        send_from(port, ("127.0.0.7", theirs), ("127.0.0.1", mine))
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    got = concat(list(read_csv(out)))
    assert list(got["frame"]) == [0, 1, 2, 3, 4]
    for field in ("bone_quat", "joint_posi", "lost"):
        assert (got[field] == mine[field]).all(), field
    assert "UDP datagrams from 127.0.0.7 dropped" in err


def test_a_source_heard_only_from_unlisted_senders_says_so() -> None:
    """Nothing arrived because every datagram came from a sender --allow-from leaves out: the
    notice says that, not 'did not decode, check --format'."""
    from mocapstream.cli.notices import Notices

    n = Notices("listen", "udp://0.0.0.0:7012", wire_format="calc", after_s=3.0)
    udp = {"datagrams": 70, "filtered": 70, "filtered_from": {"127.0.0.1": 70},
           "allow_from": ["127.0.0.2", "10.0.0.0/24"]}
    n.check({"receiver": {"frames": 0, "udp": udp}}, now=n.started + 3.5)
    said = n.said["nothing"]
    assert ("70 datagrams from senders not in --allow-from (127.0.0.2, 10.0.0.0/24): "
            "127.0.0.1; is --allow-from the suit PC's address?") in said, said
    assert "did not decode" not in said
    mixed = Notices("listen", "udp://0.0.0.0:7012", wire_format="calc", after_s=3.0)
    mixed.check({"receiver": {"frames": 0, "udp": {**udp, "datagrams": 75}}},
                now=mixed.started + 3.5)
    assert "and 5 that did not decode" in mixed.said["nothing"]
    many = Notices("listen", "udp://0.0.0.0:7012", wire_format="calc", after_s=3.0)
    five = {f"10.1.0.{i}": 1 for i in range(5)}
    many.check({"receiver": {"frames": 0, "udp": {**udp, "filtered_from": five,
                                                  "filtered_other": 9}}},
               now=many.started + 3.5)
    assert "10.1.0.0, 10.1.0.1, 10.1.0.2 and 3 more;" in many.said["nothing"]
