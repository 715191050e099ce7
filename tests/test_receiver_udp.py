"""The receiver over real loopback UDP: values, demultiplexing, policies, stats, addresses."""

from __future__ import annotations

import asyncio
import json
import socket

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream.live import Receiver, SubscriberOverrun
from mocapstream.record import lost_rate

from .receiver_helpers import (
    Sender,
    assert_frames_equal,
    make_frames,
    packets,
    with_frame_numbers,
)

LOCAL = ("127.0.0.1", 0)


async def test_frames_arrive_equal_with_receive_stamps() -> None:
    sent = make_frames(50)
    async with Receiver(udp=LOCAL) as rx:
        host, port = rx.bound_address
        assert host == "127.0.0.1" and port > 0
        sub = rx.subscribe("ring")
        with Sender(rx.bound_address) as tx:
            tx.send(*packets(sent))
        got = []
        while sum(len(g) for g in got) < 50:
            got.append(await sub.read(50, timeout=5))
        got = np.concatenate(got)
    assert_frames_equal(got, sent)
    mono = got["recv_mono_ns"]
    assert (mono > 0).all() and (np.diff(mono) >= 0).all()
    assert (got["recv_wall_ns"] > 1_600_000_000 * 10**9).all()


async def test_async_for_yields_single_records_in_order() -> None:
    sent = make_frames(20)
    async with Receiver(udp=LOCAL) as rx:
        sub = rx.subscribe()
        with Sender(rx.bound_address) as tx:
            tx.send(*packets(sent))
        numbers = []
        async for frame in sub:
            assert frame["bone_quat"].shape == (59, 4)
            numbers.append(int(frame["frame"]))
            if len(numbers) == 20:
                break
    assert numbers == list(range(20))


async def test_avatars_are_demultiplexed_into_their_own_streams() -> None:
    a0, a1 = make_frames(30, avatar=0), make_frames(30, avatar=1, seed=1, start=1000)
    async with Receiver(udp=LOCAL) as rx:
        only1 = rx.subscribe("ring", avatar=1)
        every = rx.subscribe("ring")
        with Sender(rx.bound_address) as tx:
            for p0, p1 in zip(packets(a0), packets(a1), strict=True):
                tx.send(p0, p1)
        await rx.wait_for_frames(60, timeout=5)
        got1 = only1.read_nowait(100)
        got_all = every.read_nowait(100)
        stats = rx.stats()
        assert rx.avatars == [0, 1]
        assert_frames_equal(rx.latest(30, avatar=0), a0)
    assert_frames_equal(got1, a1)
    assert sorted(got_all["avatar"].tolist()) == [0] * 30 + [1] * 30
    assert_frames_equal(got_all[got_all["avatar"] == 0], a0)
    assert set(stats["streams"]) == {0, 1}
    assert stats["streams"][1]["frames"] == 30 and stats["streams"][1]["last_frame"] == 1029
    assert stats["streams"][0]["gaps"] == 0
    json.dumps(stats)  # plain JSON-able


async def test_latest_policy_gives_the_newest_and_counts_skipped() -> None:
    sent = make_frames(10)
    async with Receiver(udp=LOCAL) as rx:
        sub = rx.subscribe("latest")
        with Sender(rx.bound_address) as tx:
            tx.send(*packets(sent))
        await rx.wait_for_frames(10, timeout=5)
        got = await sub.read(5, timeout=5)
        assert got["frame"].tolist() == [9]
        assert sub.stats()["skipped"] == 9
        assert rx.stats()["streams"][0]["skipped"] == 9


async def test_ring_policy_overrun_counts_and_skips_to_oldest() -> None:
    sent = make_frames(40)
    async with Receiver(udp=LOCAL, capacity=16) as rx:
        sub = rx.subscribe("ring")
        with Sender(rx.bound_address) as tx:
            tx.send(*packets(sent))
        await rx.wait_for_frames(40, timeout=5)
        got = sub.read_nowait(100)
        s = sub.stats()
    assert got["frame"].tolist() == list(range(24, 40))
    assert (s["overruns"], s["overrun_frames"]) == (1, 24)


async def test_block_policy_spills_then_raises_with_the_lost_count() -> None:
    sent = make_frames(40)
    async with Receiver(udp=LOCAL, capacity=16, spill=16) as rx:
        sub = rx.subscribe("block")
        with Sender(rx.bound_address) as tx:
            tx.send(*packets(sent[:32]))
            await rx.wait_for_frames(32, timeout=5)
            assert_frames_equal(sub.read_nowait(100), sent[:32])  # 16 from spill, 16 ring
            tx.send(*packets(sent[32:]))
        await rx.wait_for_frames(40, timeout=5)
        assert_frames_equal(sub.read_nowait(100), sent[32:])

        more = make_frames(40, start=40)
        with Sender(rx.bound_address) as tx:
            tx.send(*packets(more))
        await rx.wait_for_frames(80, timeout=5)
        with pytest.raises(SubscriberOverrun) as info:
            await sub.read(100)
        assert info.value.lost == 8
        assert "lost 8 frames of avatar 0" in str(info.value)
        rest = sub.read_nowait(100)
        assert rest["frame"].tolist() == list(range(48, 80))
        assert rx.stats()["streams"][0]["block_lost"] == 8


async def test_a_slow_subscriber_never_delays_the_others() -> None:
    sent = make_frames(200)
    async with Receiver(udp=LOCAL, capacity=32, spill=16) as rx:
        stuck_ring = rx.subscribe("ring")
        stuck_block = rx.subscribe("block")
        fast = rx.subscribe("ring")
        got = []

        async def reader() -> None:
            while sum(len(g) for g in got) < 200:
                got.append(await fast.read(1000))

        task = asyncio.create_task(reader())
        with Sender(rx.bound_address) as tx:
            for i in range(0, 200, 20):  # keep each burst within the fast reader's ring
                tx.send(*packets(sent[i : i + 20]))
                await rx.wait_for_frames(i + 20, timeout=5)
                await asyncio.sleep(0)  # let the reader run (order, not timing)
        await asyncio.wait_for(task, 5)
        assert_frames_equal(np.concatenate(got), sent)
        assert rx.frames == 200
        s_ring, s_block = stuck_ring.stats(), stuck_block.stats()
        assert s_ring["delivered"] == 0
        with pytest.raises(SubscriberOverrun) as info:
            stuck_block.read_nowait(1000)
        assert info.value.lost == 200 - 32 - 16
        assert len(stuck_ring.read_nowait(1000)) == 32
        assert stuck_ring.stats()["overrun_frames"] == 200 - 32
        assert s_block["delivered"] == 0


async def test_callbacks_get_every_frame_per_batch_and_errors_are_counted() -> None:
    sent = make_frames(30)
    seen: list[np.ndarray] = []
    async with Receiver(udp=LOCAL) as rx:
        rx.on_frame(lambda frames: seen.append(frames.copy()))

        def bad(frames: np.ndarray) -> None:
            raise RuntimeError("user bug")

        remove = rx.on_frame(bad)
        with Sender(rx.bound_address) as tx:
            tx.send(*packets(sent))
        await rx.wait_for_frames(30, timeout=5)
        remove()
        errors = rx.stats()["receiver"]["callback_errors"]
    assert_frames_equal(np.concatenate(seen), sent)
    assert 1 <= errors <= 30 and errors == len(seen)


async def test_frame_number_stats_are_exact() -> None:
    base = make_frames(1)
    numbers = [0, 1, 2, 5, 6, 6, 4, 7, 9000, 9001, 3, 4]
    # 3, 4 missing (2), 4 arrives late (reordered), 6 duplicate, 9000: gap of 8992,
    # back to 3: restart (more than 32 behind)
    async with Receiver(udp=LOCAL) as rx:
        with Sender(rx.bound_address) as tx:
            tx.send(*packets(with_frame_numbers(base, numbers)))
        await rx.wait_for_frames(len(numbers), timeout=5)
        s = rx.stats()["streams"][0]
    assert s["frames"] == 12
    assert (s["duplicates"], s["reordered"], s["restarts"]) == (1, 1, 1)
    assert s["gaps"] == (2 - 1) + (9000 - 7 - 1)
    assert s["last_frame"] == 4


async def test_lost_rates_per_segment_match_the_frames_sent() -> None:
    sent = make_frames(240)
    assert sent["lost"].any()  # the synthetic capture has Lost bursts
    async with Receiver(udp=LOCAL) as rx:
        with Sender(rx.bound_address) as tx:
            tx.send(*packets(sent))
        await rx.wait_for_frames(240, timeout=5)
        s = rx.stats()["streams"][0]
    assert np.allclose(s["lost_rate"], lost_rate(sent), atol=1e-6)
    assert s["lost_pct"] == pytest.approx(100 * lost_rate(sent).mean(), abs=1e-3)


async def test_latency_and_rcvbuf_are_reported() -> None:
    async with Receiver(udp=LOCAL, rcvbuf=4 << 20) as rx:
        sub = rx.subscribe()
        with Sender(rx.bound_address) as tx:
            tx.send(*packets(make_frames(5)))
        await sub.read(5, timeout=5)
        stats = rx.stats()
        fd = rx._udp._sock
        assert stats["receiver"]["udp"]["rcvbuf_granted"] == fd.getsockopt(
            socket.SOL_SOCKET, socket.SO_RCVBUF
        )
    udp = stats["receiver"]["udp"]
    assert udp["rcvbuf_requested"] == 4 << 20 and udp["rcvbuf_granted"] > 0
    assert udp["datagrams"] == 5 and udp["bytes"] == 5 * 5256
    lat = stats["streams"][0]["latency"]
    assert lat["samples"] >= 1 and lat["p50_us"] > 0


async def test_read_timeout_and_close_ends_iteration() -> None:
    async with Receiver(udp=LOCAL) as rx:
        sub = rx.subscribe()
        with pytest.raises(TimeoutError):
            await sub.read(1, timeout=0.05)
        with pytest.raises(TimeoutError):
            await rx.wait_for_frames(1, timeout=0.05)

        async def drain() -> list:
            return [f async for f in sub]

        task = asyncio.create_task(drain())
        await asyncio.sleep(0)
    assert await asyncio.wait_for(task, 5) == []


async def test_source_filter_drops_other_senders() -> None:
    sent = make_frames(4)
    async with Receiver(udp=LOCAL, sources=["127.0.0.2"]) as rx:
        other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        allowed = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        allowed.bind(("127.0.0.2", 0))
        try:
            for p in packets(sent):
                other.sendto(p, rx.bound_address)
            for p in packets(sent):
                allowed.sendto(p, rx.bound_address)
        finally:
            other.close()
            allowed.close()
        await rx.wait_for_frames(4, timeout=5)
        stats = rx.stats()
    assert stats["receiver"]["frames"] == 4
    assert stats["receiver"]["udp"]["filtered"] == 4


async def test_ipv6_loopback() -> None:
    sent = make_frames(3)
    async with Receiver(udp=("::1", 0)) as rx:
        assert rx.bound_address[0] == "::1"
        with Sender(rx.bound_address, socket.AF_INET6) as tx:
            tx.send(*packets(sent))
        await rx.wait_for_frames(3, timeout=5)
        assert_frames_equal(rx.latest(3), sent)
        assert rx.stats()["receiver"]["udp"]["family"] == "ipv6"


async def test_ipv4_multicast_group() -> None:
    sent = make_frames(3)
    async with Receiver(udp=("239.255.70.12", 0), multicast_interface="127.0.0.1") as rx:
        port = rx.bound_address[1]
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        try:
            for p in packets(sent):
                tx.sendto(p, ("239.255.70.12", port))
        except OSError as exc:  # pragma: no cover - no multicast route on this machine
            pytest.skip(f"cannot send multicast here: {exc}")
        finally:
            tx.close()
        await rx.wait_for_frames(3, timeout=5)
        assert_frames_equal(rx.latest(3), sent)
        assert rx.stats()["receiver"]["udp"]["multicast_group"] == "239.255.70.12"


async def test_ipv6_multicast_join() -> None:
    try:
        lo = socket.if_nametoindex("lo")
    except OSError:  # pragma: no cover
        pytest.skip("no interface named lo")
    async with Receiver(udp=("ff02::1:7012", 0), multicast_interface=lo) as rx:
        assert rx.stats()["receiver"]["udp"]["multicast_group"] == "ff02::1:7012"
        sent = make_frames(1)
        tx = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
        tx.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_IF, lo)
        try:
            tx.sendto(packets(sent)[0], ("ff02::1:7012", rx.bound_address[1], 0, lo))
        except OSError as exc:  # Linux's lo has no MULTICAST flag unless an admin sets it
            pytest.skip(f"joined, but this machine cannot send IPv6 multicast: {exc}")
        finally:
            tx.close()
        await rx.wait_for_frames(1, timeout=5)
        assert_frames_equal(rx.latest(1), sent)


async def test_default_is_udp_7012_on_every_interface() -> None:
    rx = Receiver()
    assert rx._udp_args == ("0.0.0.0", 7012)
    assert Receiver(tcp=("127.0.0.1", 7001))._udp_args is None


async def test_bvh_format_rings_hold_poses() -> None:
    from mocapstream.codecs import bvh
    from mocapstream.codecs.bvh_convert import frames_to_poses

    poses = frames_to_poses(make_frames(4))
    for i, p in enumerate(poses):
        p.frame_index = 100 + i
    async with Receiver(udp=LOCAL, format="bvh") as rx:
        with Sender(rx.bound_address) as tx:
            tx.send(*(bvh.encode(p) for p in poses))
        await rx.wait_for_frames(4, timeout=5)
        got = rx.latest(4)
    assert got.dtype == bvh.POSE_DTYPE
    assert got["frame"].tolist() == [100, 101, 102, 103]
    assert np.allclose(got["euler"], np.stack([p.euler for p in poses]), atol=1e-4)


async def test_batched_fast_path_equals_the_codec_for_every_frame_shape() -> None:
    """Full PNS frames take the batched path, others the codec's; both give calc.decode's
    records and a stream keeps arrival order across the two."""
    from mocapstream.codecs import calc

    frames = make_frames(8)
    datagrams = [
        calc.encode(frames[0]),
        calc.encode(frames[1], lost_as="f32"),  # Lost as float32 words, batched path
        calc.encode(frames[2], field_mask=0x7F),  # no tail word: codec path
        calc.encode(frames[3]),
        calc.encode(frames[4], n_segments=21),  # body only: codec path
        calc.encode(frames[5], version=(3, 1, 0, 0)),
        calc.encode(frames[6], lost_as="f32"),
        calc.encode(frames[7]),
    ]
    expected = np.concatenate([calc.decode(d) for d in datagrams])
    async with Receiver(udp=LOCAL) as rx:
        with Sender(rx.bound_address) as tx:
            tx.send(*datagrams)
        await rx.wait_for_frames(8, timeout=5)
        got = rx.latest(8)
    assert got["frame"].tolist() == list(range(8))
    assert_frames_equal(got, expected)


@settings(deadline=None, max_examples=25)
@given(
    seed=st.integers(0, 2**16),
    k=st.integers(1, 12),
    lost_as=st.sampled_from(["u32", "f32"]),
    bad=st.sampled_from([None, "nan", "inf", "lost"]),
)
def test_batched_decode_equals_calc_decode(seed: int, k: int, lost_as: str, bad) -> None:
    """The receiver's batched decode against the codec, frame for frame, bad rows included."""
    from mocapstream.codecs import calc, calc_batch
    from mocapstream.record import FRAME_DTYPE

    rng = np.random.default_rng(seed)
    frames = make_frames(k, seed=seed)
    frames["lost"] = rng.integers(0, 2, frames["lost"].shape)
    datagrams = [bytearray(calc.encode(f, lost_as=lost_as)) for f in frames]
    bad_row = int(rng.integers(0, k))
    if bad == "nan":
        datagrams[bad_row][64 + 88 * 3 + 4 : 64 + 88 * 3 + 8] = np.float32(np.nan).tobytes()
    elif bad == "inf":
        datagrams[bad_row][64 + 88 * 7 + 60 : 64 + 88 * 7 + 64] = np.float32(np.inf).tobytes()
    elif bad == "lost":
        datagrams[bad_row][64 + 88 * 5 : 64 + 88 * 5 + 4] = (7).to_bytes(4, "little")
    batch = calc_batch.CalcBatch(12)  # up to 7 rows: isfinite test; 8 and more: matmul
    for d in datagrams:
        h = calc_batch.PEEK.unpack_from(d)
        assert calc_batch.is_full_pns(h, len(d))
        batch.add(memoryview(d), h[3], h[4], 0, 0)
    out = np.zeros(k, FRAME_DTYPE)
    words = out.view(np.uint32).reshape(k, -1)
    f0 = calc_batch.FLOAT0
    bad_rows = calc_batch.decode_rows(
        batch.payload(), words[:, f0 : f0 + calc_batch.N_FLOAT], out["lost"]
    )
    for j, d in enumerate(datagrams):
        try:
            expected = calc.decode(bytes(d))
        except Exception:
            assert bad_rows is not None and bad_rows[j]
            continue
        assert bad_rows is None or not bad_rows[j]
        got = out[j : j + 1].copy()
        got["frame"], got["avatar"] = expected["frame"], expected["avatar"]
        assert_frames_equal(got, expected)


async def test_broadcast_on_a_wildcard_bind() -> None:
    sent = make_frames(2)
    async with Receiver(udp=("0.0.0.0", 0)) as rx:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        try:
            for p in packets(sent):
                tx.sendto(p, ("127.255.255.255", rx.bound_address[1]))
        except OSError as exc:  # pragma: no cover - no loopback broadcast here
            pytest.skip(f"cannot broadcast on loopback here: {exc}")
        finally:
            tx.close()
        await rx.wait_for_frames(2, timeout=5)
        assert_frames_equal(rx.latest(2), sent)


async def test_ipv6_wildcard_also_receives_ipv4() -> None:
    sent = make_frames(2)
    async with Receiver(udp=("::", 0)) as rx:
        with Sender(("127.0.0.1", rx.bound_address[1])) as tx:
            tx.send(*packets(sent))
        await rx.wait_for_frames(2, timeout=5)
        assert_frames_equal(rx.latest(2), sent)


async def test_closing_ends_a_pending_wait_with_a_clear_error() -> None:
    from mocapstream.errors import MocapstreamError

    rx = Receiver(udp=LOCAL)
    await rx.start()
    waiter = asyncio.ensure_future(rx.wait_for_frames(10))
    await asyncio.sleep(0)  # let it register (ordering, not timing)
    await rx.close()
    with pytest.raises(MocapstreamError, match="receiver closed before 10 frames"):
        await waiter


async def test_unknown_calc_mask_bits_are_a_note_not_malformed() -> None:
    import struct

    sent = make_frames(5)
    odd = []
    for p in packets(sent):
        b = bytearray(p)
        b[54:56] = struct.pack("<H", 0x01FF)
        odd.append(bytes(b))
    async with Receiver(udp=LOCAL) as rx:
        sub = rx.subscribe("ring")
        with Sender(rx.bound_address) as tx:
            tx.send(*odd)
        await rx.wait_for_frames(5, timeout=5)
        got = sub.read_nowait(10)
        stats = rx.stats()["receiver"]
    assert_frames_equal(got, sent)
    assert stats["malformed_total"] == 0
    assert stats["notes"] == {"calc-unknown-mask-bits": 5}
    assert "0x01FF" in stats["note_messages"]["calc-unknown-mask-bits"]


def _unnumbered_packets(fmt: str, n: int, name: str = "Alice") -> list[bytes]:
    """Frames of a wire without a frame index (Axis Neuron's BVH header, BVH string)."""
    from mocapstream.codecs import bvh, bvh_string
    from mocapstream.codecs.bvh_convert import frames_to_poses

    poses = frames_to_poses(make_frames(n))
    for p in poses:
        p.frame_index, p.avatar_name = None, name
    if fmt == "bvh-string":
        return [bvh_string.encode(p) for p in poses]
    return [bvh.encode(p, header="bvh-legacy") for p in poses]


@pytest.mark.parametrize("fmt", ["bvh-legacy", "bvh-string"])
async def test_frames_without_a_frame_index_are_numbered_by_arrival(fmt: str) -> None:
    """No frame index on the wire: the stream numbers frames 0, 1, 2, ... as they arrive, says
    so, and counts nothing (no gap or duplicate can be known), however many frames come."""
    async with Receiver(udp=LOCAL, format=fmt) as rx:
        sub = rx.subscribe("block")
        with Sender(rx.bound_address) as tx:
            tx.send(*_unnumbered_packets(fmt, 40))
        await rx.wait_for_frames(40, timeout=5)
        got = sub.read_nowait(100)
        s = rx.stats()["streams"][0]
    assert got["frame"].tolist() == list(range(40))
    assert s["frame_numbers"] == "arrival" and s["numbered"] is False
    assert (s["frames"], s["duplicates"], s["gaps"], s["reordered"], s["restarts"]) == (
        40, 0, 0, 0, 0)
    assert s["name"] == "Alice"


async def test_numbered_streams_say_their_numbers_are_the_senders() -> None:
    async with Receiver(udp=LOCAL) as rx:
        with Sender(rx.bound_address) as tx:
            tx.send(*packets(make_frames(3, start=7)))
        await rx.wait_for_frames(3, timeout=5)
        s = rx.stats()["streams"][0]
    assert s["frame_numbers"] == "sender" and s["last_frame"] == 9


@pytest.mark.parametrize("shape", ["full", "partial"])
async def test_avatar_names_are_kept_for_every_avatar_and_followed(shape: str) -> None:
    """Avatar 0's stream exists before its first frame (preallocated): its name still comes
    from the wire; a renamed avatar shows its newest name. Full PNS frames take the batched
    path, others (no Lost word) the codec's."""
    from mocapstream.codecs import calc

    mask = None if shape == "full" else 0x02 | 0x80

    def enc(frames: np.ndarray, name: str) -> list[bytes]:
        return [calc.encode(f, avatar_name=name, field_mask=mask) for f in frames]

    a0, a1 = make_frames(6), make_frames(6, avatar=1, seed=1)
    async with Receiver(udp=LOCAL) as rx:
        with Sender(rx.bound_address) as tx:
            tx.send(*enc(a0[:3], "Alice"), *enc(a1[:3], "Bob"))
            await rx.wait_for_frames(6, timeout=5)
            first = {a: s["name"] for a, s in rx.stats()["streams"].items()}
            tx.send(*enc(a0[3:], "Alice 2"), *enc(a1[3:], "Bob"))
            await rx.wait_for_frames(12, timeout=5)
        streams = rx.stats()["streams"]
        assert first == {0: "Alice", 1: "Bob"}
        assert (streams[0]["name"], streams[1]["name"]) == ("Alice 2", "Bob")
        assert (rx.stream(0).renames, rx.stream(1).renames) == (1, 0)


async def test_bvh_avatar_names_are_kept_for_the_preallocated_avatar() -> None:
    async with Receiver(udp=LOCAL, format="bvh-legacy") as rx:
        with Sender(rx.bound_address) as tx:
            tx.send(*_unnumbered_packets("bvh-legacy", 2, "Carol"))
            await rx.wait_for_frames(2, timeout=5)
            tx.send(*_unnumbered_packets("bvh-legacy", 2, "Dave"))
            await rx.wait_for_frames(4, timeout=5)
            name = rx.stats()["streams"][0]["name"]
    assert name == "Dave"
