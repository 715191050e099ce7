"""Frame-number accounting (``FrameNumbers``): the rule docs/RECEIVER.md states, case by case,
and against sequences built the way the replay's faults build them."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream.framenumbers import FRAME_NUMBER_MODULUS, REORDER_WINDOW, FrameNumbers

TOP = FRAME_NUMBER_MODULUS - 1


def feed(numbers: list[int]) -> FrameNumbers:
    """As the receiver does: the in-order test inlined, ``irregular`` for the rest."""
    fn = FrameNumbers()
    for f in numbers:
        if f == fn.last + 1:
            fn.last = f
        else:
            fn.irregular(f)
    return fn


def counts(fn: FrameNumbers) -> tuple[int, int, int, int]:
    return fn.gaps, fn.duplicates, fn.reordered, fn.restarts


def test_a_restart_fewer_than_33_frames_after_the_last_is_a_restart() -> None:
    # the sender starts over at 0 after 10 frames: 0 was seen, but 1 follows it
    fn = feed([*range(10), *range(10), *range(5)])
    assert counts(fn) == (0, 0, 0, 2)
    assert fn.last_frame == 4
    assert counts(feed([0, 1, 0, 1, 0, 1])) == (0, 0, 0, 2)  # every 2 frames
    assert counts(feed([*range(50, 83), *range(50, 60)])) == (0, 0, 0, 1)  # back by 32


def test_an_old_number_not_followed_by_its_successor_is_a_duplicate() -> None:
    assert counts(feed([*range(10), 5, 10, 11])) == (0, 1, 0, 0)
    assert counts(feed([*range(10), 5, 5, 10])) == (0, 2, 0, 0)
    assert counts(feed([*range(10), 5, 7, 10])) == (0, 2, 0, 0)
    fn = feed([*range(10), 5])  # nothing after it yet: a duplicate until told otherwise
    assert counts(fn) == (0, 1, 0, 0) and fn.last_frame == 9
    fn.irregular(6)
    assert counts(fn) == (0, 0, 0, 1) and fn.last_frame == 6
    assert counts(feed([*range(10), 9, 10])) == (0, 1, 0, 0)  # the newest again


def test_a_duplicated_restart_frame_is_one_duplicate_and_one_restart() -> None:
    assert counts(feed([*range(10), 0, 0, 1, 2])) == (0, 1, 0, 1)


def test_a_late_frame_after_a_burst_longer_than_the_window_is_reordered() -> None:
    # 3..42 lost, 44 overtakes 43: 43 was missing, within the window of the newest
    fn = feed([0, 1, 2, 44, 43, 45])
    assert counts(fn) == (40, 0, 1, 0)
    fn = feed([0, 1, 2, 44 + 500_000, 43 + 500_000])
    assert counts(fn) == (500_040, 0, 1, 0)
    # only the last REORDER_WINDOW numbers of a burst are remembered
    fn = feed([0, 100, 100 - REORDER_WINDOW, 100 - REORDER_WINDOW - 1])
    assert counts(fn) == (99 - 1, 0, 1, 1)


def test_a_restart_to_a_missing_number_leaves_it_a_gap() -> None:
    # 0 was lost before the u32 wrap; the sender restarts at 0 and goes on with 1, seen before
    assert counts(feed([TOP - 1, TOP, 1, 2, 3, 0, 1, 2])) == (1, 0, 0, 1)
    # two late frames in order are two late frames
    assert counts(feed([4, 5, 8, 6, 7, 9])) == (0, 0, 2, 0)


def test_restart_detection_works_across_the_u32_wrap() -> None:
    assert counts(feed([TOP - 3, TOP - 2, TOP - 1, TOP, TOP - 2, TOP - 1, TOP])) == (0, 0, 0, 1)
    assert counts(feed([TOP - 1, TOP, 0, 1, 2, TOP, 0, 1])) == (0, 0, 0, 1)
    assert counts(feed([TOP - 1, TOP, 0, 2, 1])) == (0, 0, 1, 0)


def test_note_many_counts_as_note_does() -> None:
    seq = [*range(10), 0, 1, 2, 7, 50, 49, 3, 4, 4, 60]
    a, b = feed(seq), FrameNumbers()
    b.note_many(seq[:11])
    b.note_many(seq[11:])
    assert a.as_dict() == b.as_dict()


def _faultable(n: int, first_block: bool) -> list[bool]:
    """Which frames of a block of ``n`` may carry a fault, as the replay decides (faults.py's
    PROTECTED): not the stream's first and last frame, not a restart's frame and the one after
    it, not the frame before a restart."""
    ok = [True] * n
    for i in (0, 1) if not first_block else (0,):
        if i < n:
            ok[i] = False
    ok[-1] = False  # before a restart, or the stream's last frame
    return ok


@settings(max_examples=300, deadline=None)
@given(
    first=st.one_of(st.integers(0, 1000), st.integers(TOP - 40, TOP)),
    blocks=st.lists(
        st.lists(st.one_of(st.just("ok"), st.just("dup"), st.just("reorder"),
                           st.tuples(st.just("drop"), st.integers(1, 80))),
                 min_size=2, max_size=120),
        min_size=1, max_size=5),
    back=st.lists(st.booleans(), min_size=5, max_size=5),
)
def test_counts_are_exact_for_any_mix_of_the_replays_faults(first, blocks, back) -> None:
    """Blocks of numbers, each after the first a restart (to 0, or back by more than the
    window); within a block drops (bursts too), duplicates and reorders as the replay makes
    them. The counts are exactly what was done."""
    wire: list[int] = []
    dropped = duplicated = reordered = 0
    base = newest = first
    wrapped = False
    for b, ops in enumerate(blocks):
        if b:  # back to 0 (when 0 is behind the newest and was not in that block: numbers that
            # were missing and come again in order read as late frames), else back by 2 windows
            if back[b] and 1 <= newest < FRAME_NUMBER_MODULUS // 2 and not wrapped:
                base = 0
            else:
                base = (newest - 2 * REORDER_WINDOW) % FRAME_NUMBER_MODULUS
        n = len(ops)
        ok = _faultable(n, b == 0)
        i = 0
        while i < n:
            num = (base + i) % FRAME_NUMBER_MODULUS
            op = ops[i] if ok[i] else "ok"
            if isinstance(op, tuple):  # a burst of drops, up to the next protected frame
                k = 0
                while k < op[1] and i < n and ok[i]:
                    k, i = k + 1, i + 1
                dropped += k
                continue
            if op == "reorder" and i + 1 < n:  # held, sent after the next (which goes unfaulted)
                wire += [(num + 1) % FRAME_NUMBER_MODULUS, num]
                reordered += 1
                i += 2
                continue
            wire.append(num)
            if op == "dup":
                wire.append(num)
                duplicated += 1
            i += 1
        newest = (base + n - 1) % FRAME_NUMBER_MODULUS  # the block's last frame always goes out
        wrapped = base + n - 1 >= FRAME_NUMBER_MODULUS
    fn = feed(wire)
    assert counts(fn) == (dropped, duplicated, reordered, len(blocks) - 1)
    many = FrameNumbers()
    many.note_many(wire)
    assert counts(many) == counts(fn)


@given(
    st.lists(
        st.tuples(st.integers(min_value=-40, max_value=60), st.integers(min_value=1, max_value=40)),
        max_size=40,
    )
)
def test_note_run_counts_as_note_many_on_the_numbers(runs) -> None:
    """Runs that go on (delta 0), jump ahead, or go back a little (restarts, duplicates)."""
    a, b = FrameNumbers(), FrameNumbers()
    end = 0
    for delta, n in runs:
        first = max(0, end + delta)
        a.note_run(first, n)
        b.note_many(list(range(first, first + n)))
        assert a.as_dict() == b.as_dict()
        end = first + n
