"""The ring, the frame-number accounting and the three subscriber policies, without sockets.

Streams are fed the way the receiver feeds them (write the scratch slot, commit, flush), so the
cursor arithmetic is tested exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream.live.ring import FrameRing
from mocapstream.live.stats import FrameNumbers, LatencyWindow, MalformedCounter
from mocapstream.live.stream import Stream
from mocapstream.live.subscription import Cursor, SubscriberOverrun
from mocapstream.record import FRAME_DTYPE

# -- ring ------------------------------------------------------------------------------------


def test_ring_holds_the_last_capacity_frames_in_order() -> None:
    ring = FrameRing(4, FRAME_DTYPE)
    for i in range(10):
        ring.buf[ring.next_index]["frame"] = 100 + i
        evicted = ring.commit()
        assert evicted == (i - 4 if i >= 4 else -1)
    assert (ring.start, ring.end, len(ring)) == (6, 10, 4)
    assert ring.get(6, 10)["frame"].tolist() == [106, 107, 108, 109]
    assert ring.last(2)["frame"].tolist() == [108, 109]
    assert ring.last(99)["frame"].tolist() == [106, 107, 108, 109]


def test_ring_views_split_at_the_wrap_and_copies_are_independent() -> None:
    ring = FrameRing(4, FRAME_DTYPE)
    for i in range(7):
        ring.push(_rec(i))
    views = ring.views(3, 7)  # slots 3, 4 then 0, 1 of 5
    assert [v["frame"].tolist() for v in views] == [[3, 4], [5, 6]]
    copy = ring.get(3, 7)
    for i in range(7, 11):
        ring.push(_rec(i))
    assert copy["frame"].tolist() == [3, 4, 5, 6]
    with pytest.raises(IndexError):
        ring.views(3, 7)


def test_ring_scratch_slot_is_never_a_held_frame() -> None:
    ring = FrameRing(3, FRAME_DTYPE)
    for i in range(5):
        ring.push(_rec(i))
    held = {ring.index_of(s) for s in range(ring.start, ring.end)}
    assert ring.next_index not in held


@pytest.mark.parametrize("populate", [True, False], ids=["madvise", "touch"])
def test_ring_pages_fault_in_ahead_of_writes_and_keep_frames(monkeypatch, populate) -> None:
    from mocapstream.live import ring as ring_mod

    if populate and not ring_mod._populate_write_works:
        pytest.skip("MADV_POPULATE_WRITE is not available here")
    monkeypatch.setattr(ring_mod, "_populate_write_works", populate)
    ring = FrameRing(600, FRAME_DTYPE, scratch=8)
    chunks = len(ring._faulted)
    assert ring._chunks_left == chunks > 1  # nothing faulted in when the ring is made
    assert ring.buf["frame"].max() == 0
    # frames already held where a prefault lands (a reset moves the write position) survive it
    for i in range(300, 320):
        ring.buf[i]["frame"] = 1000 + i
    ring.reset_to(ring.size + 290)  # write position: slot 290
    for i in range(10):
        ring.buf[ring.next_index]["frame"] = 2000 + i
        ring.commit()
    assert 0 < ring._chunks_left < chunks
    assert ring.buf["frame"][290:300].tolist() == list(range(2000, 2010))
    assert ring.buf["frame"][300:320].tolist() == list(range(1300, 1320))
    for i in range(2 * ring.size):
        ring.push(_rec(i))
    assert ring._chunks_left == 0  # a whole pass faults every page in
    assert ring.last(3)["frame"].tolist() == [2 * ring.size - 3, 2 * ring.size - 2,
                                              2 * ring.size - 1]


def _rec(i: int) -> np.ndarray:
    r = np.zeros(1, FRAME_DTYPE)
    r["frame"] = i
    return r[0]


# -- frame numbers ---------------------------------------------------------------------------


def feed(numbers: list[int], **kw) -> FrameNumbers:
    fn = FrameNumbers(**kw)
    for n in numbers:
        fn.note(n)
    return fn


def test_in_order_counts_nothing() -> None:
    fn = feed(list(range(100)))
    assert fn.as_dict() == {
        "numbered": True, "last_frame": 99, "gaps": 0, "gap_events": 0, "duplicates": 0,
        "reordered": 0, "restarts": 0,
    }


def test_gaps_count_missing_frames_exactly() -> None:
    fn = feed([0, 1, 2, 5, 6, 10, 11])
    assert (fn.gaps, fn.gap_events) == (2 + 3, 2)


def test_late_frame_is_reordered_not_a_gap_and_a_repeat_is_a_duplicate() -> None:
    fn = feed([0, 1, 3, 2, 4, 4, 2])
    assert (fn.gaps, fn.reordered, fn.duplicates) == (0, 1, 2)


def test_sender_restart_is_counted_not_a_huge_gap() -> None:
    fn = feed([5000, 5001, 5002, 0, 1, 2])
    assert (fn.restarts, fn.gaps, fn.last) == (1, 0, 2)
    fn = feed([10, 11, 12 + 5_000_000, 12 + 5_000_001])
    assert (fn.restarts, fn.gaps) == (1, 0)


def test_u32_wraparound_is_in_order() -> None:
    top = (1 << 32) - 1
    fn = feed([top - 1, top, 0, 1, 3])
    assert (fn.gaps, fn.restarts, fn.duplicates) == (1, 0, 0)


def test_no_frame_numbers_switch_accounting_off() -> None:
    fn = feed([-1, -1, -1])
    assert fn.numbered is False and fn.gaps == 0 and fn.duplicates == 0


def test_latency_window_percentiles() -> None:
    w = LatencyWindow(size=100)
    w.add(np.arange(1, 201, dtype=np.int64) * 1000)  # 1..200 us, the last 100 kept
    s = w.summary()
    assert s["samples"] == 200
    assert s["max_us"] == 200.0
    assert 149.0 <= s["p50_us"] <= 152.0


def test_malformed_counter_logs_once_per_kind(caplog) -> None:
    m = MalformedCounter("test")
    with caplog.at_level("WARNING", logger="mocapstream.live"):
        for _ in range(5):
            m.add("bad-start-token", "x")
        m.add("too-short", "y")
    assert m.as_dict() == {"bad-start-token": 5, "too-short": 1}
    assert len(caplog.records) == 2


# -- policies on a stream --------------------------------------------------------------------


def make_stream(capacity: int = 8) -> Stream:
    return Stream(0, FRAME_DTYPE, capacity)


def write(stream: Stream, numbers) -> None:
    for n in numbers:  # one frame per batch, as a receive batch of one datagram
        rec = np.zeros(1, FRAME_DTYPE)
        rec["frame"] = n
        stream.append(rec)
    stream.flush()


def cursor(stream: Stream, policy: str, spill: int = 4) -> Cursor:
    c = Cursor(stream, policy, spill, start=stream.ring.end)
    stream.cursors.append(c)
    if policy == "block":
        stream.block.append(c)
    return c


def take(c: Cursor, n: int) -> np.ndarray | None:
    """What a subscription does with a cursor's claim: copy the claimed ranges out."""
    segments: list = []
    k = c.take(n, segments)
    if not k:
        return None
    out = np.empty(k, FRAME_DTYPE)
    pos = 0
    for ring, start, stop, _ in segments:
        ring.copy_into(start, stop, out[pos : pos + stop - start])
        pos += stop - start
    return out


def test_ring_policy_reads_everything_while_it_keeps_up() -> None:
    s = make_stream()
    c = cursor(s, "ring")
    write(s, range(5))
    assert take(c, 3)["frame"].tolist() == [0, 1, 2]
    write(s, range(5, 7))
    assert take(c, 100)["frame"].tolist() == [3, 4, 5, 6]
    assert take(c, 100) is None
    assert (c.overruns, c.overrun_frames) == (0, 0)


def test_ring_policy_a_full_ring_behind_skips_to_oldest_and_counts() -> None:
    s = make_stream(capacity=8)
    c = cursor(s, "ring")
    write(s, range(20))  # 20 frames, ring keeps 12..19
    got = take(c, 100)
    assert got["frame"].tolist() == list(range(12, 20))
    assert (c.overruns, c.overrun_frames) == (1, 12)


def test_latest_policy_returns_newest_and_counts_skipped() -> None:
    s = make_stream()
    c = cursor(s, "latest")
    write(s, range(5))
    assert take(c, 10)["frame"].tolist() == [4]
    assert c.skipped == 4
    assert take(c, 10) is None
    write(s, [5])
    assert take(c, 10)["frame"].tolist() == [5]
    assert c.skipped == 4


def test_block_policy_keeps_every_frame_in_its_spill() -> None:
    s = make_stream(capacity=8)
    c = cursor(s, "block", spill=10)
    write(s, range(18))  # 8 in the ring, 10 spilled: nothing lost
    out = []
    while (part := take(c, 5)) is not None:
        out += part["frame"].tolist()
    assert out == list(range(18))
    assert c.lost == 0


def test_block_policy_overrun_raises_with_the_count_then_reads_on() -> None:
    s = make_stream(capacity=8)
    c = cursor(s, "block", spill=4)
    write(s, range(20))  # ring 12..19, spill 8..11, lost 0..7
    with pytest.raises(SubscriberOverrun) as info:
        take(c, 100)
    assert info.value.lost == 8
    assert "lost 8 frames" in str(info.value) and "12 frames" in str(info.value)
    out = []
    while (part := take(c, 3)) is not None:
        out += part["frame"].tolist()
    assert out == list(range(8, 20))
    assert c.lost == 8


def test_block_spill_only_for_the_lagging_reader() -> None:
    s = make_stream(capacity=8)
    fast = cursor(s, "block", spill=4)
    slow = cursor(s, "block", spill=4)
    for start in range(0, 16, 4):
        write(s, range(start, start + 4))
        assert take(fast, 100)["frame"].tolist() == list(range(start, start + 4))
    assert fast.spill is None  # never needed one
    with pytest.raises(SubscriberOverrun) as info:  # ring 8..15, spill 4..7, lost 0..3
        take(slow, 100)
    assert info.value.lost == 4
    assert take(slow, 100)["frame"].tolist() == list(range(4, 16))


# -- properties ------------------------------------------------------------------------------

ops = st.lists(
    st.tuples(st.sampled_from(["write", "read"]), st.integers(min_value=1, max_value=40)),
    min_size=1,
    max_size=40,
)


@settings(deadline=None, max_examples=60)
@given(ops=ops, capacity=st.integers(2, 16), spill=st.integers(1, 16))
def test_every_frame_is_delivered_or_counted(ops, capacity: int, spill: int) -> None:
    """Whatever the interleaving: each policy delivers frames in order, never twice, and every
    frame not delivered is pending or counted (skipped / overrun / lost)."""
    s = make_stream(capacity)
    cursors = {p: cursor(s, p, spill) for p in ("ring", "latest", "block")}
    got: dict[str, list[int]] = {p: [] for p in cursors}
    written = 0
    for op, n in ops:
        if op == "write":
            write(s, range(written, written + n))
            written += n
            continue
        for policy, c in cursors.items():
            try:
                part = take(c, n)
            except SubscriberOverrun as exc:
                assert exc.lost > 0
                part = take(c, n)
            if part is not None:
                got[policy] += part["frame"].tolist()
    for policy, c in cursors.items():
        frames = got[policy]
        assert frames == sorted(set(frames)), policy  # in order, no repeats
        assert all(0 <= f < written for f in frames)
        pending = written - c.pos
        if policy == "ring":
            assert len(frames) + c.overrun_frames + pending == written
        elif policy == "latest":
            assert len(frames) + c.skipped + pending == written
        else:
            assert len(frames) + c.lost + pending == written
            assert c.lost_pending == 0 or c.lost > 0
