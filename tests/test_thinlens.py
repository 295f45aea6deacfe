"""Eq. 1 and Fig. 1 of the paper: sweep planning with the thin-lens law."""

from __future__ import annotations

import json
import math

import pytest

from focalsweep.errors import ConfigError
from focalsweep.optics.thinlens import image_distance_mm, object_distance_m, plan_sweep


def test_thin_lens_law_roundtrip():
    for u in (0.2, 1.5, 9.0, 1e4):
        v = image_distance_mm(50.0, u)
        assert 1 / (u * 1e3) + 1 / v == pytest.approx(1 / 50.0, rel=1e-12)
        assert object_distance_m(50.0, v) == pytest.approx(u, rel=1e-10)
    assert image_distance_mm(50.0, math.inf) == 50.0
    assert object_distance_m(50.0, 50.0) == math.inf


def test_paper_numbers():
    p = plan_sweep(50.0, 1.5, 9.0, 0.5)
    assert p.image_range_mm == pytest.approx(1.4, abs=0.05)  # "l ≈ 1.4 mm"
    assert p.min_foci == 3
    assert p.min_delta_f_mm == pytest.approx(0.96, abs=0.005)
    assert p.delta_f_mm == pytest.approx(1.0)
    assert p.focal_lengths_mm == pytest.approx((49.5, 50.0, 50.5))
    assert p.sensor_range_mm == pytest.approx((50.75, 51.25), abs=0.005)
    assert p.single_focus_sensor_range_mm == pytest.approx((50.3, 51.7), abs=0.03)
    assert p.satisfies_eq1


def test_check_given_configuration():
    p = plan_sweep(50.0, 1.5, 9.0, 0.5, foci=2, delta_f_mm=0.5)
    assert not p.satisfies_eq1
    assert any("fewer than Eq. 1" in w for w in p.warnings)
    p = plan_sweep(50.0, 1.5, 9.0, 0.5, foci=3, delta_f_mm=0.8)
    assert not p.satisfies_eq1 and any("below Eq. 1" in w for w in p.warnings)


def test_single_focus_needs_full_range():
    p = plan_sweep(50.0, 1.5, 9.0, 1.5)
    assert p.min_foci == 1 and p.focal_lengths_mm == (50.0,)
    assert not p.gaps_m  # a sweep longer than l covers everything


def test_exact_coverage_is_consistent():
    p = plan_sweep(50.0, 1.5, 9.0, 0.5)
    d1, d2 = p.sensor_range_mm
    for c in p.coverage:
        assert image_distance_mm(c.focal_length_mm, c.near_m) == pytest.approx(d2)
        assert image_distance_mm(c.focal_length_mm, c.far_m) == pytest.approx(d1)
    covered = sum(min(c.far_m, 9) - max(c.near_m, 1.5) for c in p.coverage)
    gaps = sum(b - a for a, b in p.gaps_m)
    assert covered + gaps == pytest.approx(7.5, rel=1e-9)


def test_infinite_far():
    p = plan_sweep(50.0, 1.5, math.inf, 0.5)
    assert p.image_far_mm == 50.0
    json.dumps(p.to_json())  # inf is serialised


@pytest.mark.parametrize(
    "args, match",
    [
        ((50, 0.05, 9, 0.5), "at or inside the focal length"),
        ((50, 0.01, 9, 0.5), "at or inside the focal length"),
        ((50, 9, 1.5, 0.5), "swap them"),
        ((50, 1.5, 1.5, 0.5), "smaller than"),
        ((50, -1, 9, 0.5), "positive"),
        ((50, 1.5, 9, 0), "sweep length"),
        ((50, 1.5, 9, -0.5), "sweep length"),
        ((0, 1.5, 9, 0.5), "focal length"),
    ],
)
def test_bad_input(args, match):
    with pytest.raises(ConfigError, match=match):
        plan_sweep(*args)


def test_json_keys():
    d = plan_sweep(50.0, 1.5, 9.0, 0.5).to_json()
    for k in ("image_range_mm", "min_delta_f_mm", "min_foci", "focal_lengths_mm", "sweep_length_mm", "sensor_range_mm"):
        assert k in d
    assert isinstance(d["focal_lengths_mm"], list) and len(d["sensor_range_mm"]) == 2
