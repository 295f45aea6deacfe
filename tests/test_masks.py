"""Lithography masks of a design (optics/masks.py, `focalsweep export`): the exported binary masks,
rasterized and summed with their etch depths, reproduce the design's height map; the GDS reads back;
features below the minimum are refused, naming the zone."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from focalsweep.errors import FabricationError
from focalsweep.optics.designs import novem_focal, tri_focal

gdstk = pytest.importorskip("gdstk")

from focalsweep.optics.masks import design_masks, etch_levels, write_gds  # noqa: E402


def _grid(d, n=260):
    R = d.aperture_radius_mm * 1e3
    x = np.linspace(-R, R, n)
    return np.meshgrid(x, x)


@pytest.mark.parametrize("make", [tri_focal, novem_focal], ids=["tri-focal", "novem-focal"])
def test_masks_summed_reproduce_the_height_map(make):
    d = make(aperture_diameter_mm=1.0)
    masks, info = design_masks(d)
    L = d.levels
    assert len(masks) == math.ceil(math.log2(L)) * len({round(d.max_height_um(f), 9) for f in d.foci})
    for m in masks:  # mask j etches 2^j level heights of its regions
        assert m.etch_depth_um == pytest.approx(2**m.bit * m.level_height_um)
    X, Y = _grid(d)
    region, level, inside = d.level_of(X * 1e-3, Y * 1e-3)
    etch = etch_levels(masks, X, Y)
    # the height the masks make, per point in its own region's level height, against the design's
    dh = np.array([d.max_height_um(d.foci[a]) / L for a in d.fusion.focus_of_region()])[region]
    h_masks = (L - 1 - etch) * dh
    h_design = d.height_um(X * 1e-3, Y * 1e-3)
    within = np.abs(h_masks - h_design)[inside] <= dh[inside] * (1 + 1e-9)
    assert within.mean() >= 0.999, within.mean()  # within one level on >= 99.9 % of the aperture
    assert (etch[inside] == L - 1 - level[inside]).mean() > 0.99
    assert info["sliver_area_mm2"] < 1e-3 * math.pi * d.aperture_radius_mm**2


def test_the_gds_reads_back_the_same_layout(tmp_path):
    d = novem_focal(aperture_diameter_mm=0.8)
    rep = write_gds(d, tmp_path / "lens.gds")
    lib = gdstk.read_gds(str(tmp_path / "lens.gds"))
    assert lib.unit == pytest.approx(1e-6) and lib.precision == pytest.approx(1e-9)
    cells = {c.name: c for c in lib.cells}
    names = [m["cell"] for m in rep["masks"]]
    assert set(names) | {f"{d.name}_all"} == set(cells) and len(names) == 12  # 3 level heights x 4 masks
    assert len(cells[f"{d.name}_all"].references) == 12
    # rasterize the polygons as read back (gdstk splits long boundaries on writing): the same etch
    X, Y = _grid(d, 120)
    masks, _ = design_masks(d)
    pts = [(float(a), float(b)) for a, b in zip(X.ravel(), Y.ravel())]
    R = d.aperture_radius_mm * 1e3
    for m, mrep in zip(masks, rep["masks"]):
        polys = [p for p in cells[m.name].polygons if np.abs(p.points).max() <= R + 1]  # less the alignment crosses
        assert {p.layer for p in cells[m.name].polygons} == {mrep["layer"]}
        back = np.asarray(gdstk.inside(pts, polys)) if polys else np.zeros(len(pts), bool)
        here = np.asarray(gdstk.inside(pts, m.polygons)) if m.polygons else np.zeros(len(pts), bool)
        assert (back == here).mean() > 0.9999
        marks = [p for p in cells[m.name].polygons if np.abs(p.points).max() > R + 1]
        assert len(marks) == 8  # four crosses of two bars, the same on every mask
    for m in masks:  # simple polygons: at most half a turn each, no hole, no self-intersection
        for p in m.polygons[:50]:
            merged = gdstk.boolean(p, p, "or")
            assert len(merged) == 1 and merged[0].area() == pytest.approx(p.area(), rel=1e-4)  # boolean snaps to 1 nm
    meta = json.loads(json.dumps(rep))
    assert meta["file_bytes"] == (tmp_path / "lens.gds").stat().st_size and meta["material"] == "fused_silica"


def test_klayout_reads_the_gds_where_installed(tmp_path):
    klayout = pytest.importorskip("klayout.db")
    write_gds(novem_focal(aperture_diameter_mm=0.8), tmp_path / "lens.gds")
    ly = klayout.Layout()
    ly.read(str(tmp_path / "lens.gds"))
    assert ly.cells() == 13 and ly.layers() == 12 and ly.dbu == pytest.approx(1e-3)  # 1 nm in um


def test_features_below_the_minimum_are_refused_naming_the_zone(tmp_path, cli):
    d = tri_focal(aperture_diameter_mm=1.0, min_feature_um=12.0)  # finest level ~7 um at the rim
    with pytest.raises(FabricationError, match=r"region \d \(focus \d\), zone at r = 0\.\d+ mm, [\d.]+ um wide"):
        design_masks(d)
    masks, info = design_masks(d, allow_small=True)
    assert info["below_min_feature"] and all("um wide" in w for w in info["below_min_feature"])
    toml = tmp_path / "small.toml"
    from focalsweep.optics.designs import design_to_toml

    toml.write_text(design_to_toml(d))
    out = tmp_path / "masks" / "small.gds"
    res = cli(["export", toml, "--out", out])
    assert res.clear_error and "below its min_feature_um" in res.flat and not out.exists()
    res = cli(["export", toml, "--out", out, "--allow-small", "--json"])
    assert res.code == 0 and out.is_file()
    rep = json.loads((tmp_path / "masks" / "small.json").read_text())
    assert rep["below_min_feature"] and len(rep["masks"]) == 4
    assert cli(["export", toml, "--out", out, "--format", "oasis"]).code == 2  # the parser knows the formats


def test_an_export_or_a_table_never_replaces_its_input_or_its_own_mask(tmp_path, cli):
    """`export tri-focal --out lens.json` once wrote the report over the mask, and `export mine.toml
    --out mine.toml` / `psf mine.toml --out mine.toml` replaced the design given: each is refused
    before any work, the files left as they were."""
    from focalsweep.optics.designs import design_to_toml

    toml = tmp_path / "mine.toml"
    toml.write_text(design_to_toml(tri_focal(aperture_diameter_mm=0.8)))
    before = toml.read_bytes()
    for name in ("lens.json", "lens.txt", "lens"):  # lens.txt once received GDSII bytes
        res = cli(["export", "tri-focal", "--out", tmp_path / name])
        assert res.clear_error and "name it .gds" in res.flat and not any(tmp_path.glob("lens*")), name
    for args in (["export", toml, "--out", toml],
                 ["psf", toml, "--out", toml, "--depths-m", "2", "--accuracy", "fast", "--window", "8"]):
        res = cli(args)
        assert res.clear_error and "would replace the input" in res.flat, (args, res.flat)
        assert toml.read_bytes() == before


def test_a_tolerance_the_file_cannot_hold_or_memory_cannot_build_is_refused_before_work(tmp_path, cli, monkeypatch):
    """`export tri-focal --tolerance-um 1e-9` once grew to 15.8 GB in 50 s: a tolerance below the
    file's 1 nm precision is refused at once, and a vertex count over the budget (estimated per
    arc, before gdstk builds it) is refused naming the setting; nothing is written."""
    import time

    from focalsweep.optics import masks

    out = tmp_path / "t.gds"
    t0 = time.perf_counter()
    res = cli(["export", "tri-focal", "--tolerance-um", "1e-9", "--out", out])
    assert res.clear_error and "precision is 1 nm" in res.flat and not out.exists()
    assert time.perf_counter() - t0 < 30
    monkeypatch.setattr(masks, "MAX_VERTICES", 100_000)
    with pytest.raises(masks.ConfigError, match="raise --tolerance-um"):
        masks.write_gds(tri_focal(), out, tolerance_um=0.001)
    assert not out.exists() and not list(tmp_path.iterdir())
    assert masks.arc_vertices(4000.0, 2 * math.pi, 0.05) == pytest.approx(2 * math.pi / (2 * math.acos(1 - 0.05 / 4000)) + 1)


def test_two_exports_to_one_file_never_share_a_temporary(tmp_path):
    """Two exports to one --out once shared `.NAME.write.tmp`: both exited 0 and gdstk could not
    read the result. Each writer has its own temporary; the file reads back whole."""
    import threading

    import gdstk

    out = tmp_path / "lens.gds"
    d = tri_focal(aperture_diameter_mm=2.0)
    errors = []

    def run():
        try:
            write_gds(d, out)
        except Exception as exc:  # noqa: BLE001 - collected for the assertion
            errors.append(exc)

    threads = [threading.Thread(target=run) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    lib = gdstk.read_gds(str(out))
    assert any(c.name.endswith("_all") for c in lib.cells)
    assert [p.name for p in tmp_path.iterdir()] == ["lens.gds"]
