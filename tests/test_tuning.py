"""Per-device tuning of the hot kernels (focalsweep.runtime.tuning): admm_shrink's vector width and
work-group are swept once per device on a grid large enough to time, cached, shown, and every
candidate gives the same solve."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from focalsweep.runtime import tuning
from focalsweep.runtime.device import max_work_group
from focalsweep.solve import deconvolve
from focalsweep.workloads import solve_workload

pytestmark = [pytest.mark.device_matrix]

KW = dict(channel_axis=-1, iterations_tv=3, iterations_cross=3)


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FOCALSWEEP_CACHE_DIR", str(tmp_path))
    tuning.forget()
    yield tmp_path
    tuning.forget()


@pytest.fixture(scope="module")
def workload():
    cap, _, psfs = solve_workload((240, 248), radii=(2, 3, 4), seed=1)  # pads to >= 256 x 256
    return cap, psfs


def _solve(device, workload):
    cap, psfs = workload
    info: dict = {}
    out = deconvolve(cap, psfs, device=device, info=info, **KW)
    return out, info


def test_admm_shrink_is_swept_once_per_device_and_cached(device, fresh_cache, workload, monkeypatch):
    out, info = _solve(device, workload)
    rec = tuning.records(device)["admm_shrink"]
    if device.info.is_simulator:
        assert rec["source"].startswith("default") and not rec["times_ms"]
        return
    assert rec["source"] == "measured" and rec["choice"] in rec["times_ms"] and "vec1/auto" in rec["times_ms"]
    assert ("vec8/auto" in rec["times_ms"]) == (device.precision == "float32")
    assert all(t > 0 for t in rec["times_ms"].values())
    assert info["admm_shrink"].endswith("(measured)")
    stored = json.loads((fresh_cache / "kernel-tuning.json").read_text())
    assert stored[tuning.device_key(device)]["admm_shrink"]["choice"] == rec["choice"]
    # a later engine (this process or the next) takes the choice without timing anything
    monkeypatch.setattr("focalsweep.timing.timed", lambda *a, **k: pytest.fail("timed again"))
    _, info2 = _solve(device, workload)
    assert info2["admm_shrink"].split()[0] == info["admm_shrink"].split()[0]
    tuning.forget()
    _, info3 = _solve(device, workload)
    assert info3["admm_shrink"].endswith("(cache)")


def test_every_shrink_candidate_gives_the_same_solve(device, fresh_cache, workload):
    if device.info.is_simulator:
        pytest.skip("Oclgrind runs the default only (a simulator is not timed)")
    first, _ = _solve(device, workload)
    names = sorted(tuning.records(device)["admm_shrink"]["times_ms"])
    tol = 1e-5 if device.precision == "float32" else 1e-12
    for name in names:
        path = fresh_cache / "kernel-tuning.json"
        data = json.loads(path.read_text())
        data[tuning.device_key(device)]["admm_shrink"]["choice"] = name
        path.write_text(json.dumps(data))
        tuning.forget()
        out, info = _solve(device, workload)
        assert info["admm_shrink"].startswith(name) and info["admm_shrink"].endswith("(cache)")
        np.testing.assert_allclose(out, first, atol=tol, err_msg=name)


@pytest.mark.parametrize("cap", [64, 128])
def test_the_work_group_cap_limits_the_candidates(device, fresh_cache, workload, monkeypatch, cap):
    if device.info.is_simulator:
        pytest.skip("Oclgrind runs the default only")
    monkeypatch.setenv("FOCALSWEEP_MAX_WORK_GROUP", str(cap))
    assert tuning.device_key(device).endswith(f"cap={cap}")
    _solve(device, workload)
    rec = tuning.records(device)["admm_shrink"]
    extents = [int(n.split("/")[1]) for n in rec["times_ms"] if not n.endswith("/auto")]
    assert extents and max(extents) <= min(cap, max_work_group(device))


def test_small_grids_and_simulators_are_not_timed(fresh_cache):
    dev = SimpleNamespace(info=SimpleNamespace(key="k", label="fake", is_simulator=True), precision="float32")

    def never():
        raise AssertionError("no candidate may be built")

    rec = tuning.choose(dev, "admm_shrink", never, finish=lambda: None, default="vec8/auto")
    assert rec == {"choice": "vec8/auto", "times_ms": {}, "source": "default (a simulator: not timed)"}
    dev.info.is_simulator = False
    tuning.forget()
    rec = tuning.choose(dev, "admm_shrink", never, finish=lambda: None, default="vec1/auto", sweep=False)
    assert rec["choice"] == "vec1/auto" and "not remembered" in rec["source"]
    assert tuning.records(dev) == {}  # nothing stored for a launch too small to time
    assert tuning.local_extents(96, 64) == [8, 16, 32]  # whole groups only, within the limit


@pytest.mark.slow
def test_tune_kernels_sweeps_the_solver_and_the_pupil(device, fresh_cache):
    from focalsweep.workloads import tune_kernels

    recs = tune_kernels(device, small=True)
    assert {"admm_shrink", "pupil_synth"} <= set(recs)
    for name in ("admm_shrink", "pupil_synth"):
        rec = recs[name]
        if device.info.is_simulator:
            assert rec["source"].startswith("default")
        else:
            assert rec["source"] == "measured" and rec["choice"] in rec["times_ms"] and "auto" in " ".join(rec["times_ms"])


def test_every_pupil_work_group_gives_the_same_pupil(device, fresh_cache):
    from dataclasses import replace

    from focalsweep.optics.designs import novem_focal
    from focalsweep.psf.optic import DOEOptic
    from focalsweep.psf.pupil import Pupils
    from focalsweep.psf.settings import preset

    if device.info.is_simulator:
        pytest.skip("Oclgrind runs the default only")
    pup = Pupils(DOEOptic(novem_focal()), replace(preset("fast"), pupil_n=512, subsamples=1), device)
    first = pup.pupil(550.0, 51.0).get()
    names = tuning.records(device)["pupil_synth"]["times_ms"]
    assert len(names) >= 3
    for name in names:
        tuning._memo[(tuning.device_key(device), "pupil_synth")] = {"choice": name, "times_ms": {}, "source": "test"}
        np.testing.assert_array_equal(pup.pupil(550.0, 51.0).get(), first, err_msg=name)


def test_a_device_without_the_8_wide_shrink_sweeps_only_the_1_wide(device, fresh_cache, workload, without_vec8_shrink):
    if device.info.is_simulator or device.precision != "float32":
        pytest.skip("the 8-wide variant is a float32 candidate on a timed device")
    without_vec8_shrink()
    _, info = _solve(device, workload)
    names = tuning.records(device)["admm_shrink"]["times_ms"]
    assert names and all(n.startswith("vec1/") for n in names)  # no 8-wide label timed as 1-wide
    assert info["admm_shrink"].startswith("vec1/")
