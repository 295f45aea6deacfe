"""Image files and sidecars (io.py) and the Bayer mosaic (optics/sensor.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from focalsweep.errors import ConfigError
from focalsweep.io import read_capture, write_image
from focalsweep.optics.sensor import cfa_masks, demosaic_bilinear, mosaic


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
    side = json.loads((tmp_path / "o.json").read_text())
    assert side.pop("image_sha256") and side.pop("image_file") == "o.tif" and side == {"v": 1}  # names its image


def test_captures_and_reconstructions_carry_their_pixel_pitch(tmp_path):
    """Reconstructions carried no pixel pitch (X/YResolution 1/1): every TIFF whose sidecar knows
    the pitch (its own, a PSF's, or its sensor's) records it in pixels per cm, as Fiji and napari
    read it."""
    import tifffile

    import focalsweep as fs
    from focalsweep.io import pixel_pitch_of

    assert pixel_pitch_of({"sensor": "gs3"}) == 6.45 and pixel_pitch_of({"sensor": {"name": "synthetic"}}) == 5.0
    assert pixel_pitch_of({"pitch_um": 3.2}) == 3.2 and pixel_pitch_of({}) is None
    for k, (meta, want) in enumerate((({"sensor": "gs3"}, 6.45), ({"kind": "reconstruction", "pixel_pitch_um": 5.0}, 5.0))):
        f = fs.write_capture(tmp_path / f"c{k}.tif", np.full((4, 4, 3), 0.5), meta)[0]
        with tifffile.TiffFile(f) as tf:
            num, den = tf.pages[0].tags["XResolution"].value
            assert tf.pages[0].tags["ResolutionUnit"].value == 3 and abs(1e4 / (num / den) - want) < 1e-3
