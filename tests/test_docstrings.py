"""Every public name of the notebook API (``focalsweep._EXPORTS`` and the figure functions of
``focalsweep.plots``) carries a numpydoc ``Examples`` section, and its examples run as doctests."""

from __future__ import annotations

import doctest
import inspect
import re

import numpy as np
import pytest

import focalsweep as fs
from focalsweep import plots

FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


def _public_objects() -> dict[str, object]:
    objs: dict[str, object] = {name: getattr(fs, name) for name in fs._EXPORTS}
    for name in plots.__all__:  # the figure functions (KINDS, a dict, is no function)
        obj = getattr(plots, name)
        if inspect.isfunction(obj) and not name.startswith("_"):
            objs[f"plots.{name}"] = obj
    return objs


PUBLIC = _public_objects()


def test_the_collection_is_the_notebook_api():
    assert set(fs._EXPORTS) <= set(PUBLIC)
    defined_here = {f"plots.{n}" for n, o in vars(plots).items()
                    if inspect.isfunction(o) and not n.startswith("_") and o.__module__ == plots.__name__}
    assert defined_here <= set(PUBLIC), defined_here - set(PUBLIC)
    assert {"plots.sweep_plan", "plots.psf_cross_sections"} <= set(PUBLIC)  # defined elsewhere, public here


@pytest.mark.parametrize("name", list(PUBLIC))
def test_examples_run(name, monkeypatch, tmp_path):
    monkeypatch.setenv("FOCALSWEEP_FFT", "host")  # no FFT backend timing inside the examples
    monkeypatch.setenv("FOCALSWEEP_CACHE_DIR", str(tmp_path / "cache"))
    obj = PUBLIC[name]
    doc = inspect.getdoc(obj) or ""
    assert re.search(r"^Examples\n-{8}$", doc, re.M), f"{name}: no numpydoc Examples section"
    finder = doctest.DocTestFinder(recurse=False)  # the object's own docstring, not its methods'
    tests = [t for t in finder.find(obj, name, globs={"np": np}) if t.examples]
    assert tests, f"{name}: its Examples section holds no >>> example"
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    report: list[str] = []
    failed = attempted = 0
    for t in tests:
        res = runner.run(t, out=report.append)
        failed, attempted = failed + res.failed, attempted + res.attempted
    assert failed == 0, f"{name}: {failed} of {attempted} example(s) failed\n" + "".join(report)
