"""The notebook surface: ``import focalsweep as fs`` exposes the pipeline with numpydoc docstrings,
loads nothing heavy until used, and its figures leave the session's matplotlib state alone; the
README's Python example runs as written."""

from __future__ import annotations

import inspect
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_sweep_ran

import focalsweep as fs

REPO = Path(__file__).resolve().parents[1]


def test_import_is_light_and_every_public_name_resolves():
    code = ("import sys, focalsweep as fs; heavy = [m for m in ('pyopencl', 'matplotlib', 'scipy', 'h5py') if m in sys.modules]; "
            "print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]", out
    for name in fs.__all__:
        assert getattr(fs, name) is not None and name in dir(fs)
    with pytest.raises(AttributeError):
        fs.no_such_name  # noqa: B018


@pytest.mark.parametrize("name", [n for n in fs.__all__ if n not in ("__version__", "plots")])
def test_every_public_name_has_a_numpydoc_docstring(name):
    obj = getattr(fs, name)
    doc = inspect.getdoc(obj) or ""
    assert doc.split("\n")[0].strip(), f"{name} has no summary line"
    if inspect.isclass(obj):
        assert re.search(r"^(Parameters|Attributes)\n-{5,}", doc, re.M), f"{name}: no Parameters/Attributes section"
    else:
        assert re.search(r"^Parameters\n-{5,}", doc, re.M) or not inspect.signature(obj).parameters, \
            f"{name}: no Parameters section"
        assert re.search(r"^Returns\n-{5,}", doc, re.M), f"{name}: no Returns section"


def test_plot_functions_return_figures_and_leave_the_backend_alone(tmp_path):
    import matplotlib

    matplotlib.use("svg")  # a session's own backend (a notebook's inline one, say)
    from matplotlib.figure import Figure

    t = fs.PSFTable(np.random.default_rng(0).random((3, 2, 9, 9)), np.array([2.0, np.inf]), "rgb",
                    {"pitch_um": 6.45, "optic": "test"})
    for fig in (fs.plots.psf_grid(t), fs.plots.mtf_vs_depth(t), fs.plots.sweep_plan(fs.plan_sweep(50.0, 1.5, 9.0, 0.5)),
                fs.plots.measured_vs_simulated(t, t), fs.plots.psf_cross_sections([("a", [2.0, 3.0], t.psf[1])], 6.45),
                fs.plots.convergence([{"iteration": 5, "phase": "tv", "rel_change": 1e-2},
                                      {"iteration": 10, "phase": "cross", "rel_change": 1e-3}])):
        assert isinstance(fig, Figure) and fig.axes
    assert matplotlib.get_backend() == "svg"
    import matplotlib.pyplot as plt

    assert plt.get_fignums() == []  # no pyplot window was opened behind the session's back


def test_the_readme_python_example_runs_as_written(tmp_path, monkeypatch):
    text = (REPO / "README.md").read_text()
    section = text.split("## Python (notebooks)", 1)[1]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)  # noqa: S102 - the README's own example
    capture, sharp = ns["capture"], ns["sharp"]
    assert capture.shape == sharp.shape and capture.shape[0] == 96 and capture.shape[-1] == 3
    assert (tmp_path / "tri-focal.h5").is_file() and (tmp_path / "psf-grid.png").stat().st_size > 5000
    table = fs.read_table(tmp_path / "tri-focal.h5")
    assert table.psf.shape == (3, 2, 32, 32) and table.attrs["sensor_range_mm"] == pytest.approx([50.75, 51.25], abs=0.005)
    assert ns["meta"]["lens"] == "tri-focal" and np.isfinite(sharp).all()


def test_focalsweep_plot_draws_each_kind_from_its_file(tmp_path, cli):
    from focalsweep.plots import KINDS

    t = fs.PSFTable(np.random.default_rng(0).random((3, 2, 9, 9)) + 0.01, np.array([2.0, 4.0]), "rgb",
                    {"pitch_um": 6.45, "optic": "test", "energy_outside": [[0.0, 0.0]] * 3})
    fs.write_table(tmp_path / "t.h5", t)
    res = cli(["capture", "sweep", "--stage", "sim", "--camera", "sim:point@Mono8", "--out", tmp_path / "cap",
               "--exposure-ms", "200"])
    assert_sweep_ran(res.code, tmp_path / "cap", res)
    side = tmp_path / "rec.json"
    side.write_text('{"convergence": [{"iteration": 5, "phase": "tv", "rel_change": 0.01}]}')
    log = tmp_path / "evaluations.jsonl"
    log.write_text("".join(json.dumps({"i": i, "feasible": i != 2, "score": 15.0 + 0.1 * i}) + "\n" for i in range(6)))
    files = {"search": [log],
             "psf-grid": [tmp_path / "t.h5"], "mtf": [tmp_path / "t.h5"], "sweep-log": [tmp_path / "cap" / "sweep_0000.json"],
             "measured-vs-simulated": [tmp_path / "t.h5", tmp_path / "t.h5"], "convergence": [side]}
    assert set(files) == set(KINDS)
    for kind, fl in files.items():
        out = tmp_path / f"{kind}.png"
        res = cli(["plot", kind, *fl, "--out", out])
        assert res.code == 0 and out.stat().st_size > 5000, (kind, res)
    res = cli(["plot", "convergence", tmp_path / "t.h5"])
    assert res.clear_error and "reconstruction's JSON sidecar" in res.flat
    side.write_text("{}")
    res = cli(["plot", "convergence", side])
    assert res.clear_error and "--tol" in res.flat
    assert cli(["plot", "nosuch", side]).clear_error


def test_a_scene_takes_a_design_object():
    """`Scene(lens=<LensDesign>)` raised "lens must be a string": a notebook's own design renders
    as a named one does, and the capture's metadata names it."""
    d = fs.tri_focal(levels=8)
    scene = fs.Scene(image="skimage:camera", rows=24, channels="mono", lens=d, accuracy="fast", window_px=16, depth_m=2.0,
                     halo="none")
    img, meta = fs.simulate(scene)
    assert img.shape == (24, 24) and meta["lens"] == "tri-focal" and meta["lens_hash"] == d.content_hash
