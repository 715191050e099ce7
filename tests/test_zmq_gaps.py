"""Loss accounting: exact counts, and the same counts however the frames are batched."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream.framenumbers import FrameNumbers
from mocapstream.record import empty_frames
from mocapstream.zmq.gaps import REORDER_WINDOW, RESTART_JUMP, GapCounter


def batch(numbers: list[int]) -> np.ndarray:
    f = empty_frames(len(numbers), fill_nan=False)
    f["frame"] = numbers
    return f


def test_counts() -> None:
    g = GapCounter()
    g.feed(0, batch([1010, 1011, 1012]))
    g.feed(0, batch([1015]))  # 1013, 1014 missing
    g.feed(0, batch([1015, 1014]))  # a duplicate, a late one (no longer missing)
    g.feed(0, batch([1016, 1017, 3]))  # 3: more than REORDER_WINDOW back = a restart
    g.feed(0, batch([4, 5]))
    c = g.avatars[0]
    assert (c.gaps, c.duplicates, c.reordered, c.restarts) == (1, 1, 1, 1)
    assert c.received == 11 and c.messages == 5 and c.last_frame == 5
    g.feed(0, batch([5 + RESTART_JUMP + 1, 7 + RESTART_JUMP]))  # too far ahead: a restart
    g.feed(0, batch([(1 << 32) - 1, 0, 1]))  # far back (restart), then wraps in order
    assert (c.gaps, c.restarts, c.last_frame) == (1, 3, 1)


def test_frame_numbers_without_numbers_count_nothing() -> None:
    g = GapCounter()
    g.feed(0, batch([-1, -1]))  # legacy BVH records carry no frame number
    g.feed(0, batch([-1]))
    c = g.avatars[0]
    assert (c.gaps, c.duplicates, c.reordered, c.restarts) == (0, 0, 0, 0)
    assert c.numbers.numbered is False


def test_publisher_sequence_counts_zeromq_drops_and_restarts() -> None:
    g = GapCounter()
    g.feed(1, batch([100, 101]), pub=7, seq=0)
    g.feed(1, batch([105]), pub=7, seq=5)  # seq 2..4 never arrived
    g.feed(1, batch([0]), pub=9, seq=0)  # another publisher: no drop, a frame restart
    c = g.avatars[1]
    assert c.dropped == 3 and c.gaps == 3 and c.restarts == 1


@settings(deadline=None, max_examples=60)
@given(
    steps=st.lists(
        st.one_of(
            st.just(1),
            st.integers(2, 5),
            st.integers(-REORDER_WINDOW, 0),
            st.integers(-10_000, -REORDER_WINDOW - 1),
            st.integers(RESTART_JUMP - 2, RESTART_JUMP + 2),
        ),
        min_size=1,
        max_size=120,
    ),
    cuts=st.lists(st.integers(1, 20), min_size=1, max_size=30),
)
def test_batching_does_not_change_the_counts(steps: list[int], cuts: list[int]) -> None:
    numbers, f = [], 20_000
    for s in steps:
        f += s
        numbers.append(f)
    one = GapCounter()
    for n in numbers:
        one.feed(0, batch([n]))
    many = GapCounter()
    i, k = 0, 0
    while i < len(numbers):
        size = cuts[k % len(cuts)]
        many.feed(0, batch(numbers[i : i + size]))
        i += size
        k += 1
    a, b = one.avatars[0].as_dict(), many.avatars[0].as_dict()
    a.pop("messages"), b.pop("messages")
    assert a == b
    # ... and they are the receiver's counts (one rule: mocapstream.framenumbers)
    ref = FrameNumbers()
    for n in numbers:
        ref.note(n)
    want = ref.as_dict()
    assert [b[k] for k in ("gaps", "duplicates", "reordered", "restarts", "last_frame")] == [
        want[k] for k in ("gaps", "duplicates", "reordered", "restarts", "last_frame")
    ]


def test_a_sequence_jump_that_cannot_be_real_is_a_publisher_restart() -> None:
    """A forged or corrupted ``seq`` (2**62 once made ``dropped`` 4.6e18): the frame-number
    rule decides, so a jump beyond RESTART_JUMP or back beyond REORDER_WINDOW drops nothing."""
    g = GapCounter()
    g.feed(0, batch([1, 2]), pub=5, seq=0)
    g.feed(0, batch([3]), pub=5, seq=1 << 62)  # forged: a restart, no drop
    g.feed(0, batch([4]), pub=5, seq=(1 << 62) + 1)  # in order after it
    g.feed(0, batch([5, 6]), pub=5, seq=(1 << 62) + 2 + RESTART_JUMP + 1)  # too far: restart
    g.feed(0, batch([7]), pub=5, seq=(1 << 62) + 2 + RESTART_JUMP + 1 + 2 + 4)  # 4 dropped
    g.feed(0, batch([8]), pub=5, seq=10)  # far back: a restart (a publisher restarted)
    g.feed(0, batch([9]), pub=5, seq=10 + RESTART_JUMP)  # the largest jump still a drop
    c = g.avatars[0]
    assert c.dropped == 4 + RESTART_JUMP - 1
    assert c.sequence.restarts == 3
    assert c.gaps == 0  # the frame numbers themselves ran 1..9 in order
    # one rule: the sequence's counts are FrameNumbers' on the per-frame sequence numbers
    ref = FrameNumbers()
    for s, n in [(0, 2), (1 << 62, 1), ((1 << 62) + 1, 1), ((1 << 62) + 3 + RESTART_JUMP, 2),
                 ((1 << 62) + 9 + RESTART_JUMP, 1), (10, 1), (10 + RESTART_JUMP, 1)]:
        ref.note_many(list(range(s, s + n)))
    assert (ref.gaps, ref.restarts) == (c.dropped, c.sequence.restarts)


def test_dropped_never_exceeds_what_a_loss_could_be_for_any_sequence() -> None:
    rng = np.random.default_rng(3)
    g = GapCounter()
    for seq in rng.integers(0, 1 << 63, 200, dtype=np.int64).tolist():
        g.feed(0, batch([0]), pub=1, seq=seq)
    assert g.avatars[0].dropped <= 199 * RESTART_JUMP
