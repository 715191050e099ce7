"""Seeded fault injection: deterministic, one fault per packet, counted exactly."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream.replay.faults import FaultConfig, FaultInjector, FrameNumbering


def _corrupt(p: bytes) -> bytes:
    return b"#" + p[1:]


def _packets(n: int) -> list[bytes]:
    return [b"P%06d-" % i + b"x" * 20 for i in range(n)]


def test_config_is_checked():
    with pytest.raises(ValueError, match="between 0 and 1"):
        FaultConfig(drop=-0.1)
    with pytest.raises(ValueError, match="must not exceed 1"):
        FaultConfig(drop=0.6, corrupt=0.6)
    with pytest.raises(ValueError, match="at least 2"):
        FaultConfig(restart_every=0)
    with pytest.raises(ValueError, match="duplicates to any receiver"):
        FaultConfig(restart_every=1)
    assert not FaultConfig().active
    assert FaultConfig(restart_every=5).active


def test_no_faults_passes_everything_through():
    inj = FaultInjector(FaultConfig(), _corrupt)
    out = [q for p in _packets(50) for q in inj.apply(0, p)]
    assert out == _packets(50)
    assert set(inj.counts.values()) == {0}


def _run(cfg: FaultConfig, n: int, avatars: int = 1):
    inj = FaultInjector(cfg, _corrupt)
    out = []
    for p in _packets(n):
        for a in range(avatars):
            out += [(a, q) for q in inj.apply(a, p)]
    out += [(-1, q) for q in inj.flush()]
    return inj, out


def test_same_seed_same_faults_other_seed_other_faults():
    cfg = FaultConfig(drop=0.1, duplicate=0.1, reorder=0.1, truncate=0.1, corrupt=0.1, seed=7)
    a, out_a = _run(cfg, 500)
    b, out_b = _run(cfg, 500)
    assert out_a == out_b and a.counts == b.counts
    _, out_c = _run(FaultConfig(drop=0.1, duplicate=0.1, seed=8), 500)
    assert out_c != out_a


def test_each_fault_looks_as_documented():
    cfg = FaultConfig(drop=0.1, duplicate=0.1, reorder=0.1, truncate=0.1, corrupt=0.1, seed=3)
    inj, out = _run(cfg, 2000)
    pk = _packets(2000)
    sent = [q for _, q in out]
    intact = [q for q in sent if q in set(pk)]
    assert sum(q.startswith(b"#") for q in sent) == inj.counts["corrupted"]
    assert sum(q not in set(pk) and not q.startswith(b"#") for q in sent) == inj.counts["truncated"]
    assert len(intact) - len(set(intact)) == inj.counts["duplicated"]
    assert len(pk) - len(set(intact)) == (
        inj.counts["dropped"] + inj.counts["truncated"] + inj.counts["corrupted"]
    )
    order = [pk.index(q) for q in dict.fromkeys(intact)]
    inversions = sum(1 for x, y in itertools.pairwise(order) if y < x)
    assert inversions == inj.counts["reordered"]
    for kind in ("dropped", "duplicated", "reordered", "truncated", "corrupted"):
        assert 120 < inj.counts[kind] < 290, kind  # about 10 % of 2000, seeded


def test_reorder_of_the_last_packet_is_not_counted():
    cfg = FaultConfig(reorder=1.0)
    inj = FaultInjector(cfg, _corrupt)
    assert inj.apply(0, b"a") == []
    assert inj.apply(0, b"b") == [b"b", b"a"]
    assert inj.apply(0, b"c") == []
    assert inj.counts["reordered"] == 2
    assert inj.flush() == [b"c"]
    assert inj.counts["reordered"] == 1


def test_reorder_is_per_avatar():
    inj = FaultInjector(FaultConfig(reorder=1.0), _corrupt)
    assert inj.apply(0, b"a0") == []
    assert inj.apply(1, b"a1") == []
    assert inj.apply(0, b"b0") == [b"b0", b"a0"]
    assert inj.apply(1, b"b1") == [b"b1", b"a1"]


@settings(max_examples=40)
@given(
    probs=st.lists(st.floats(0, 0.2), min_size=5, max_size=5),
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(0, 300),
    avatars=st.integers(1, 3),
)
def test_packet_accounting_holds_for_any_config(probs, seed, n, avatars):
    cfg = FaultConfig(*probs, seed=seed)
    inj, out = _run(cfg, n, avatars)
    c = inj.counts
    assert len(out) == n * avatars - c["dropped"] + c["duplicated"]


def test_frame_numbering_restarts_every_n_per_avatar():
    num = FrameNumbering(restart_every=4)
    got = [num.number(0, f) for f in range(100, 110)]
    assert got == [100, 101, 102, 103, 0, 1, 2, 3, 0, 1]
    assert num.restarts == 2
    assert [num.number(1, f) for f in range(5)] == [0, 1, 2, 3, 0]
    assert num.restarts == 3
    plain = FrameNumbering()
    assert [plain.number(0, f) for f in (5, 6, 9)] == [5, 6, 9]


def test_frames_around_a_restart_are_known():
    num = FrameNumbering(restart_every=3)
    before, restarted = [], []
    for f in range(7):
        num.number(0, f)
        before.append(num.before_restart(0))
        restarted.append(num.restarted)
    assert before == [False, False, True, False, False, True, False]
    assert restarted == [False, False, False, True, False, False, True]
    inj = FaultInjector(FaultConfig(reorder=1.0), _corrupt)
    assert inj.apply(0, b"a", faultable=False) == [b"a"]
    assert inj.counts["reordered"] == 0


def test_a_loop_wrap_starts_the_counter_again():
    num = FrameNumbering(restart_every=4)
    got = [num.number(0, f) for f in range(100, 106)]
    got += [num.number(0, 100, wrap=True)] + [num.number(0, f) for f in range(101, 106)]
    # with restart_every: 0 at the wrap, and the period starts again there
    assert got == [100, 101, 102, 103, 0, 1, 0, 1, 2, 3, 0, 1]
    assert num.restarts == 2  # the wrap itself is a loop, not a counter restart
    plain = FrameNumbering()
    got = [plain.number(0, f) for f in (100, 101)] + [plain.number(0, 100, wrap=True)]
    assert got == [100, 101, 100]  # the capture's own numbers again


def test_frames_around_every_restart_are_protected():
    num = FrameNumbering(restart_every=5)
    flags = []
    for f in range(12):
        num.number(0, f)
        flags.append(num.protect)
    # the frame before a restart, the restart's frame and the one after it
    assert flags == [False, False, False, False, True, True, True, False, False, True, True, True]
    num = FrameNumbering()
    flags = []
    for f, wrap in ((0, False), (1, False), (2, False), (0, True), (1, False), (2, False)):
        num.number(0, f, wrap)
        flags.append(num.protect)
    assert flags == [False, False, False, True, True, False]  # a loop wrap and the frame after


def test_expected_is_what_a_receiver_counts_of_the_intact_packets():
    cfg = FaultConfig(drop=0.2, duplicate=0.1, reorder=0.1, truncate=0.05, corrupt=0.05, seed=4)
    inj = FaultInjector(cfg, _corrupt)
    for i, p in enumerate(_packets(400)):
        inj.apply(0, p, faultable=0 < i < 399, number=i)
    inj.flush()
    c = inj.counts
    assert inj.expected() == {
        "gaps": c["dropped"] + c["truncated"] + c["corrupted"], "duplicates": c["duplicated"],
        "reordered": c["reordered"], "restarts": 0,
    }
    assert min(c.values()) > 0
    assert FaultInjector(cfg, _corrupt).expected() == dict.fromkeys(
        ("gaps", "duplicates", "reordered", "restarts"), 0)
