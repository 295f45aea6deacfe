"""`focalsweep bench`: the smallest run on PoCL validates against the schema; --compare; a
failing device is reported and the run goes on."""

from __future__ import annotations

import copy
import json

import jsonschema
import pytest
from typer.testing import CliRunner

from focalsweep import benchmark
from focalsweep.cli import app
from focalsweep.errors import DeviceError
from focalsweep.timing import interleaved, measure
from focalsweep.timing import stats as timing_stats
from focalsweep.workloads import SOLVE_RADII, solve_workload


@pytest.mark.slow
def test_smallest_bench_on_pocl_writes_valid_json(tmp_path):
    res = CliRunner().invoke(app, ["bench", "--size", "S", "--repeat", "1", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    (js,) = tmp_path.glob("bench-*.json")
    data = json.loads(js.read_text())
    jsonschema.validate(data, benchmark.SCHEMA)
    (dev,) = data["devices"]
    assert dev["status"] == "ok", dev["errors"]
    wl = {c["workload"] for c in dev["cases"]}
    assert {"fft", "psf", "solve", "pipeline", "solve-accuracy", "psf-accuracy"} <= wl
    for c in dev["cases"]:
        if c["workload"] == "fft":
            assert c["accuracy"]["rel_l2_vs_float64"] < 1e-5
        if c["workload"] == "solve" and c.get("reference"):
            assert c["accuracy"]["max_abs_vs_float64"] < 1e-4 and c["ratio_reference_over_ours"] > 0
    assert (tmp_path / js.name.replace(".json", ".md")).is_file() and (tmp_path / js.name.replace(".json", ".png")).is_file()
    assert data["environment"]["cpu_model"] and data["environment"]["packages"]["pyopencl"]


def _synthetic(median):
    return {"schema_version": 1, "size": "S", "repeat": 3, "interrupted": False,
            "environment": {"date": "2026-01-01T00:00:00+00:00", "focalsweep": "0", "python": "3.11", "cpu_model": "x",
                            "packages": {}},
            "devices": [{"label": "dev", "status": "ok", "errors": [], "device": {"key": "k1"},
                         "cases": [{"workload": "solve", "name": "a", "accuracy": {},
                                    "ours": {"median_s": median[0], "min_s": median[0] * 0.98, "max_s": median[0] * 1.02, "runs": 3}},
                                   {"workload": "fft", "name": "b", "accuracy": {},
                                    "ours": {"median_s": median[1], "min_s": median[1] * 0.98, "max_s": median[1] * 1.02, "runs": 3}}]}]}


def test_compare_flags_changes_beyond_the_spread(tmp_path):
    old, new = _synthetic((1.0, 1.0)), _synthetic((0.5, 1.01))
    for d in (old, new):
        jsonschema.validate(d, benchmark.SCHEMA)
    rows = {r["case"]: r for r in benchmark.compare(new, old)}
    assert rows["a"]["speedup"] == pytest.approx(2.0) and rows["a"]["significant"]
    assert not rows["b"]["significant"]
    # through the CLI too (a tiny real run compared with a synthetic file)
    p = tmp_path / "old.json"
    p.write_text(json.dumps(old))
    res = CliRunner().invoke(app, ["bench", "--workload", "pipeline", "--size", "S", "--repeat", "1", "--out", str(tmp_path / "o"),
                                   "--compare", str(p)])
    assert res.exit_code == 0, res.output
    assert "compared with" in res.output


def test_failing_device_is_reported_and_skipped(monkeypatch, device):
    calls = []

    def ok_runner(dev, size, repeat):
        calls.append(dev.info.label)
        return [benchmark.Case("fft", "stub-free check", timing_stats([0.1]), None, {"x": 0.0})]

    def broken(dev, size, repeat):
        raise RuntimeError("CL_OUT_OF_RESOURCES (simulated)")

    monkeypatch.setitem(benchmark.RUNNERS, "fft", ok_runner)
    monkeypatch.setitem(benchmark.RUNNERS, "psf", broken)

    def no_device():
        raise DeviceError("driver refused to create a context (simulated)")

    res = benchmark.run_bench([("ghost", no_device), ("pocl", lambda: device)], ["fft", "psf"], "S", 1)
    ghost, pocl = res["devices"]
    assert ghost["status"] == "failed" and "refused" in ghost["errors"][0]["error"]
    assert pocl["status"] == "partial" and pocl["errors"][0]["workload"] == "psf"
    assert calls == [device.info.label] and len(pocl["cases"]) == 1
    jsonschema.validate(res, benchmark.SCHEMA)


def test_interrupt_keeps_what_finished(monkeypatch, device):
    def first(dev, size, repeat):
        return [benchmark.Case("fft", "done", timing_stats([0.1]), None, {})]

    def interrupted(dev, size, repeat):
        raise KeyboardInterrupt

    monkeypatch.setitem(benchmark.RUNNERS, "fft", first)
    monkeypatch.setitem(benchmark.RUNNERS, "psf", interrupted)
    res = benchmark.run_bench([("pocl", lambda: device)], ["fft", "psf", "solve"], "S", 1)
    assert res["interrupted"] and res["devices"][0]["cases"][0]["name"] == "done"
    jsonschema.validate(copy.deepcopy(res), benchmark.SCHEMA)


def test_bad_arguments(tmp_path):
    from focalsweep.errors import FocalSweepError

    for args, what in [(["--size", "XL"], "--size must be one of S, M, L"), (["--workload", "gpu"], "--workload must be one of"),
                       (["--repeat", "0"], "--repeat must be >= 1")]:
        r = CliRunner().invoke(app, ["bench", *args, "--out", str(tmp_path / "b")])
        assert isinstance(r.exception, FocalSweepError) and what in str(r.exception), (args, r.exception)
        assert not (tmp_path / "b").exists()


def test_one_timing_helper_warms_up_and_reports_median_and_spread():
    calls = []
    out, st = measure(lambda: calls.append(1) or len(calls), 4)
    assert len(calls) == 5 and out == 5  # one warm-up, four timed
    assert st["runs"] == 4 and st["min_s"] <= st["median_s"] <= st["max_s"]
    s = timing_stats([1.0, 3.0, 2.0])
    assert s["median_s"] == 2.0 and s["spread"] == pytest.approx(1.0)
    order = []
    t = interleaved({"a": lambda: order.append("a"), "b": lambda: order.append("b")}, 2)
    assert order == ["a", "b", "a", "b", "a", "b"] and set(t) == {"a", "b"}
    assert measure(lambda: None, 100, warmup=False, budget_s=0.0)[1]["runs"] == 1


def test_bench_and_focalsweep_bench_share_one_solve_workload():
    cap, truth, psfs = solve_workload((24, 32))
    assert cap.shape == truth.shape == (24, 32, 3) and len(psfs) == len(SOLVE_RADII) == 3
    for p, r in zip(psfs, SOLVE_RADII):
        assert p.shape == (2 * max(SOLVE_RADII) + 1,) * 2 and p.sum() == pytest.approx(1.0)
        assert (p > 0).sum() == sum(1 for y in range(-r, r + 1) for x in range(-r, r + 1) if x * x + y * y <= r * r)
    import importlib.util
    import pathlib

    spec = importlib.util.spec_from_file_location("bench_solve", pathlib.Path(__file__).parents[1] / "bench" / "solve.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    np_cap = mod.workload((24, 32))[0]
    assert (np_cap == cap).all()


def test_devices_side_by_side_names_the_fastest_per_workload():
    """Two devices: every case on one row with the fastest in bold, and a 'fastest device' line
    per workload by the sum of its cases (a device missing a case is not ranked for it)."""
    a, b = _synthetic((1.0, 0.2)), _synthetic((0.5, 0.4))
    b["devices"][0]["label"] = "other"
    res = {**a, "devices": a["devices"] + b["devices"]}
    text = "\n".join(benchmark.side_by_side(res))
    assert "| solve | a | 1.0000 | **0.5000** |" in text and "| fft | b | **0.2000** | 0.4000 |" in text
    assert "fastest device for solve: **other**" in text and "fastest device for fft: **dev**" in text
    assert benchmark.side_by_side(a) == []


def test_the_scaling_bench_writes_its_table_and_plot(tmp_path):
    """bench/scaling.py at a toy size: each point in processes of their own, ours against numpy and
    the FFT floor, peak memory per pixel, the plot (one size: each point costs two process starts)."""
    import subprocess
    import sys
    from pathlib import Path

    bench = Path(__file__).resolve().parent.parent / "bench" / "scaling.py"
    r = subprocess.run([sys.executable, str(bench), "--sizes", "48x64", "--iterations", "2", "--repeats", "1",
                        "--batches", "", "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    (md,) = tmp_path.glob("scaling-*.md")
    text = md.read_text()
    assert "| 48x64 (0.00 MP) | 1 |" in text and "FFT floor" in text and "B per RGB px" in text
    assert list(tmp_path.glob("scaling-*.png"))
