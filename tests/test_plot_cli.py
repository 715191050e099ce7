"""``mocapstream plot``: PNG, SVG and PDF by the extension, every kind of capture, the contract's
statuses and one-line errors, and the command line without matplotlib (docs/PLOT.md)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import mocapstream
from mocapstream.cli import main
from mocapstream.cli.report import validate
from mocapstream.skeleton import AXIS_STUDIO
from mocapstream.synth import generate

from .cli_helpers import ENV
from .test_bvh_file import write_bvh, zxy_with_positions

REPO = Path(__file__).resolve().parents[1]
FIXTURE = str(REPO / "fixtures" / "walk-240hz-lost.csv.gz")

MAGIC = {"png": b"\x89PNG\r\n\x1a\n", "pdf": b"%PDF-", "svg": b"<?xml"}


@pytest.mark.parametrize("fmt", ["png", "svg", "pdf"])
def test_the_extension_says_the_format(fmt: str, tmp_path: Path, capfd) -> None:
    out = tmp_path / f"walk.{fmt}"
    assert main(["plot", FIXTURE, "--out", str(out)]) == 0
    data = out.read_bytes()
    assert data.startswith(MAGIC[fmt])
    if fmt == "svg":
        assert b"<svg" in data[:2000]
    err = capfd.readouterr().err
    assert f"plotted 360 frames of avatar 0 (lost, trajectories, skeleton): {FIXTURE}" in err
    assert "note: timing left out: no receive times" in err
    assert [p.name for p in tmp_path.iterdir()] == [out.name]  # no working file left


def test_an_mcap_recording_with_two_avatars_and_receive_times(tmp_path: Path, capfd) -> None:
    a, b = generate(240, 60.0, seed=1), generate(240, 60.0, seed=2, avatar=1)
    for f in (a, b):
        f["recv_mono_ns"] = 10**12 + np.round(np.arange(240) * 1e9 / 60).astype(np.int64)
    path = tmp_path / "rec.mcap"
    with mocapstream.create_capture(path) as sink:
        sink.write(np.concatenate([a, b]))
    out = tmp_path / "rec.png"
    assert main(["plot", str(path), "--out", str(out), "--avatar", "1", "--json"]) == 0
    line = json.loads(capfd.readouterr().out)
    assert validate(line) == []
    assert (line["command"], line["type"], line["avatar"], line["frames"], line["rate_hz"]) == (
        "plot", "summary", 1, 240, 60.0)
    assert line["panels"] == ["lost", "trajectories", "skeleton", "timing"]
    assert line["file"] == str(out) and line["format"] == "png" and line["receive_times"]
    assert line["lost_pct"] == pytest.approx(100 * np.mean(b["lost"] == 1))
    assert out.read_bytes().startswith(MAGIC["png"])


def test_bvh_and_csv_gz_input(tmp_path: Path, capfd) -> None:
    rng = np.random.default_rng(3)
    values = rng.uniform(-30, 30, (20, 59 * 6)).round(3).astype(np.float32)
    bvh = write_bvh(tmp_path / "take.bvh", AXIS_STUDIO, zxy_with_positions, values)
    assert main(["plot", str(bvh), "--out", str(tmp_path / "bvh.svg"), "--json",
                 "--joints", "Hips,Head", "--at", "0.05,0.1"]) == 0
    line = json.loads(capfd.readouterr().out)
    assert (line["frames"], line["rate_hz"], line["lost_pct"]) == (20, 100.0, None)
    assert (tmp_path / "bvh.svg").read_bytes().startswith(MAGIC["svg"])
    gz = tmp_path / "take-60hz.csv.gz"
    with mocapstream.create_capture(gz) as sink:
        sink.write(generate(90, 60.0))
    assert main(["plot", str(gz), "--out", str(tmp_path / "gz.pdf"), "--panels", "lost"]) == 0
    assert (tmp_path / "gz.pdf").read_bytes().startswith(MAGIC["pdf"])
    assert "(lost)" in capfd.readouterr().err


def run_plot(args: list[str], capfd) -> tuple[int, str]:
    status = main(["plot", *args])
    out, err = capfd.readouterr()
    assert out == "" and "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mocapstream plot: "), err
    return status, lines[0]


def test_mistakes_are_one_line_and_the_documented_status(tmp_path: Path, capfd) -> None:
    out = str(tmp_path / "p.png")
    status, line = run_plot([FIXTURE, "--out", str(tmp_path / "p.jpg")], capfd)
    assert status == 2 and "unknown image format '.jpg'; use one of .png, .svg, .pdf" in line
    status, line = run_plot([FIXTURE, "--out", out, "--panels", "lost,pie"], capfd)
    assert status == 2 and line.endswith("choose from lost,trajectories,skeleton,timing")
    status, line = run_plot([FIXTURE, "--out", out, "--joints", "Hips,Tail"], capfd)
    assert status == 2 and "--joints: 'Tail': not a joint" in line
    assert line.endswith(",".join(AXIS_STUDIO.names))
    status, line = run_plot([FIXTURE, "--out", out, "--at", "0.5,9"], capfd)
    assert status == 2 and "--at: 9 s is past the end of the capture" in line
    assert "last frame is at 1.49583 s" in line
    status, line = run_plot([FIXTURE, "--out", out, "--avatar", "2"], capfd)
    assert status == 2 and "holds avatar 0 only" in line
    status, line = run_plot([FIXTURE, "--out", out, "--at", "-1"], capfd)
    assert status == 2
    status, line = run_plot([str(tmp_path / "missing.csv"), "--out", out], capfd)
    assert status == 1 and "missing.csv" in line
    assert not Path(out).exists()  # none of these wrote anything
    Path(out).write_bytes(b"keep")
    status, line = run_plot([FIXTURE, "--out", out], capfd)
    assert status == 2 and "pass --overwrite" in line and Path(out).read_bytes() == b"keep"
    assert main(["plot", FIXTURE, "--out", out, "--overwrite", "--panels", "lost"]) == 0
    assert Path(out).read_bytes().startswith(MAGIC["png"])


def test_the_panel_names_of_the_command_are_the_librarys() -> None:
    from mocapstream.cli.plot import PANELS
    from mocapstream.plot.api import PANELS as LIBRARY

    assert PANELS == LIBRARY


#: A Python whose import of matplotlib fails, as where the plot extra is not installed.
BLOCKED = "import sys; sys.modules['matplotlib'] = None; "


def blocked(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCKED + code], capture_output=True,
                          text=True, env=ENV, timeout=120)


def test_without_matplotlib_plot_says_what_to_install_and_the_rest_works(tmp_path) -> None:
    out = tmp_path / "x.png"
    run = blocked("from mocapstream.cli import main; "
                  f"sys.exit(main(['plot', {FIXTURE!r}, '--out', {str(out)!r}]))")
    assert run.returncode == 1, run.stderr
    assert run.stderr.strip() == ("mocapstream plot: mocapstream plot needs matplotlib: "
                                  "python3 -m pip install 'mocapstream[plot]'")
    assert not out.exists()
    run = blocked("from mocapstream.cli import main; sys.exit(main(['--help']))")
    assert run.returncode == 0 and "plot" in run.stdout, run.stderr
    run = blocked("from mocapstream.cli import main; sys.exit(main(['plot', '--help']))")
    assert run.returncode == 0 and "--panels" in run.stdout, run.stderr
    run = blocked("import mocapstream.plot, mocapstream.plot.bins; "
                  "from mocapstream.plot import capture; "
                  "from mocapstream.errors import MissingExtra\n"
                  f"try:\n    capture({FIXTURE!r})\nexcept MissingExtra as e:\n    print(e)")
    assert run.returncode == 0, run.stderr
    assert "pip install 'mocapstream[plot]'" in run.stdout


def test_the_docs_picture_is_small_and_its_script_draws_it() -> None:
    image = REPO / "docs" / "images" / "plot-walk.png"
    assert image.read_bytes().startswith(MAGIC["png"]) and image.stat().st_size < 200_000
    assert "images/plot-walk.png" in (REPO / "docs" / "PLOT.md").read_text()
    run = subprocess.run([sys.executable, str(REPO / "tools" / "make_doc_images.py"), "--check"],
                         capture_output=True, text=True, env=ENV, timeout=120)
    assert run.returncode == 0, run.stderr
    size = int(run.stdout.split(": ")[1].split()[0])
    assert 0 < size < 200_000


@pytest.mark.parametrize("dpi", ["100000", "0.001"])
def test_a_resolution_out_of_range_is_a_usage_error_not_a_traceback(tmp_path, dpi) -> None:
    out = tmp_path / "x.png"
    r = subprocess.run([sys.executable, "-m", "mocapstream", "plot", str(FIXTURE), "--out",
                        str(out), "--dpi", dpi], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [
        f"mocapstream plot: --dpi: dpi {float(dpi):g} is outside 10-1200"]
    assert not out.exists() and list(tmp_path.iterdir()) == []
