"""Fuzz every decoder and the Framer with 100,000 random and mutated packets (tools/fuzz_codecs.py):
the only outcomes allowed are a decoded result or a typed DecodeError."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "fuzz_codecs.py"


def _load_fuzzer():
    assert TOOL.exists(), f"{TOOL} is missing"  # the suite and the tool share one fuzzer
    spec = importlib.util.spec_from_file_location("fuzz_codecs", TOOL)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("fuzz_codecs", module)
    spec.loader.exec_module(module)
    return module


@pytest.mark.timeout(300)
def test_fuzz_100k_packets_only_records_or_typed_errors():
    fuzz = _load_fuzzer()
    rep = fuzz.run(packets=100_000, seed=20261213)
    assert not rep.failures, rep.summary()
    for name, fed in rep.fed.items():
        assert fed == 100_000, name
    # The mutations reach both outcomes in every codec family (the fuzz is not all noise).
    for name in ("calc.decode", "calc.decode_pnl", "calc_legacy.decode"):
        assert rep.ok[name] > 500, rep.summary()
        assert sum(v for (d, _), v in rep.errors.items() if d == name) > 10_000
    kinds = {k for (d, k) in rep.errors if d == "calc.decode"}
    assert {"too-short", "bad-start-token", "bad-end-token", "unknown-version",
            "unknown-device-type", "bad-data-count", "bad-field-mask", "too-many-segments",
            "bad-lost-word", "non-finite"} <= kinds, kinds
    assert rep.framer_frames["calc"] > 1000 and rep.framer_frames["calc-legacy"] > 1000
    # command frames: decoded and refused by kind, and cut out of the stream by the framer
    assert rep.ok["command.decode_message"] > 50, rep.summary()
    assert {"command-bad-json", "command-bad-trailer"} <= {
        k for (d, k) in rep.errors if d == "command.decode"}, rep.summary()
    assert rep.framer_frames["calc commands"] > 1000, rep.summary()


def test_fuzz_seeds_decode_cleanly():
    fuzz = _load_fuzzer()
    seeds = fuzz.build_seeds(0)
    from mocapstream.codecs import calc, calc_legacy

    for data in seeds["calc"]:
        assert len(calc.decode_pnl(data)[0]) >= 1
    for data in seeds["calc-legacy"]:
        assert len(calc_legacy.decode(data)) >= 1
