"""Captures on disk, PSF tables, and `focalsweep reconstruct` over files and folders."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.signal as ss
from skimage import data
from typer.testing import CliRunner

from focalsweep.cli import app
from focalsweep.errors import ConfigError
from focalsweep.io import find_captures, read_capture, write_image
from focalsweep.optics.sensor import cfa_masks, demosaic_bilinear, mosaic
from focalsweep.psf.table import PSFTable, load_psf, read_table, write_table

runner = CliRunner()


def disk(r):
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    p = (x**2 + y**2 <= r * r).astype(float)
    return p / p.sum()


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


def test_psf_table_roundtrip_and_nearest_depth(tmp_path):
    p = np.random.default_rng(0).random((3, 3, 5, 5))
    write_table(tmp_path / "t.h5", PSFTable(p, np.array([1.5, 3.0, np.inf]), "rgb", {"k": 1, "d": {"a": 2}}))
    t = read_table(tmp_path / "t.h5")
    np.testing.assert_allclose(t.psf, p.astype(np.float32), rtol=1e-6)
    assert t.channels == "rgb" and t.attrs["k"] == 1 and json.loads(t.attrs["d"]) == {"a": 2}
    e = t.entry(2.5)  # nearest in dioptres: 1/2.5 = 0.4 is nearer 1/3 than 1/1.5
    np.testing.assert_allclose(e, p[:, 1] / p[:, 1].sum(axis=(-2, -1), keepdims=True), rtol=1e-6)
    np.testing.assert_allclose(t.entry(100.0), t.entry(np.inf))
    np.testing.assert_allclose(load_psf(tmp_path / "t.h5").sum(axis=(-2, -1)), 1.0)


def test_bad_psf_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_psf(tmp_path / "nope.h5")
    (tmp_path / "x.h5").write_text("not hdf5")
    with pytest.raises(ConfigError, match="HDF5"):
        load_psf(tmp_path / "x.h5")
    with pytest.raises(ConfigError, match="use an HDF5"):
        (tmp_path / "p.txt").write_text("1")
        load_psf(tmp_path / "p.txt")


def test_capture_roundtrip_and_raw_mosaic(tmp_path):
    rgb = np.random.default_rng(1).random((8, 10, 3))
    write_image(tmp_path / "c.tif", rgb, {"a": 1})
    img, meta = read_capture(tmp_path / "c.tif")
    np.testing.assert_allclose(img, rgb.astype(np.float32))
    assert meta == {"a": 1} and (tmp_path / "c.png").is_file()
    # a 16-bit raw mosaic with black level is normalized and demosaiced
    raw = (np.full((8, 10), 0.5) * (4095 - 64) + 64).astype(np.uint16)
    import tifffile

    tifffile.imwrite(tmp_path / "r.tif", raw)
    (tmp_path / "r.json").write_text(json.dumps({"cfa": "RGGB", "black_level": 64, "white_level": 4095}))
    img, meta = read_capture(tmp_path / "r.tif")
    assert img.shape == (8, 10, 3) and meta["demosaiced"] == "bilinear"
    np.testing.assert_allclose(img, 0.5, atol=2e-4)


def test_mosaic_sites():
    m = cfa_masks((4, 4), "RGGB")
    assert m[0, 0, 0] == 1 and m[1, 0, 1] == 1 and m[1, 1, 0] == 1 and m[2, 1, 1] == 1
    np.testing.assert_array_equal(m.sum(axis=0), 1)
    rgb = np.random.default_rng(2).random((6, 6, 3))
    raw = mosaic(rgb, "BGGR")
    assert raw[0, 0] == rgb[0, 0, 2] and raw[1, 1] == rgb[1, 1, 0]
    flat = demosaic_bilinear(np.full((6, 6), 0.3), "GRBG")
    np.testing.assert_allclose(flat, 0.3)
    with pytest.raises(ConfigError, match="CFA"):
        cfa_masks((2, 2), "RGBW")


def test_write_refuses_nonfinite_and_keeps_old_file(tmp_path):
    write_image(tmp_path / "o.tif", np.zeros((4, 4)), {"v": 1}, preview=False)
    before = (tmp_path / "o.tif").read_bytes()
    bad = np.zeros((4, 4))
    bad[1, 1] = np.nan
    with pytest.raises(ConfigError, match="non-finite"):
        write_image(tmp_path / "o.tif", bad, {"v": 2}, preview=False)
    assert (tmp_path / "o.tif").read_bytes() == before
    assert json.loads((tmp_path / "o.json").read_text()) == {"v": 1}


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
    (out / "bad-recon.tif").write_bytes(b"old result")
    res = runner.invoke(app, ["reconstruct", str(cap / "bad.npy"), str(cap / "one.tif"), "--psf", str(table),
                              "--out", str(out), "--no-cross", "--iterations-tv", "5"])
    assert res.exit_code == 3  # some captures of the batch failed
    assert "non-finite" in res.output and "(2, 3, 0)" in res.output
    assert (out / "bad-recon.tif").read_bytes() == b"old result"  # not truncated, not replaced
    assert not (out / "bad-recon.json").exists()
    assert (out / "one-recon.tif").is_file()  # the good file was still processed


def test_cli_reconstruct_tiled(tmp_path, scene):
    cap, table, _ = scene
    res = runner.invoke(app, ["reconstruct", str(cap / "one.tif"), "--psf", str(table), "--out", str(tmp_path / "t"),
                              "--tile", "64", "--iterations-tv", "5", "--iterations-cross", "5"])
    assert res.exit_code == 0, res.output
    _, meta = read_capture(tmp_path / "t" / "one-recon.tif")
    assert meta["tiled"] == 64
