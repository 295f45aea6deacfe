"""Per-lens cross-channel settings: chosen by data, carried by the lens's tables, used by default."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from focalsweep.batch.reconstruct import with_table_defaults
from focalsweep.cli import app
from focalsweep.io import read_capture, write_image
from focalsweep.psf import solver_defaults
from focalsweep.psf.optic import resolve_optic
from focalsweep.psf.table import PSFTable
from focalsweep.psf.tablefile import write_table
from focalsweep.workloads import disk

runner = CliRunner()


def test_the_built_in_lenses_are_tuned_and_their_tables_carry_it():
    """bench/solver_defaults.py recorded a setting for each built-in lens, by its content hash; a
    table of such a lens carries it, a lens nobody tuned gets none."""
    import focalsweep as fs

    doc = json.loads(solver_defaults.DATA.read_text())
    assert doc["format"] == solver_defaults.FORMAT
    for name in ("tri-focal", "novem-focal"):
        tuned = solver_defaults.tuned_for(resolve_optic(name).content_hash)
        assert tuned and tuned["lens"] == name and tuned["gamma"] > 0 and tuned["reference"] in ("g", "all")
        assert tuned["reference_sharpness"] >= 1
        assert "dead-leaves" in tuned["tuned_on"]
    assert solver_defaults.tuned_for("0" * 16) is None and solver_defaults.tuned_for(None) is None
    t = fs.psf_table("tri-focal", [3.0], (50.75, 51.25), accuracy="fast", window_px=16, cache=False)
    assert t.attr("solver_defaults")["gamma"] == solver_defaults.tuned_for(resolve_optic("tri-focal").content_hash)["gamma"]
    mono = fs.psf_table("tri-focal", [3.0], (50.75, 51.25), channels="mono", accuracy="fast", window_px=16, cache=False)
    assert mono.attr("solver_defaults") is None  # one channel: no cross-channel step to set


def test_unset_parameters_come_from_the_table_and_the_users_win():
    info = {"solver_defaults": {"lens": "tri-focal", "reference": "g", "gamma": 3.0, "tuned_on": "dead leaves"}}
    p = with_table_defaults({"reference": None, "gamma": None, "mu": 8000.0}, info)
    assert p == {"reference": "g", "gamma": 3.0, "mu": 8000.0}
    assert "from the table" in info["solver_settings"] and "tri-focal" in info["solver_settings"]
    info = {"solver_defaults": {"reference": "g", "gamma": 3.0}}
    assert with_table_defaults({"reference": "all", "gamma": 0.5}, info) == {"reference": "all", "gamma": 0.5}
    assert "solver_settings" not in info
    assert with_table_defaults({"reference": None, "gamma": None}, {}) == {}  # the solver's general defaults


@pytest.fixture
def tuned_table(tmp_path):
    rng = np.random.default_rng(3)
    b = np.clip(rng.random((40, 48, 3)), 0, 1)
    write_image(tmp_path / "caps" / "c.tif", b, {"sensor": "synthetic"}, preview=False)
    psf = disk(2)
    table = tmp_path / "psf.h5"
    write_table(table, PSFTable(np.stack([np.stack([psf])] * 3), np.array([3.0]), "rgb",
                                {"solver_defaults": {"lens": "test", "reference": "g", "gamma": 4.5, "reference_sharpness": 4.0,
                                                     "tuned_on": "a test"}}))
    return tmp_path / "caps", table


def test_reconstruct_uses_the_tables_settings_unless_told_otherwise(tmp_path, tuned_table):
    caps, table = tuned_table
    args = ["reconstruct", str(caps), "--psf", str(table), "--iterations-tv", "3", "--iterations-cross", "3"]
    res = runner.invoke(app, args + ["--out", str(tmp_path / "a")])
    assert res.exit_code == 0, res.output
    assert "gamma 4.5" in res.output and "from the table" in res.output  # said, not silent
    _, meta = read_capture(tmp_path / "a" / "c-recon.tif")
    assert meta["params"]["gamma"] == 4.5 and meta["reference"] == "g" and "a test" in meta["solver_settings"]
    assert meta["params"]["reference_sharpness"] == 4.0 and "reference_sharpness 4.0" in res.output
    res = runner.invoke(app, args + ["--out", str(tmp_path / "b"), "--gamma", "0.5", "--reference", "all",
                                     "--reference-sharpness", "1"])
    assert res.exit_code == 0, res.output
    _, meta = read_capture(tmp_path / "b" / "c-recon.tif")
    assert meta["params"]["gamma"] == 0.5 and meta["reference"] == "all" and "solver_settings" not in meta
    assert meta["params"]["reference_sharpness"] == 1.0


def test_tuning_picks_the_best_of_its_grid(device):
    """The tuning's choice is the best mean PSNR of its grid, on dead-leaves captures (a tiny run)."""
    from focalsweep.optics.designs import tri_focal
    from focalsweep.optimize.solver_tuning import tune_cross

    r = tune_cross(tri_focal(), sensor_range_mm=(50.75, 51.25), depths_m=(3.0,), images=1, rows=48, gammas=(0.75, 6.0),
                   references=("g",), sharpness=(1.0, 8.0), accuracy="fast", device=device, max_doublings=0)
    assert set(r["grid"]) == {("g", 0.75, 1.0), ("g", 6.0, 1.0), ("g", 0.75, 8.0), ("g", 6.0, 8.0),
                              ("all", 0.75, 1.0)}  # the general settings always compared
    best = max(r["grid"].values())
    b = r["best"]
    if b["general"]:  # the best did not beat the general settings by the margin
        assert (b["reference"], b["gamma"], b["reference_sharpness"]) == ("all", 0.75, 1.0)
        assert best < r["grid"][("all", 0.75, 1.0)] + 0.1
    else:
        assert b["psnr_db"] == best
    assert b["gain_db"] == pytest.approx(b["psnr_db"] - r["tv_db"])


def test_a_sharper_reference_pass_changes_only_the_references(device):
    """reference_sharpness scales the Eq. 4 pass's data weight when Eq. 5 follows, in the OpenCL
    solver and in the float64 numpy reference alike; an Eq. 4-only solve ignores it."""
    import focalsweep as fs
    from focalsweep.solve.boundary import prepare
    from focalsweep.solve.params import SolverParams
    from focalsweep.solve.reference import solve as numpy_solve

    rng = np.random.default_rng(5)
    img = rng.random((40, 44, 3))
    psf = np.stack([disk(1, 7), disk(2, 7), disk(3, 7)])
    kw = dict(channel_axis=-1, device=device, iterations_tv=8, iterations_cross=6, clip=False)
    for sharp in (1.0, 8.0):
        ours = fs.deconvolve(img, psf, reference_sharpness=sharp, **kw)
        p = SolverParams(reference_sharpness=sharp).resolved()
        pp = prepare(np.moveaxis(img, -1, 0), psf, unknown=True)
        ref = np.moveaxis(numpy_solve(pp, p, reference="all", iterations=(8, 6)), 0, -1)
        assert np.abs(ours - ref).max() < 2e-3 * np.abs(ref).max(), sharp
    a = fs.deconvolve(img, psf, reference_sharpness=8.0, **kw)
    assert np.abs(a - fs.deconvolve(img, psf, **kw)).max() > 1e-3  # the references changed
    tv = dict(kw, reference="none")
    np.testing.assert_array_equal(fs.deconvolve(img, psf, reference_sharpness=8.0, **tv), fs.deconvolve(img, psf, **tv))
    from focalsweep.errors import ConfigError

    with pytest.raises(ConfigError, match="reference_sharpness"):
        fs.deconvolve(img, psf, reference_sharpness=0.0, **kw)


def test_given_references_replace_the_eq4_results(device):
    """deconvolve(..., references=) runs Eq. 5 with the given images as its references: the ground
    truth (an upper bound in studies) restores more than the Eq. 4 results; shapes are checked."""
    import focalsweep as fs
    from focalsweep.solve.checks import InputError

    rng = np.random.default_rng(2)
    gt = np.clip(np.cumsum(rng.normal(0, 0.08, (48, 48, 1)), axis=1) % 1 * np.array([1.0, 0.8, 0.6]), 0, 1)
    psf = np.stack([disk(1, 7), disk(2, 7), disk(3, 7)])
    from focalsweep.scene.render import blur

    cap = np.clip(blur(gt, psf) + rng.normal(0, 0.005, gt.shape), 0, 1)
    kw = dict(channel_axis=-1, device=device, iterations_tv=20, iterations_cross=20, reference="all", gamma=3.0)

    def err(x):
        return float(np.sqrt(np.mean((x - gt) ** 2)))

    given, report = fs.deconvolve(cap, psf, references=gt, return_report=True, **kw)
    assert err(given) < 0.8 * err(fs.deconvolve(cap, psf, **kw)) and report.reference == "given"
    with pytest.raises(InputError, match="references must have"):
        fs.deconvolve(cap, psf, references=gt[:10], **kw)
