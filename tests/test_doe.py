"""Diffractive lens designs against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from focalsweep.errors import ConfigError, FabricationError
from focalsweep.optics.designs import (
    design_from_dict,
    design_to_toml,
    load_design,
    novem_focal,
    resolve_design,
    single_fresnel,
    tri_focal,
)
from focalsweep.optics.doe import LensDesign
from focalsweep.optics.materials import refractive_index


def test_max_height_4pi_550():
    d = tri_focal()
    h = d.max_height_um(d.foci[0])
    assert h == pytest.approx(2 * 0.550 / (refractive_index("fused_silica", 550) - 1), rel=1e-12)
    assert h == pytest.approx(2.39, abs=0.005)  # the paper's etch depth


def test_level_count_and_wrap():
    d = single_fresnel(levels=16, phase_order=2)
    r = np.linspace(0, 4.0, 400_000)
    region, level, inside = d.level_of(r, 0 * r)
    assert set(np.unique(level)) == set(range(16))
    h = d.height_um(r, 0 * r)
    heights = np.unique(np.round(h, 9))
    assert len(heights) == 16
    step = d.max_height_um(d.foci[0]) / 16
    np.testing.assert_allclose(np.diff(heights), step, rtol=1e-7)
    # the quantized phase never reaches 2*pi*p: it wraps there
    lam = 550e-3
    phase = 2 * np.pi * (refractive_index("fused_silica", 550) - 1) * h / lam
    assert phase.max() == pytest.approx(2 * np.pi * 2 * 15 / 16, rel=1e-9)
    assert phase.max() < 4 * np.pi


def test_zone_radii_unquantized_closed_form():
    d = single_fresnel(50.0, 550.0, phase_order=2)
    rm = d.zone_radii_mm(d.foci[0])
    m = np.arange(1, len(rm) + 1)
    lam = 550e-6
    np.testing.assert_allclose(rm, np.sqrt(2 * m * 2 * lam * 50.0 + (m * 2 * lam) ** 2), rtol=1e-12)
    # paraxial: r_m ~ sqrt(2 m p lambda f)
    assert rm[0] == pytest.approx(math.sqrt(2 * 2 * lam * 50.0), rel=1e-4)
    # the height map jumps back to 0 exactly there
    for r in rm[:5]:
        before = d.height_um(np.array([r - 1e-6]), np.array([0.0]))[0]
        after = d.height_um(np.array([r + 1e-6]), np.array([0.0]))[0]
        assert before < 1e-3 * d.max_height_um(d.foci[0]) or before > after  # wrap
        assert after > 0.9 * d.max_height_um(d.foci[0])


def test_equal_area_ring_radii():
    d = tri_focal()
    R = d.aperture_radius_mm
    np.testing.assert_allclose(d.fusion.edges() * R, R * np.sqrt(np.arange(1, 4) / 3), rtol=1e-12)
    eps = 1e-9
    for k in (1, 2):
        rk = R * math.sqrt(k / 3)
        assert d.region_of(np.array([rk - eps]), np.array([0.0]))[0] == k - 1
        assert d.region_of(np.array([rk + eps]), np.array([0.0]))[0] == k


def test_region_areas_are_equal():
    for d, n in ((tri_focal(), 3), (novem_focal(), 9)):
        x = np.linspace(-4, 4, 1501)
        X, Y = np.meshgrid(x, x)
        inside = X**2 + Y**2 <= 16
        counts = np.bincount(d.region_of(X, Y)[inside], minlength=n)
        assert len(counts) == n
        np.testing.assert_allclose(counts / counts.sum(), 1 / n, atol=0.004)


def test_novem_focal_is_axially_asymmetric():
    d = novem_focal()
    assert len(d.foci) == 9
    assert {f.design_wavelength_nm for f in d.foci} == {640.0, 550.0, 460.0}
    assert {f.focal_length_mm for f in d.foci} == {49.5, 50.0, 50.5}
    # same radius, different angle -> different focus
    r = 1.0
    angles = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    regions = {int(d.region_of(np.array([r * math.cos(a)]), np.array([r * math.sin(a)]))[0]) for a in angles}
    assert len(regions) == 3
    # the sector pattern twists from ring to ring
    a = np.deg2rad(10)
    s_inner = d.region_of(np.array([1.0 * math.cos(a)]), np.array([1.0 * math.sin(a)]))[0] % 3
    s_outer = d.region_of(np.array([3.8 * math.cos(a)]), np.array([3.8 * math.sin(a)]))[0] % 3
    assert s_inner != s_outer


def test_toml_roundtrip_and_hash(tmp_path):
    for d in (tri_focal(), novem_focal()):
        p = tmp_path / f"{d.name}.toml"
        p.write_text(design_to_toml(d))
        d2 = load_design(p)
        assert d2 == d and d2.content_hash == d.content_hash
    a, b = tri_focal(), tri_focal(levels=8)
    assert a.content_hash != b.content_hash
    assert a.content_hash == LensDesign(**{**a.__dict__, "name": "renamed"}).content_hash


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d: d.update(levels=1), "levels"),
        (lambda d: d.update(phase_order=0), "phase_order"),
        (lambda d: d.update(bogus=1), "unknown key"),
        (lambda d: d.update(material="glass"), "known materials"),
        (lambda d: d["fusion"].update(assignment=[0, 1]), "assignment"),
        (lambda d: d["fusion"].update(assignment=[0, 1, 7]), "assignment"),
        (lambda d: d["fusion"].update(scheme="spiral"), "unknown fusion scheme"),
        (lambda d: d["foci"][0].update(focal_length_mm=-5), "focal_length_mm"),
        (lambda d: d["foci"][0].update(design_wavelength_nm=10), "design_wavelength_nm"),
        (lambda d: d.pop("foci"), "foci"),
    ],
)
def test_bad_design_dicts(mutate, match):
    d = tri_focal().to_dict()
    mutate(d)
    with pytest.raises(ConfigError, match=match):
        design_from_dict(d)


def test_bad_toml_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("name = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_design(p)
    with pytest.raises(ConfigError, match="does not exist"):
        load_design(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="tri-focal"):
        resolve_design("quad-focal")


def test_fabrication_checks():
    d = tri_focal()
    rep = d.check_fabrication()
    # outermost zone of the 50.5 mm ring at 4 mm: p * lambda * sqrt(r^2+f^2)/r
    assert rep["finest_zone_um"] == pytest.approx(2 * 0.55 * math.hypot(4, 50.5) / 4, rel=1e-9)
    assert rep["finest_level_um"] == pytest.approx(rep["finest_zone_um"] / 16)
    with pytest.warns(UserWarning, match="levels will merge"):
        tri_focal(min_feature_um=1.0).check_fabrication()
    with pytest.raises(FabricationError, match="finest zone"):
        tri_focal(min_feature_um=8.0).check_fabrication()


def test_area_averaged_render_matches_fine_average():
    d = tri_focal(aperture_diameter_mm=0.4)  # small aperture: fine reference stays cheap
    n, k = 64, 16
    coarse, cover, pitch = d.render_height_map(n, supersample=16)
    fine, _, _ = d.render_height_map(n * k, supersample=1)
    ref = fine.reshape(n, k, n, k).mean(axis=(1, 3))
    assert np.abs(coarse - ref).max() < 0.02 * d.max_height_um(d.foci[0])
    # coverage integrates to the aperture area
    assert cover.sum() * (pitch * 1e-3) ** 2 == pytest.approx(math.pi * 0.2**2, rel=2e-3)
    # point sampling is measurably worse than area averaging at the rim and steps
    point, _, _ = d.render_height_map(n, supersample=1)
    assert np.abs(point - ref).mean() > 2 * np.abs(coarse - ref).mean()
