"""The stream framer: partial frames across reads, garbage, cut streams, oversize, Advanced BVH."""

from __future__ import annotations

import gzip
import os
import random
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream.codecs import Framer, calc, calc_legacy
from mocapstream.record import FLOAT_FIELDS, empty_frames


def calc_frames(n: int, *, n_segments: int = 1, mask: int = 0xFF) -> list[bytes]:
    out = []
    f = empty_frames(1)
    for name in FLOAT_FIELDS:
        f[name] = 0.25
    f["lost"] = 0
    for i in range(n):
        f["frame"] = i
        out.append(calc.encode(f, n_segments=n_segments, field_mask=mask))
    return out


def legacy_frames(n: int) -> list[bytes]:
    f = empty_frames(1)
    for name in FLOAT_FIELDS:
        f[name] = 1.5
    out = []
    for i in range(n):
        f["frame"] = i
        out.append(calc_legacy.encode(f, n_segments=2))
    return out


def feed_all(fr: Framer, chunks) -> list[bytes]:
    got: list[bytes] = []
    for c in chunks:
        got += fr.feed(c)
    return got


@pytest.mark.parametrize("fmt,make", [("calc", calc_frames), ("calc-legacy", legacy_frames)])
def test_split_at_every_byte_position(fmt, make):
    frames = make(3)
    stream = b"".join(frames)
    for cut in range(len(stream) + 1):
        fr = Framer(fmt)
        got = feed_all(fr, [stream[:cut], stream[cut:]])
        assert got == frames, cut
        assert fr.skipped_bytes == 0 and fr.buffered == 0 and not fr.errors


def test_two_cuts_and_byte_by_byte():
    frames = calc_frames(3)
    stream = b"".join(frames)
    rng = random.Random(1)
    for _ in range(200):
        a, b = sorted(rng.sample(range(len(stream) + 1), 2))
        fr = Framer("calc")
        assert feed_all(fr, [stream[:a], stream[a:b], stream[b:]]) == frames
    fr = Framer("calc")
    assert feed_all(fr, [stream[i:i + 1] for i in range(len(stream))]) == frames


def test_full_frames_split_at_a_stride():
    frames = calc_frames(2, n_segments=59)
    stream = b"".join(frames)
    for cut in range(0, len(stream) + 1, 37):
        fr = Framer("calc")
        assert feed_all(fr, [stream[:cut], stream[cut:]]) == frames


def garbage(rng: random.Random, n: int) -> bytes:
    """Random bytes with fake start tokens (CF DC) sprinkled in, none followed by a header."""
    g = bytearray(rng.randbytes(n))
    for _ in range(max(1, n // 40)):
        i = rng.randrange(0, max(1, n - 1))
        g[i:i + 2] = b"\xcf\xdc"
    return bytes(g)


def test_garbage_between_frames_is_skipped_and_counted():
    rng = random.Random(7)
    frames = calc_frames(20, n_segments=3)
    junk = [garbage(rng, rng.randrange(1, 300)) for _ in frames]
    stream = b"".join(j + f for j, f in zip(junk, frames, strict=True))
    for chunk in (1, 7, 64, 1000, len(stream)):
        fr = Framer("calc")
        got = feed_all(fr, [stream[i:i + chunk] for i in range(0, len(stream), chunk)])
        assert got == frames, chunk
        assert fr.skipped_bytes == sum(map(len, junk))
        assert fr.buffered == 0
        assert sum(fr.errors.values()) >= 1  # the fake start tokens were seen and counted


def test_frame_with_bad_end_token_is_resynchronised():
    frames = calc_frames(3)
    bad = bytearray(frames[1])
    bad[62] = 0
    fr = Framer("calc")
    got = fr.feed(frames[0] + bytes(bad) + frames[2])
    assert got == [frames[0], frames[2]]
    assert fr.errors["bad-end-token"] == 1
    assert fr.skipped_bytes == len(bad)


def test_truncated_frame_costs_that_frame_only():
    # A frame cut short inside a byte stream: its header claims 504 bytes, which would take the
    # next frame's first bytes; the next frame's header inside those bytes says it was cut.
    frames = calc_frames(4, n_segments=5)
    fr = Framer("calc")
    got = fr.feed(frames[0] + frames[1][:100] + frames[2])
    assert got == [frames[0], frames[2]]
    assert fr.feed(frames[3]) == [frames[3]]
    assert fr.skipped_bytes == 100  # the cut frame's bytes, nothing of the next one
    assert fr.errors == {"too-short": 1}


@pytest.mark.parametrize("fmt,make", [("calc", calc_frames), ("calc-legacy", legacy_frames)])
def test_a_frame_cut_anywhere_costs_that_frame_only_at_any_read_split(fmt, make):
    frames = make(4)
    n = len(frames[1])
    edges = {1, 2, 3, 61, 62, 63, 64, 65, 66, n - 66, n - 65, n - 64, n - 63, n - 3, n - 2, n - 1}
    for k in sorted(edges | set(range(1, n, 9))):  # the second frame cut to k bytes
        stream = frames[0] + frames[1][:k] + frames[2] + frames[3]
        for cut in range(len(stream) + 1):
            fr = Framer(fmt)
            got = feed_all(fr, [stream[:cut], stream[cut:]])
            assert got == [frames[0], frames[2], frames[3]], (k, cut)
            assert fr.skipped_bytes == k and fr.buffered == 0, (k, cut)


def _random_calc(rng: random.Random, i: int, segs: int) -> bytes:
    """A Calc frame header with random payload bytes (start tokens turn up inside them)."""
    payload = rng.randbytes(88 * segs)
    frame = bytearray(calc_frames(1, n_segments=segs)[0][:64])
    struct.pack_into("<I", frame, 46, i)
    return bytes(frame + payload)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 40), sizes=st.integers(1, 3),
       cut_p=st.floats(0, 0.5), reads=st.integers(1, 30))
def test_truncated_frames_anywhere_every_whole_frame_is_recovered(seed, n, sizes, cut_p, reads):
    rng = random.Random(seed)
    segs = rng.sample(range(1, 6), sizes)
    # the first frames show every length (see the framer's docstring), then any of them
    frames = [_random_calc(rng, i, segs[i] if i < sizes else rng.choice(segs))
              for i in range(sizes + n)]
    whole, stream, cut_bytes, after_cut = [], b"", 0, False
    for j, f in enumerate(frames):
        if sizes <= j < len(frames) - 1 and rng.random() < cut_p:  # the last one whole
            # right after a cut frame, one whose header is whole (a cut frame is told by the
            # next header found inside its bytes)
            k = rng.randint(64 if after_cut else 1, len(f) - 1)
            stream += f[:k]
            cut_bytes += k
            after_cut = True
        else:
            stream += f
            whole.append(f)
            after_cut = False
    points = sorted(rng.randint(0, len(stream)) for _ in range(reads))
    chunks = [stream[a:b] for a, b in zip([0, *points], [*points, len(stream)], strict=True)]
    fr = Framer("calc")
    # finish(): a last frame with a start token among its last bytes waits for what follows
    assert feed_all(fr, chunks) + fr.finish() == whole
    assert fr.skipped_bytes == cut_bytes and fr.buffered == 0


def test_a_cut_bvh_frame_costs_that_frame_only():
    frames = [_bvh_frame(i) for i in range(3)]
    for k in (1, 30, 64, 200, len(frames[0]) - 1):
        fr = Framer("bvh")
        got = feed_all(fr, [frames[0] + frames[1][:k], frames[2] + frames[0]])
        assert got == [frames[0], frames[2], frames[0]], k
        assert fr.skipped_bytes == k


def test_a_start_token_at_the_end_of_a_frame_waits_for_the_next_bytes():
    frames = calc_frames(3, n_segments=2)
    tail = bytearray(frames[1])
    tail[-4:] = b"\x00\xcf\xdc\x00"  # could begin a frame that cuts this one short
    tail = bytes(tail)
    fr = Framer("calc")
    assert fr.feed(frames[0] + tail) == [frames[0]]
    assert fr.feed(frames[2][:30]) == []  # not yet told: the header after the token is cut
    assert fr.feed(frames[2][30:]) == [tail, frames[2]]
    assert fr.skipped_bytes == 0 and not fr.errors
    fr = Framer("calc")
    assert fr.feed(tail) == []
    assert fr.finish() == [tail]  # no more bytes: it was whole
    assert fr.buffered == 0 and fr.finish() == []
    cut = Framer("calc")
    assert cut.feed(frames[0][:100]) == [] and cut.finish() == [] and cut.buffered == 100


def test_a_datagram_with_a_cut_frame_then_a_whole_one():
    frames = calc_frames(2, n_segments=3)
    fr = Framer("calc")
    assert fr.split(frames[0][:200] + frames[1]) == [frames[1]]
    assert fr.skipped_bytes == 200


def test_cut_stream_holds_the_partial_frame():
    frames = calc_frames(2, n_segments=59)
    fr = Framer("calc")
    assert fr.feed(frames[0] + frames[1][:1000]) == [frames[0]]
    assert fr.buffered == 1000
    fr.reset()
    assert fr.buffered == 0
    assert fr.feed(frames[1]) == [frames[1]]


def test_oversized_frame_is_dropped_and_stream_continues():
    big = calc_frames(1, n_segments=59)[0]  # 5256 bytes
    small = calc_frames(2, n_segments=1)
    fr = Framer("calc", max_buffer=4096)
    got = feed_all(fr, [small[0] + big[:3000], big[3000:] + small[1]])
    assert got == small
    assert fr.errors["oversized"] == 1
    assert fr.skipped_bytes == len(big)


def test_buffer_stays_bounded_on_endless_garbage():
    rng = random.Random(3)
    fr = Framer("calc", max_buffer=4096)
    for _ in range(300):
        assert fr.feed(garbage(rng, 1500)) == []
        assert fr.buffered <= 4096
    good = calc_frames(1)[0]
    assert fr.feed(good) == [good]


def test_text_buffer_bounded_without_delimiter():
    fr = Framer("bvh-string", max_buffer=2048)
    for _ in range(10):
        fr.feed(b"1" * 1000)
        assert fr.buffered <= 2048
    assert fr.errors["oversized"] >= 1
    assert fr.feed(b"||0 A 1 2 3 ||") == [b"0 A 1 2 3"]


def advanced_frame(payload: bytes) -> bytes:
    body = gzip.compress(payload)
    return b"CCCC" + struct.pack("<I", len(body)) + body


@pytest.mark.parametrize("fmt", ["calc", "bvh"])
def test_advanced_bvh_is_reported_unsupported(fmt):
    if fmt == "bvh":
        from mocapstream.codecs import bvh

        pose = bvh.decode(_bvh_frame())[0]
        frames = [bvh.encode(pose, header="bvh", with_disp=False) for _ in range(2)]
    else:
        frames = calc_frames(2)
    adv = advanced_frame(os.urandom(3000))
    stream = frames[0] + adv + frames[1]
    for cut in (0, 3, 9, 100, len(frames[0]) + 5, len(frames[0]) + len(adv) - 1):
        fr = Framer(fmt)
        got = feed_all(fr, [stream[:cut], stream[cut:]])
        assert got == frames, cut
        assert fr.unsupported_frames == 1 and fr.errors["unsupported"] == 1
        assert fr.unsupported_bytes == len(adv)
        assert fr.skipped_bytes == 0


def _bvh_frame(index: int = 5) -> bytes:
    """A BVH 1.1 frame written by hand (WithDisp 0: 180 floats), for the framer only."""
    h = (
        b"\xff\xdd" + bytes([1, 0, 1, 1]) + struct.pack("<H", 180) + bytes([0, 0])
        + struct.pack("<I", 0) + b"\0" * 32 + struct.pack("<I", index) + bytes(4)
        + struct.pack("<I", 0) + bytes(4) + b"\xff\xee"
    )
    assert len(h) == 64
    return h + struct.pack("<180f", *([0.0] * 180))


def test_bvh_framing_uses_the_bvh_codec():
    frame = _bvh_frame()
    fr = Framer("bvh")
    stream = b"junk" + frame + frame
    assert feed_all(fr, [stream[:100], stream[100:]]) == [frame, frame]
    assert fr.skipped_bytes == 4


def test_cccc_without_gzip_is_garbage():
    frames = calc_frames(1)
    fr = Framer("calc")
    junk = b"CCCC" + struct.pack("<I", 5) + b"nogzip"
    assert fr.feed(junk + frames[0]) == frames
    assert fr.unsupported_frames == 0 and fr.skipped_bytes == len(junk)


def test_text_frames():
    fr = Framer("bvh-string")
    stream = b"0 Alice 1.0 2.0 ||\r\n1 Bob 3 4 ||  ||2 C 5 ||"
    for cut in range(len(stream) + 1):
        fr = Framer("bvh-string")
        got = feed_all(fr, [stream[:cut], stream[cut:]])
        assert got == [b"0 Alice 1.0 2.0", b"1 Bob 3 4", b"2 C 5"], cut


def test_split_datagram_keeps_no_state():
    frames = calc_frames(3)
    fr = Framer("calc")
    fr.feed(frames[0][:10])  # a partial frame from the stream side
    assert fr.split(frames[1] + frames[2] + frames[0][:20]) == [frames[1], frames[2]]
    assert fr.skipped_bytes == 20
    assert fr.buffered == 10
    assert fr.feed(frames[0][10:]) == [frames[0]]
    t = Framer("bvh-string")
    assert t.split(b"0 A 1 2 3") == [b"0 A 1 2 3"]
    assert t.split(b"0 A 1 ||1 B 2 ||") == [b"0 A 1", b"1 B 2"]


def test_many_small_frames_in_one_read():
    frames = calc_frames(1, n_segments=1, mask=0x02)
    stream = frames[0] * 50_000  # 4 MB in one read: linear work, bounded afterwards
    fr = Framer("calc", max_buffer=1 << 20)
    got = fr.feed(stream)
    assert len(got) == 50_000 and fr.buffered == 0 and fr.frames == 50_000


def test_never_raises_on_random_input():
    rng = np.random.default_rng(5)
    for fmt in ("calc", "calc-legacy", "bvh-string"):
        fr = Framer(fmt, max_buffer=8192)
        for _ in range(500):
            fr.feed(rng.bytes(int(rng.integers(0, 400))))
            assert fr.buffered <= 8192


def test_unknown_format_and_bad_max_buffer():
    with pytest.raises(ValueError, match="unknown format 'xyz'"):
        Framer("xyz")
    with pytest.raises(ValueError, match="max_buffer"):
        Framer("calc", max_buffer=10)


def test_feed_accepts_memoryview_and_bytearray():
    frames = calc_frames(2)
    stream = bytearray(b"".join(frames))
    fr = Framer("calc")
    mv = memoryview(stream)
    assert fr.feed(mv[:30]) + fr.feed(mv[30:]) == frames
    assert fr.feed(bytearray(frames[0])) == [frames[0]]
