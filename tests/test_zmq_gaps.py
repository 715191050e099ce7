"""Loss accounting: exact counts, and the same counts however the frames are batched."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream.record import empty_frames
from mocapstream.zmq.gaps import REORDER_WINDOW, GapCounter


def batch(numbers: list[int]) -> np.ndarray:
    f = empty_frames(len(numbers), fill_nan=False)
    f["frame"] = numbers
    return f


def test_counts() -> None:
    g = GapCounter()
    g.feed(0, batch([1010, 1011, 1012]))
    g.feed(0, batch([1015]))  # 1013, 1014 missing
    g.feed(0, batch([1015, 1014]))  # a duplicate, a late one
    g.feed(0, batch([1016, 1017, 3]))  # 3: more than REORDER_WINDOW back = a restart
    g.feed(0, batch([4, 5]))
    c = g.avatars[0]
    assert (c.gaps, c.duplicates, c.reordered, c.restarts) == (2, 1, 1, 1)
    assert c.received == 11 and c.messages == 5 and c.last_frame == 5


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
