"""``mocapstream demo``: the README's first command, run as a user (and CI, with no TTY) runs it."""

from __future__ import annotations

import json
import subprocess
import sys


def _demo(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mocapstream", "demo", *args],
                          capture_output=True, text=True, timeout=60)


def test_demo_json_summary_counts_every_frame():
    r = _demo("--seconds", "1", "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads(r.stdout)
    # the bundled capture is 60 Hz (its file name says so): 1 s of schedule is 60 frames
    assert s["ok"] is True
    assert s["rate_hz"] == 60.0 and s["format"] == "calc"
    assert s["frames_sent"] == s["frames_received"] == 60
    assert s["gaps"] == s["duplicates"] == s["malformed_total"] == 0 and s["malformed"] == {}
    assert s["lost_pct"] is not None and 0 <= s["lost_pct"] < 100
    assert s["replay"]["faults"]["dropped"] == 0
    stream = s["receiver"]["streams"]["0"]
    assert stream["frames"] == 60 and stream["last_frame"] == 59


def test_demo_human_output_without_a_tty():
    r = _demo("--seconds", "1.5", "--interval", "0.5")
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout == ""  # human text is on stderr
    out = r.stderr
    assert "frames sent 90, received 90, gaps 0" in out
    assert "OK: every frame sent was received, no gaps" in out
    assert "Lost:" in out and "\x1b[" not in out  # plain lines on a pipe


def test_demo_bvh_format():
    r = _demo("--seconds", "0.5", "--format", "bvh", "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads(r.stdout)
    assert s["frames_sent"] == s["frames_received"] == 30 and s["gaps"] == 0
    assert s["lost_pct"] is None  # BVH does not carry Lost
