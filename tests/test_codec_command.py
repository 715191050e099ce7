"""MocapApi command frames (codecs.command, docs/PROTOCOL.md "Remote commands"): golden frames
written byte by byte from the layout, round trips, typed errors, and the TCP framer cutting them
out of a data stream split at every byte."""

from __future__ import annotations

import json
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream.codecs import Framer, calc, command
from mocapstream.errors import DecodeError
from mocapstream.record import FLOAT_FIELDS, empty_frames


def _frame(body: bytes) -> bytes:
    """The layout, written out: DF D4, 4A 00, u32 LE length, JSON, DF E4."""
    return bytes([0xDF, 0xD4, 0x4A, 0x00]) + struct.pack("<I", len(body)) + body + bytes(
        [0xDF, 0xE4])


GOLDEN_COMMAND = (b'{"Command":"StartRecored","Index":7,"TakeName":"take1",'
                  b'"TimeStamp":12.5,"Type":"Command"}')
GOLDEN_RESULT = (b'{"Code":0,"Command":"StartRecored","Index":7,"Message":"ok",'
                 b'"TimeStamp":13.25,"Type":"Result"}')


def test_golden_command_frame_encodes_and_decodes():
    cmd = command.Command("StartRecored", 7, 12.5, {"TakeName": "take1"})
    assert command.encode_message(cmd) == _frame(GOLDEN_COMMAND)
    assert command.decode_message(_frame(GOLDEN_COMMAND)) == cmd
    assert _frame(GOLDEN_COMMAND)[:8].hex() == "dfd44a00" + f"{len(GOLDEN_COMMAND):02x}000000"


def test_golden_reply_frames_encode_and_decode():
    res = command.Result("StartRecored", 7, 0, "ok", 13.25)
    assert command.encode_message(res) == _frame(GOLDEN_RESULT)
    assert command.decode_message(_frame(GOLDEN_RESULT)) == res and res.ok
    resp = _frame(b'{"Command":"StartRecored","Index":7,"Type":"Response"}')
    assert command.encode_message(command.Response("StartRecored", 7)) == resp
    assert command.decode_message(resp) == command.Response("StartRecored", 7)
    note = _frame(b'{"RecordStarted":{"TakeName":"take1"},"Type":"Notify"}')
    assert command.encode_message(command.Notify("RecordStarted", {"TakeName": "take1"})) == note
    assert command.decode_message(note) == command.Notify("RecordStarted", {"TakeName": "take1"})


def test_key_order_and_whitespace_do_not_matter():
    body = b'{ "Type": "Command", "TimeStamp": 12.5, "TakeName": "take1", "Index": 7, ' \
           b'"Command": "StartRecored" }'
    assert command.decode_message(_frame(body)) == command.decode_message(_frame(GOLDEN_COMMAND))


@pytest.mark.parametrize("data, kind", [
    (b"\xdf\xd4\x00\x00" + _frame(b"{}")[4:], "command-bad-magic"),
    (b"\xdf\xd4\x4a\x00" + struct.pack("<I", command.MAX_PAYLOAD + 1) + b"{}\xdf\xe4",
     "command-bad-length"),
    (_frame(b"{}")[:-2] + b"\xdf\xe5", "command-bad-trailer"),
    (_frame(b'{"Type":'), "command-bad-json"),
    (_frame(b"\xff\xfe"), "command-bad-json"),
    (_frame(b"[1,2]"), "command-not-object"),
    (_frame(b"{}")[:-1], "too-short"),
    (_frame(b"{}") + b"\x00", "command-bad-length"),
    (_frame(b'{"Type":"Result","Command":"X","Index":1,"Code":0,"Message":""}'),
     "command-bad-json"),  # a Result without TimeStamp: MocapApi aborts on it, we refuse it
])
def test_bad_frames_raise_typed_errors(data, kind):
    with pytest.raises(DecodeError) as e:
        command.decode_message(data)
    assert e.value.kind == kind


_text = st.text(max_size=20)
_value = st.one_of(st.integers(-2**31, 2**31), _text, st.booleans(),
                   st.floats(allow_nan=False, allow_infinity=False))


@settings(max_examples=200, deadline=None)
@given(name=_text, index=st.integers(0, 2**32 - 1),
       ts=st.floats(allow_nan=False, allow_infinity=False),
       fields=st.dictionaries(_text.filter(lambda k: k not in ("Type", "Command", "Index",
                                                                "TimeStamp")), _value,
                              max_size=4))
def test_command_round_trip(name, index, ts, fields):
    cmd = command.Command(name, index, ts, fields)
    assert command.decode_message(command.encode_message(cmd)) == cmd


@settings(max_examples=200, deadline=None)
@given(name=_text, index=st.integers(0, 2**32 - 1), code=st.integers(-2**31, 2**31),
       message=_text, ts=st.floats(allow_nan=False, allow_infinity=False))
def test_result_round_trip(name, index, code, message, ts):
    res = command.Result(name, index, code, message, ts)
    assert command.decode_message(command.encode_message(res)) == res


def test_json_is_compact():
    frame = command.encode({"Type": "Command", "Command": "StopRecored", "Index": 1,
                            "TimeStamp": 1.0})
    body = frame[8:-2]
    assert b" " not in body and json.loads(body)["Command"] == "StopRecored"


# --- the framer ---------------------------------------------------------------------------


def _calc(n: int) -> list[bytes]:
    f = empty_frames(1)
    for name in FLOAT_FIELDS:
        f[name] = 0.5
    f["lost"] = 0
    out = []
    for i in range(n):
        f["frame"] = i
        out.append(calc.encode(f, n_segments=2))
    return out


def _interleaved() -> tuple[bytes, list[bytes], list[bytes]]:
    data = _calc(4)
    cmds = [command.encode_message(command.Command("StopCapture", i, 1.0 + i,
                                                   {"ExtraFlag": "Hibernate"}))
            for i in range(3)]
    stream = data[0] + cmds[0] + data[1] + data[2] + cmds[1] + cmds[2] + data[3]
    return stream, data, cmds


def test_framer_hands_up_commands_interleaved_with_data_split_at_every_byte():
    stream, data, cmds = _interleaved()
    for cut in range(1, len(stream)):
        fr = Framer("calc")
        frames = fr.feed(stream[:cut]) + fr.feed(stream[cut:]) + fr.finish()
        assert frames == data, cut
        assert fr.take_commands() == cmds and len(cmds) == 3, cut
        assert fr.take_commands() == [], cut  # handed up once
        assert fr.skipped_bytes == 0 and not fr.errors, (cut, fr.errors)


def test_framer_byte_by_byte_and_commands_come_in_order():
    stream, data, cmds = _interleaved()
    fr = Framer("calc")
    frames, got = [], []
    for i in range(len(stream)):
        frames += fr.feed(stream[i:i + 1])
        got += fr.take_commands()
    frames += fr.finish()
    assert frames == data and got == cmds and fr.skipped_bytes == 0


def test_framer_without_commands_counted_them_as_skipped_garbage_before():
    """What the framer did before it knew command frames: skipped bytes. Now none."""
    stream, _, cmds = _interleaved()
    fr = Framer("calc")
    fr.feed(stream)
    fr.finish()
    assert fr.skipped_bytes == 0 and fr.take_commands() == cmds


def test_framer_skips_a_command_frame_with_a_bad_trailer_and_goes_on():
    bad = command.encode({"Type": "Command"})[:-2] + b"\x00\x00"
    data = _calc(2)
    fr = Framer("calc")
    frames = fr.feed(data[0] + bad + data[1]) + fr.finish()
    assert frames == data and fr.take_commands() == []
    assert fr.errors["command-bad-trailer"] == 1 and fr.skipped_bytes > 0


def test_framer_finds_a_command_after_garbage():
    cmd = command.encode({"Type": "Command", "Command": "StopRecored", "Index": 1,
                          "TimeStamp": 0.0})
    data = _calc(1)
    fr = Framer("bvh")
    fr.feed(b"xyz" + cmd)
    assert fr.take_commands() == [cmd] and fr.skipped_bytes == 3
    fr = Framer("calc")
    assert fr.feed(b"\x01\x02" + cmd + data[0]) + fr.finish() == data
    assert fr.take_commands() == [cmd]


def test_a_command_right_after_a_cut_data_frame_is_kept_and_the_cut_counted():
    """A data frame cut short, then a command frame: the command is handed up (it used to be
    skipped with the cut frame's bytes), the cut is one too-short frame, the next frames whole;
    fed whole and split at every byte."""
    stream, data, cmds = _interleaved()
    first = data[0]
    cut_frame = data[1][: len(data[1]) // 2]
    stream = first + cut_frame + cmds[0] + data[2]
    for step in (len(stream), 1, 3, 1000):
        fr = Framer("calc")
        frames = []
        for at in range(0, len(stream), step):
            frames += fr.feed(stream[at:at + step])
        frames += fr.finish()
        assert frames == [first, data[2]], step
        assert fr.take_commands() == [cmds[0]], step
        assert fr.skipped_bytes == len(cut_frame) and fr.errors == {"too-short": 1}, step
