"""The command line: plan, design, devices, demo."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import tifffile
from typer.testing import CliRunner

from focalsweep.cli import app

runner = CliRunner()


def _ok(args):
    res = runner.invoke(app, args)
    assert res.exit_code == 0, (res.output, res.exception)
    return res.output


def test_plan_json_reproduces_paper(tmp_path):
    out = _ok(["plan", "--focal-length-mm", "50", "--near-m", "1.5", "--far-m", "9", "--sweep-length-mm", "0.5", "--json", "--plot",
               str(tmp_path / "fig1.png")])
    d = json.loads(out)
    assert d["min_foci"] == 3 and abs(d["min_delta_f_mm"] - 0.96) < 0.005
    assert d["focal_lengths_mm"] == pytest.approx([49.5, 50.0, 50.5])
    assert d["sensor_range_mm"] == pytest.approx([50.75, 51.25], abs=0.005)
    assert (tmp_path / "fig1.png").stat().st_size > 10_000


def test_plan_table():
    out = _ok(["plan"])
    assert "50.75–51.25 mm" in out and "49.5 / 50 / 50.5 mm" in out


def test_bad_input_exits_with_message():
    proc = subprocess.run(
        [sys.executable, "-m", "focalsweep", "plan", "--near-m", "0.04"],
        capture_output=True, text=True, stdin=subprocess.DEVNULL,
    )
    assert proc.returncode == 2
    assert "inside the focal length" in proc.stderr and "Traceback" not in proc.stderr


def test_design_writes_files(tmp_path):
    out = _ok(["design", "tri-focal", "--out", str(tmp_path), "--grid", "128"])
    assert "tri-focal" in out
    for suffix in (".toml", "-height.npy", "-height.tif", "-preview.png", "-fabrication.json"):
        assert (tmp_path / f"tri-focal{suffix}").is_file(), suffix
    h = np.load(tmp_path / "tri-focal-height.npy")
    assert h.shape == (128, 128) and 2.0 < h.max() < 2.39
    with tifffile.TiffFile(tmp_path / "tri-focal-height.tif") as tf:
        counts = tf.asarray()
        meta = json.loads(tf.pages[0].description)
    assert counts.dtype == np.uint16
    np.testing.assert_allclose(counts * meta["um_per_count"], h, atol=meta["um_per_count"])
    # the written TOML is a design again
    _ok(["design", str(tmp_path / "tri-focal.toml"), "--out", str(tmp_path / "again"), "--grid", "64"])


def test_devices_json_shows_pocl_and_fft():
    res = runner.invoke(app, ["devices", "--json", "--fft-shape", "64x64"])
    assert res.exit_code == 0, (res.output, res.exception)
    out = json.loads(res.stdout)  # a first-use measurement of the default says so on stderr
    rows = out["devices"]
    assert sum(r["default"] for r in rows) == 1 and out["default"]["label"] in [r["label"] for r in rows]
    assert "reason" in out["vendors"]
    pocl = [r for r in rows if "Portable Computing Language" in r["platform_name"]]
    assert pocl
    f = pocl[0]["fft"]
    assert pocl[0]["psf_transform_rates"]["gemm"] > 0 and pocl[0]["psf_transform_rates"]["fft"] > 0
    assert f["backend"] in f["times_ms"] and f["shape"] == [64, 64]


@pytest.mark.slow
def test_demo_end_to_end_small(tmp_path):
    """The main job on small captures and the fast preset: every figure and the table."""
    out = _ok(["demo", "--out", str(tmp_path), "--grid", "96", "--rows", "64", "--accuracy", "fast"])
    assert "FFT" in out and "device" in out and "TV + cross" in out
    for f in ("fig1-sweep-plan.png", "sweep-plan.json", "designs/tri-focal-preview.png", "designs/novem-focal-preview.png",
              "fig5-tri-focal.png", "fig5-novem-focal.png", "fig-psfs.png", "results.md", "results.json"):
        assert (tmp_path / f).is_file(), f
    res = json.loads((tmp_path / "results.json").read_text())
    assert len(res) == 6
    for r in res:  # reconstruction helps on every simulated capture
        assert r["psnr_tv"] > r["psnr_degraded"] and np.isfinite(r["psnr_cross"])
