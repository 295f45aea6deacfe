"""Batch reconstruction at scale: the run log, --resume, and a dask cluster of device workers
(results identical to one process, a worker killed mid-batch, an unreadable capture)."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest
import scipy.signal as ss
from skimage import data

from focalsweep import jsonl
from focalsweep.batch.cluster import reconstruct_batch
from focalsweep.batch.reconstruct import LOG_NAME, run_batch
from focalsweep.errors import ConfigError
from focalsweep.io import read_capture, write_image
from focalsweep.jsonl import read_records
from focalsweep.psf.table import PSFTable
from focalsweep.psf.tablefile import write_table
from focalsweep.workloads import disk

PARAMS = dict(iterations_tv=6, iterations_cross=4)


@pytest.fixture
def batch(tmp_path):
    """Six small RGB captures (one of them unreadable on request) and a PSF table."""
    img = data.astronaut()[::8, ::8].astype(np.float64) / 255  # 64 x 64
    psf = disk(2)
    cap = tmp_path / "caps"
    for k in range(6):
        b = np.stack([ss.fftconvolve(np.roll(img[..., c], 9 * k, axis=1), psf, mode="same") for c in range(3)], -1)
        write_image(cap / f"c{k}.tif", b, {"sensor": "synthetic"}, preview=False)
    table = tmp_path / "psf.h5"
    write_table(table, PSFTable(np.stack([np.stack([psf, psf])] * 3), np.array([1.5, np.inf]), "rgb", {"design": "t"}))
    return cap, table


def _log(out):
    recs, torn = read_records(out / LOG_NAME)
    assert torn == 0
    return recs


def _statuses(recs):
    """Status per capture, in input order (lines are appended as captures finish)."""
    by = {os.path.basename(r["input"]): r["status"] for r in recs}
    return [by[k] for k in sorted(by, key=lambda n: int(n[1:-4]))]


def test_run_log_and_resume_compute_only_what_is_missing(tmp_path, batch, device):
    cap, table = batch
    out = tmp_path / "out"
    kw = dict(psf_path=table, out=out, params=PARAMS, device_pattern=device.info.label)
    assert run_batch([cap], **kw) == []
    recs = _log(out)
    assert [r["status"] for r in recs] == ["ok"] * 6 and {r["device"] for r in recs} == {device.describe()}
    assert all(r["seconds"] > 0 and len(r["input_sha256"]) == 64 for r in recs)
    _, meta = read_capture(out / "c3-recon.tif")
    assert meta["input_sha256"] == recs[3]["input_sha256"] and meta["psf_sha256"] == recs[3]["psf_sha256"]
    # an interrupted run: one output and one sidecar missing
    (out / "c1-recon.tif").unlink()
    (out / "c4-recon.json").unlink()
    before = (out / "c0-recon.tif").stat().st_mtime_ns
    assert run_batch([cap], resume=True, **kw) == []
    new = _log(out)[6:]
    assert len(new) == 6 and _statuses(new) == ["skipped", "ok", "skipped", "skipped", "ok", "skipped"]
    assert (out / "c0-recon.tif").stat().st_mtime_ns == before  # not recomputed, not rewritten
    # other parameters, or a changed input: recomputed
    write_image(cap / "c2.tif", read_capture(cap / "c2.tif")[0][::-1].copy(), {"sensor": "synthetic"}, preview=False)
    assert run_batch([cap], resume=True, **kw) == []
    assert _statuses(_log(out)[12:]) == ["skipped", "skipped", "ok", "skipped", "skipped", "skipped"]
    assert run_batch([cap], resume=True, **{**kw, "params": {**PARAMS, "mu": 4000.0}}) == []
    assert [r["status"] for r in _log(out)[18:]] == ["ok"] * 6


def test_unreadable_capture_is_logged_and_the_rest_written(tmp_path, batch, device):
    cap, table = batch
    (cap / "c2.tif").write_bytes(b"II*\x00 not a tiff")
    out = tmp_path / "out"
    failures = run_batch([cap], psf_path=table, out=out, params=PARAMS, device_pattern=device.info.label)
    assert [f.name for f, _ in failures] == ["c2.tif"]
    recs = _log(out)
    assert _statuses(recs) == ["ok", "ok", "failed", "ok", "ok", "ok"]
    assert "unreadable" in next(r["error"] for r in recs if r["status"] == "failed")
    assert sorted(p.name for p in out.glob("*.tif")) == [f"c{k}-recon.tif" for k in (0, 1, 3, 4, 5)]


# -- the cluster -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, resources={"opencl": 1},
                                  dashboard_address=None, silence_logs=40) as lc, distributed.Client(lc) as client:
        yield client


def _worker_env(device):
    """The workers inherit this environment; they must pick the test's device, by its pattern."""
    return device.info.label


def test_cluster_matches_one_process_and_logs_each_capture_once(tmp_path, batch, cluster, device):
    cap, table = batch
    (cap / "c5.tif").write_bytes(b"broken")
    one, two = tmp_path / "one", tmp_path / "two"
    kw = dict(psf_path=table, params=PARAMS, device_pattern=_worker_env(device))
    f1 = run_batch([cap], out=one, **kw)
    f2 = reconstruct_batch([cap], out=two, client=cluster, **kw)
    assert [f.name for f, _ in f1] == [f.name for f, _ in f2] == ["c5.tif"]
    for k in range(5):
        a, _ = read_capture(one / f"c{k}-recon.tif")
        b, meta = read_capture(two / f"c{k}-recon.tif")
        np.testing.assert_allclose(b, a, atol=1e-6)
        assert meta["input_sha256"]
    recs = _log(two)
    assert sorted(r["input"] for r in recs) == sorted(str(cap / f"c{k}.tif") for k in range(6))
    assert {r["status"] for r in recs if not r["input"].endswith("c5.tif")} == {"ok"}
    assert len({r["worker"] for r in recs}) == 2  # both workers took captures
    # dask's nanny sets MALLOC_TRIM_THRESHOLD_ (every FFT temporary a fresh mmap, ~20 % slower):
    # each worker that solved turned glibc's large-allocation reuse back on
    malloc = cluster.run(lambda: __import__("focalsweep.batch.cluster", fromlist=["_STATE"])._STATE.get("malloc"))
    envs = cluster.run(lambda: os.environ.get("MALLOC_TRIM_THRESHOLD_"))
    for addr, what in malloc.items():
        assert what == "unchanged" if not envs[addr] else what.startswith("mmap threshold 64 MiB")


def test_a_worker_killed_mid_batch_its_captures_rerun_elsewhere(tmp_path, batch, cluster, device, monkeypatch):

    cap, table = batch
    for k in range(6, 12):  # twelve captures, each a few tenths of a second
        write_image(cap / f"c{k}.tif", read_capture(cap / f"c{k - 6}.tif")[0][:, ::-1].copy(), {}, preview=False)
    out = tmp_path / "out"
    pids = cluster.run(os.getpid)
    killed = {}
    real = jsonl.append_record

    def killing(path, rec):  # the first capture logged: kill a worker that still has work
        if not killed and len(pids) > 1:
            victim = next(addr for addr in pids if addr != rec.get("worker"))
            killed["pid"] = pids[victim]
            os.kill(pids[victim], signal.SIGKILL)
        return real(path, rec)

    monkeypatch.setattr(jsonl, "append_record", killing)
    failures = reconstruct_batch([cap], psf_path=table, out=out, params={**PARAMS, "iterations_tv": 30},
                                 device_pattern=_worker_env(device), client=cluster)
    monkeypatch.undo()
    assert killed and failures == []
    recs = _log(out)
    assert sorted(r["input"] for r in recs) == sorted(str(cap / f"c{k}.tif") for k in range(12))  # once each
    assert {r["status"] for r in recs} == {"ok"}
    for k in range(12):
        img, meta = read_capture(out / f"c{k}-recon.tif")
        assert img.shape == (64, 64, 3) and np.isfinite(img).all() and meta["input_sha256"]
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


def test_a_tiled_capture_is_one_task_per_tile_and_equals_one_process(tmp_path, batch, cluster, device):
    cap, table = batch
    kw = dict(psf_path=table, params=PARAMS, device_pattern=_worker_env(device), tile=40)  # 64 x 64: 2 x 2 tiles
    one, two = tmp_path / "one", tmp_path / "two"
    assert run_batch([cap], out=one, **kw) == []
    assert reconstruct_batch([cap], out=two, client=cluster, **kw) == []
    workers = set()
    for k in range(6):
        a, ma = read_capture(one / f"c{k}-recon.tif")
        b, mb = read_capture(two / f"c{k}-recon.tif")
        np.testing.assert_allclose(b, a, atol=1e-6)  # blended in the same tile order as deconvolve_tiled
        assert ma["tiled"] == mb["tiled"] == 40 and ma["tiles"] == mb["tiles"] == 4
        workers.update(mb["tile_workers"])
    assert len(workers) == 2  # the tiles ran as tasks on both device workers
    assert {r["status"] for r in _log(two)} == {"ok"} and len(_log(two)) == 6


def test_at_most_three_captures_per_device_are_in_flight(tmp_path, batch, cluster, device):
    import distributed

    cap, table = batch
    for k in range(6, 14):
        write_image(cap / f"c{k}.tif", read_capture(cap / f"c{k % 6}.tif")[0][::-1].copy(), {}, preview=False)
    with distributed.get_task_stream(cluster) as ts:
        assert reconstruct_batch([cap], out=tmp_path / "out", psf_path=table, params=PARAMS,
                                 device_pattern=_worker_env(device), client=cluster) == []
    span: dict = {}  # capture -> [first read start, last write stop]
    for t in ts.data:
        kind, i = t["key"].split("-")[1], int(t["key"].split("-")[2])
        times = [s for ss in t["startstops"] if ss["action"] == "compute" for s in (ss["start"], ss["stop"])]
        lo, hi = span.get(i, [np.inf, -np.inf])
        span[i] = [min(lo, min(times)) if kind == "read" else lo, max(hi, max(times)) if kind == "write" else hi]
    assert sorted(span) == list(range(14))
    events = sorted([(a, 1) for a, _ in span.values()] + [(b, -1) for _, b in span.values()])
    in_flight = np.cumsum([d for _, d in events])
    assert 2 <= in_flight.max() <= 3 * 2  # two device workers: a read-ahead, never the whole batch


def test_auto_tile_follows_the_smallest_budget():
    from focalsweep.solve.tiles import auto_tile, bytes_per_pixel

    per_px = bytes_per_pixel(3, 2, 4)
    assert auto_tile((1000, 1000), 3, None, 21, budget=(int(1100 * 1100 * per_px), 4)) is None
    side = auto_tile((1000, 1000), 3, None, 21, budget=(int(500 * 500 * per_px), 4))
    assert side == 500 - 2 * 21 - 1 or side == 500 - 2 * 21  # the tile plus its padding fits the budget
    assert (side + 2 * 21) ** 2 * per_px <= 500 * 500 * per_px


def test_cli_scheduler_local_and_bad_scheduler(tmp_path, batch, device):
    from typer.testing import CliRunner

    from focalsweep.cli import app

    cap, table = batch
    runner = CliRunner()
    base = ["reconstruct", str(cap / "c0.tif"), str(cap / "c1.tif"), "--psf", str(table), "--iterations-tv", "3",
            "--iterations-cross", "2", "--device", device.info.label]
    res = runner.invoke(app, base + ["--out", str(tmp_path / "o"), "--scheduler", "local:1"])
    assert res.exit_code == 0, res.output
    assert "cluster" in res.output and "1 device worker" in res.output and "dashboard" in res.output
    assert (tmp_path / "o" / "c1-recon.tif").is_file() and len(_log(tmp_path / "o")) == 2
    res = runner.invoke(app, base + ["--out", str(tmp_path / "o2"), "--scheduler", "lokal:2"])
    assert isinstance(res.exception, ConfigError) and "tcp://HOST:PORT" in str(res.exception)  # main() exits 2
    assert not (tmp_path / "o2").exists()


@pytest.mark.slow
@pytest.mark.parametrize("method", ["radial", "2d"])
def test_psf_table_on_the_cluster_equals_one_process(cluster, method):
    """The shared batch's wavelengths as groups on two workers, summed in group order: the same
    table as one process (1e-6), the same energy bookkeeping, every group run."""
    from focalsweep.batch.cluster import psf_batch_on
    from focalsweep.optics.designs import novem_focal, tri_focal
    from focalsweep.psf.builder import TableBuilder
    from focalsweep.psf.optic import DOEOptic
    from focalsweep.psf.settings import PSFSettings
    from focalsweep.psf.spectrum import channel_spectra

    if method == "radial":
        optic, st = DOEOptic(tri_focal()), PSFSettings(method="radial", radial_annuli=600, subsamples=2,
                                                       wavelength_samples=3, sweep_samples=3, oversample=2)
    else:
        optic, st = DOEOptic(novem_focal()), PSFSettings(method="2d", pupil_n=256, subsamples=2, allow_coarse=True,
                                                         oversample=2, sweep_samples=2, wavelength_samples=3)

    def builder():
        return TableBuilder(optic, spectra=channel_spectra("rgb", "narrowband", st.wavelength_samples),
                            sensor_range_mm=(50.75, 51.25), pitch_um=6.45, window_px=16, settings=st, cache=False)

    depths = [1.5, 3.0, 9.0]
    one = builder().table(depths)
    b = builder()
    seen = []
    two = b.table(depths, batch=psf_batch_on(b, cluster, groups=4), progress=lambda n, t, info: seen.append(info))
    np.testing.assert_allclose(two.psf, one.psf, atol=1e-6 * one.psf.max())
    np.testing.assert_allclose(two.energy(), one.energy(), atol=1e-9)
    assert b.last_stats["cluster_groups"] == min(4, b.last_stats["wavelengths"])
    assert len(seen) == b.last_stats["cluster_groups"] and {i["source"] for i in seen} == {"cluster"}


def test_cli_psf_scheduler_local(tmp_path, monkeypatch):
    """`focalsweep psf --scheduler local:1` writes the table one process writes (entry cache off by
    a fresh cache folder, so the cluster computes it)."""
    from typer.testing import CliRunner

    from focalsweep.cli import app
    from focalsweep.psf.tablefile import read_table

    runner = CliRunner()
    args = ["psf", "tri-focal", "--depths-m", "2,5", "--channels", "mono", "--accuracy", "fast", "--window", "16",
            "--no-halo"]  # the core table is what the cluster computes
    monkeypatch.setenv("FOCALSWEEP_CACHE_DIR", str(tmp_path / "c1"))
    res = runner.invoke(app, args + ["--out", str(tmp_path / "one.h5")])
    assert res.exit_code == 0, res.output
    monkeypatch.setenv("FOCALSWEEP_CACHE_DIR", str(tmp_path / "c2"))
    res = runner.invoke(app, args + ["--out", str(tmp_path / "two.h5"), "--scheduler", "local:1"])
    assert res.exit_code == 0, res.output
    assert "cluster" in res.output and "(cluster)" in res.output
    np.testing.assert_allclose(read_table(tmp_path / "two.h5").psf, read_table(tmp_path / "one.h5").psf, atol=1e-7)
