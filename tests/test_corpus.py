"""A corpus of bad files (made here, not stored), each run through every command that reads that
kind of file. Every case must end in a clear error (exit 2, or 3 for a batch item) or a correct
result (exit 0) — never a traceback, never a file of ours replaced or truncated."""

from __future__ import annotations

import os

import numpy as np
import pytest
import tifffile

from focalsweep.io import write_image
from focalsweep.psf.table import PSFTable
from focalsweep.psf.tablefile import write_table

ERR, OK = "error", "ok"


def _tif(a):
    def make(p):
        tifffile.imwrite(p, a)
    return make


def _bytes(b):
    def make(p):
        p.write_bytes(b)
    return make


def _npy(a, **kw):
    def make(p):
        np.save(p, a, **kw)
    return make


def _good_tif_bytes():
    import io

    buf = io.BytesIO()
    tifffile.imwrite(buf, np.random.default_rng(0).random((12, 14)).astype(np.float32))
    return buf.getvalue()


def _png16_rgb_truncated(p):
    import png

    a = (np.arange(8 * 6 * 3).reshape(8, 18) * 300).astype(np.uint16)
    png.from_array(a, "RGB;16").save(str(p))
    p.write_bytes(p.read_bytes()[:-20])


GOOD_TIF = _good_tif_bytes()
IMAGES = {  # name: (suffix, maker, expected as a capture)
    "tif-truncated": (".tif", _bytes(GOOD_TIF[: len(GOOD_TIF) // 2]), ERR),
    "tif-header-only": (".tif", _bytes(GOOD_TIF[:16]), ERR),
    "tif-garbage": (".tif", _bytes(b"II*\x00" + bytes(range(256)) * 4), ERR),
    "tif-empty": (".tif", _bytes(b""), ERR),
    "tif-text": (".tif", _bytes(b"this is not an image\n"), ERR),
    "tif-4d": (".tif", _tif(np.zeros((2, 3, 8, 8), np.float32)), ERR),
    "tif-complex": (".tif", _tif(np.ones((8, 8), np.complex64)), ERR),
    "tif-5-channels": (".tif", _tif(np.zeros((8, 8, 5), np.float32)), ERR),
    "tif-planar-rgb": (".tif", _tif(np.full((3, 10, 12), 0.5, np.float32)), OK),
    "tif-rgba": (".tif", _tif(np.full((10, 12, 4), 0.5, np.float32)), OK),
    "tif-nan": (".tif", _tif(np.full((10, 12), np.nan, np.float32)), ERR),
    "png-truncated": (".png", _bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00\x00\x00\x10"), ERR),
    "png-bad-signature": (".png", _bytes(b"GIF89a" + b"\x00" * 40), ERR),
    "png16-truncated": (".png", _png16_rgb_truncated, ERR),
    "npy-truncated": (".npy", lambda p: (np.save(p, np.ones((20, 20))), p.write_bytes(p.read_bytes()[:100])), ERR),
    "npy-object": (".npy", _npy(np.array([{"a": 1}, None], dtype=object), allow_pickle=True), ERR),
    "npy-complex": (".npy", _npy(np.ones((8, 8), complex)), ERR),
    "npy-scalar": (".npy", _npy(np.array(3.0)), ERR),
    "npy-1d": (".npy", _npy(np.ones(10)), ERR),
    "npy-empty": (".npy", _npy(np.zeros((0, 5))), ERR),
    "npy-strings": (".npy", _npy(np.array([["a", "b"], ["c", "d"]])), ERR),
    "npy-bool": (".npy", _npy(np.ones((10, 12, 3), bool)), OK),
    "npy-mono-for-rgb-table": (".npy", _npy(np.full((10, 12), 0.5)), ERR),
    "npy-inf": (".npy", _npy(np.full((10, 12), np.inf)), ERR),
}

TABLES = {
    "h5-truncated": lambda p, good: p.write_bytes(good.read_bytes()[:600]),
    "h5-text": lambda p, good: p.write_text("not hdf5"),
    "h5-empty": lambda p, good: p.write_bytes(b""),
    "h5-no-psf": lambda p, good: _h5(p, {"other": np.ones(3)}),
    "h5-psf-2d": lambda p, good: _h5(p, {"psf": np.ones((5, 5))}),
    "h5-psf-strings": lambda p, good: _h5(p, {"psf": np.array([b"a", b"b"])}),
    "h5-psf-nan": lambda p, good: _h5(p, {"psf": np.full((3, 1, 5, 5), np.nan), "depth_m": np.array([2.0])}),
    "h5-depth-mismatch": lambda p, good: _h5(p, {"psf": np.ones((3, 2, 5, 5)), "depth_m": np.array([2.0])}),
    "h5-depth-negative": lambda p, good: _h5(p, {"psf": np.ones((3, 1, 5, 5)), "depth_m": np.array([-2.0])}),
    "h5-channels-bad": lambda p, good: _h5(p, {"psf": np.ones((3, 1, 5, 5)), "depth_m": np.array([2.0])}, channels="xyz"),
    "h5-psf-group": lambda p, good: _h5_group(p),
}

SIDECARS = {
    "json-invalid": "{not json", "json-list": "[1, 2]", "json-null": "null", "json-string": '"abc"', "json-number": "3",
    "json-black-text": '{"black_level": "x"}', "json-black-white": '{"black_level": 100, "white_level": 100}',
    "json-nan": '{"white_level": NaN}', "json-binary": b"\xff\xfe\x00garbage",
}

TOMLS = {
    "toml-invalid": "name = \n", "toml-binary": b"\x00\xff\x13", "toml-empty": "",
    "toml-foci-table": 'name = "x"\n[foci]\nfocal_length_mm = 50.0\ndesign_wavelength_nm = 550.0\n',
    "toml-name-list": 'name = ["x"]\n[[foci]]\nfocal_length_mm = 50.0\ndesign_wavelength_nm = 550.0\n',
    "toml-wrong-types": 'name = "x"\nlevels = "many"\n[[foci]]\nfocal_length_mm = "fifty"\ndesign_wavelength_nm = 550.0\n',
    "toml-scene-keys": 'image = 5\nrows = "ten"\ndepth_m = -1\n',
}


def _h5(path, datasets, channels="rgb"):
    import h5py

    with h5py.File(path, "w") as f:
        for k, v in datasets.items():
            f[k] = v
        f.attrs["channels"] = channels


def _h5_group(path):
    import h5py

    with h5py.File(path, "w") as f:
        f.create_group("psf")


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    d = tmp_path_factory.mktemp("corpus-base")
    rng = np.random.default_rng(3)
    write_image(d / "good" / "good.tif", rng.random((12, 14, 3)) * 0.8, {"sensor": "gs3"}, preview=False)
    y, x = np.mgrid[:5, :5] - 2
    g = np.exp(-(x**2 + y**2) / 2.0)
    write_table(d / "good.h5", PSFTable(np.stack([g[None] / g.sum()] * 3), np.array([2.0]), "rgb", {"pitch_um": 6.45}))
    (d / "scene.toml").write_text('image = "skimage:camera"\nrows = 16\nchannels = "mono"\nlens = "ideal"\n'
                                  'accuracy = "fast"\nwindow_px = 8\ndepth_m = 2.0\n')
    return d


R = ["reconstruct", "--iterations-tv", "1", "--iterations-cross", "1"]


TALLY = bool(os.environ.get("FOCALSWEEP_CLI_LOG"))  # tally mode: run every case, log it, assert nothing


def _check(res, expected, batch=False):
    if TALLY:
        return
    assert not res.traceback, res
    if expected == OK:
        assert res.code == 0, res
    elif batch and "every capture has" in res.flat:  # channels no capture has: refused before any solve
        assert res.code == 2 and "nothing was written" in res.flat, res
    else:
        assert res.code == (3 if batch else 2), res


@pytest.mark.parametrize("name", sorted(IMAGES))
def test_bad_images_through_every_reader(tmp_path, base, cli, name):
    suffix, make, expected = IMAGES[name]
    f = tmp_path / "in" / f"{name}{suffix}"
    f.parent.mkdir()
    make(f)
    good_before = (base / "good" / "good.tif").read_bytes()
    # as a capture to reconstruct (a batch item)
    _check(cli(R + [f, "--psf", base / "good.h5", "--out", tmp_path / "o"], expect=expected), expected, batch=True)
    # as a PSF array
    if suffix in (".npy", ".tif"):
        res = cli(R + [base / "good" / "good.tif", "--psf", f, "--out", tmp_path / "o2"])
        assert TALLY or (not res.traceback and res.code in (0, 2, 3)), res
    # as a point-source frame folder for capture psf
    res = cli(["capture", "psf", "--from", f.parent, "--depth-m", "2", "--window", "8", "--out", tmp_path / "m.h5"], expect=ERR)
    assert TALLY or (not res.traceback and res.code == 2), res
    # as a scene image
    sc = tmp_path / "s.toml"
    sc.write_text(f'image = "{f}"\nrows = 8\nchannels = "mono"\nlens = "ideal"\naccuracy = "fast"\nwindow_px = 8\ndepth_m = 2.0\n')
    res = cli(["simulate", sc, "--out", tmp_path / "sim"])
    assert TALLY or (not res.traceback and res.code in (0, 2)), res
    assert (base / "good" / "good.tif").read_bytes() == good_before


@pytest.mark.parametrize("name", sorted(TABLES))
def test_bad_tables_through_every_reader(tmp_path, base, cli, name):
    f = tmp_path / f"{name}.h5"
    TABLES[name](f, base / "good.h5")
    _check(cli(R + [base / "good" / "good.tif", "--psf", f, "--out", tmp_path / "o"], expect=ERR), ERR)
    _check(cli(["simulate", base / "scene.toml", "--psf", f, "--out", tmp_path / "sim"], expect=ERR), ERR)
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


@pytest.mark.parametrize("name", sorted(SIDECARS))
def test_bad_sidecars_through_every_reader(tmp_path, base, cli, name):
    text = SIDECARS[name]
    cap = tmp_path / "c" / "x.tif"
    write_image(cap, np.full((12, 14), 0.4), {}, preview=False)
    raw = tmp_path / "f" / "frame.tif"
    raw.parent.mkdir()
    tifffile.imwrite(raw, np.full((40, 40), 100, np.uint16))
    for side in (cap.with_suffix(".json"), raw.with_suffix(".json")):
        side.write_bytes(text if isinstance(text, bytes) else text.encode())
    _check(cli(R + [cap, "--psf", base / "good.h5", "--out", tmp_path / "o", "--no-cross"], expect=ERR), ERR, batch=True)
    _check(cli(["capture", "psf", "--from", raw.parent, "--depth-m", "2", "--window", "8", "--out", tmp_path / "m.h5"], expect=ERR), ERR)
    _check(cli(["bench", "--compare", cap.with_suffix(".json"), "--out", tmp_path / "b"], expect=ERR), ERR)


@pytest.mark.parametrize("name", sorted(TOMLS))
def test_bad_toml_through_every_reader(tmp_path, cli, name):
    text = TOMLS[name]
    f = tmp_path / f"{name}.toml"
    f.write_bytes(text if isinstance(text, bytes) else text.encode())
    _check(cli(["design", f, "--grid", "16", "--out", tmp_path / "d"], expect=ERR), ERR)
    _check(cli(["psf", f, "--accuracy", "fast", "--depths-m", "2", "--window", "8", "--out", tmp_path / "t.h5"], expect=ERR), ERR)
    _check(cli(["simulate", f, "--out", tmp_path / "s"], expect=ERR), ERR)
    assert not (tmp_path / "t.h5").exists()


def test_a_folder_named_like_a_file(tmp_path, cli):
    (tmp_path / "x.toml").mkdir()
    _check(cli(["design", tmp_path / "x.toml", "--out", tmp_path / "d"], expect=ERR), ERR)
    _check(cli(["simulate", tmp_path / "x.toml", "--out", tmp_path / "s"], expect=ERR), ERR)
    (tmp_path / "t.h5").mkdir()
    _check(cli(R + [tmp_path, "--psf", tmp_path / "t.h5", "--out", tmp_path / "o"], expect=ERR), ERR)
