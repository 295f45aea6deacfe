"""Captures on disk, PSF tables, and `focalsweep reconstruct` over files and folders."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal as ss
from skimage import data
from typer.testing import CliRunner

from focalsweep.cli import app
from focalsweep.errors import ConfigError
from focalsweep.io import find_captures, read_capture, write_image
from focalsweep.psf.table import PSFTable
from focalsweep.psf.tablefile import write_table
from focalsweep.workloads import disk

runner = CliRunner()


@pytest.fixture
def scene(tmp_path):
    img = data.astronaut()[::4, ::4].astype(np.float64) / 255
    psf = disk(2)
    b = np.stack([ss.fftconvolve(img[..., c], psf, mode="same") for c in range(3)], -1)
    cap = tmp_path / "caps"
    write_image(cap / "one.tif", b, {"sensor": "synthetic"}, preview=False)
    write_image(cap / "two.tif", b[:, ::-1], {"sensor": "synthetic"}, preview=False)
    table = tmp_path / "psf.h5"
    write_table(table, PSFTable(np.stack([np.stack([psf, psf])] * 3), np.array([1.5, np.inf]), "rgb", {"design": "test"}))
    return cap, table, b


def test_find_captures(tmp_path, scene):
    cap, _, _ = scene
    assert [p.name for p in find_captures([cap])] == ["one.tif", "two.tif"]
    with pytest.raises(ConfigError, match="does not exist"):
        find_captures([tmp_path / "missing"])


def test_cli_reconstruct_folder(tmp_path, scene):
    cap, table, b = scene
    out = tmp_path / "out"
    res = runner.invoke(app, ["reconstruct", str(cap), "--psf", str(table), "--out", str(out),
                              "--iterations-tv", "10", "--iterations-cross", "10"])
    assert res.exit_code == 0, res.output
    assert "device" in res.output and "FFT" in res.output
    for stem in ("one", "two"):
        img, meta = read_capture(out / f"{stem}-recon.tif")
        assert img.shape == b.shape and np.isfinite(img).all()
        assert meta["fft_backend"] and meta["iterations"] == 20 and meta["reference"] == "all"
        assert meta["source_metadata"] == {"sensor": "synthetic"}


def test_cli_reconstruct_bad_file_writes_nothing_and_fails(tmp_path, scene):
    cap, table, b = scene
    bad = b.copy()
    bad[2, 3, 0] = np.nan
    np.save(cap / "bad.npy", bad)
    out = tmp_path / "out"
    out.mkdir()
    write_image(out / "bad-recon.tif", np.zeros((4, 4), np.float32), {"kind": "reconstruction"}, preview=False)
    (out / "bad-recon.json").unlink()  # an earlier result, its sidecar gone: the TIFF says it is a reconstruction
    old = (out / "bad-recon.tif").read_bytes()
    res = runner.invoke(app, ["reconstruct", str(cap / "bad.npy"), str(cap / "one.tif"), "--psf", str(table),
                              "--out", str(out), "--no-cross", "--iterations-tv", "5"])
    assert res.exit_code == 3  # some captures of the batch failed
    assert "non-finite" in res.output and "(2, 3, 0)" in res.output
    assert (out / "bad-recon.tif").read_bytes() == old  # not truncated, not replaced
    assert not (out / "bad-recon.json").exists()
    assert (out / "one-recon.tif").is_file()  # the good file was still processed


def test_cli_reconstruct_tiled(tmp_path, scene):
    cap, table, _ = scene
    res = runner.invoke(app, ["reconstruct", str(cap / "one.tif"), "--psf", str(table), "--out", str(tmp_path / "t"),
                              "--tile", "64", "--iterations-tv", "5", "--iterations-cross", "5"])
    assert res.exit_code == 0, res.output
    _, meta = read_capture(tmp_path / "t" / "one-recon.tif")
    assert meta["tiled"] == 64


def test_cli_reconstruct_memory_budget_decides_tiling(tmp_path, scene):
    """--memory is the memory one solve may use: a 128 x 128 RGB capture (about 4 MB of engine
    buffers untiled) is tiled under 1M and solved whole under 1G; a size it cannot read is refused
    before any work."""
    from focalsweep.solve.tiles import HOST_BYTES_PER_PX, bytes_per_pixel, device_budget

    cap, table, _ = scene
    for mem, tiled in (("1M", True), ("1G", False)):
        out = tmp_path / mem
        res = runner.invoke(app, ["reconstruct", str(cap / "one.tif"), "--psf", str(table), "--out", str(out),
                                  "--memory", mem, "--iterations-tv", "3", "--iterations-cross", "3"])
        assert res.exit_code == 0, res.output
        _, meta = read_capture(out / "one-recon.tif")
        assert ("tiled" in meta and meta["tiled"] < 128) == tiled, (mem, meta.get("tiled"))
    res = runner.invoke(app, ["reconstruct", str(cap / "one.tif"), "--psf", str(table), "--out", str(tmp_path / "x"),
                              "--memory", "two gigabytes"])
    assert isinstance(res.exception, ConfigError) and "--memory" in str(res.exception) and not (tmp_path / "x").exists()
    from focalsweep.runtime.device import select_device

    dev = select_device()
    per = bytes_per_pixel(3, 2, 4)
    engine, _ = device_budget(dev, 2**30)
    assert engine == (int(2**30 * per / (per + HOST_BYTES_PER_PX)) if dev.info.is_cpu else 2**30)
