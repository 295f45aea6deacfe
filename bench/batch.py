"""Batch reconstruction: a plain loop, the warm-engine batch and a dask LocalCluster, against numpy.

    python bench/batch.py [--device PATTERN] [--size 600x512] [--captures 12] [--reference-images 3]
                          [--no-dask] [--out bench/results]

Workload: ``--captures`` captures of scikit-image's astronaut at ``--size`` (H x W, RGB), each with
its own noise, blurred by three 21 x 21 disk PSFs (r = 6 / 8 / 10 px); defaults (50 + 50 iterations,
unknown boundaries). Measured in the same run, per image:

- numpy: focalsweep.solve.reference (the same algorithm in numpy + scipy.fft, float32, 2 workers),
  prepare + solve per image (it has no state to keep, so ``--reference-images`` of them are timed);
- plain loop: ``deconvolve`` per image in one process (a fresh engine per image, kernels cached);
- warm batch: one ``Solver`` for every image (what ``focalsweep reconstruct`` now does);
- the FFT floor: only the transforms of those iterations, on the engine's buffers with its backend;
- through files: ``run_batch`` in one process, and on a LocalCluster of 1 and 2 worker processes
  (read, solve, write, log), so Dask's overhead is the 1-worker row against the one-process row.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from focalsweep import __version__
from focalsweep.io import write_image
from focalsweep.paths import write_text_atomic
from focalsweep.runtime.device import select_device
from focalsweep.solve import Solver, deconvolve
from focalsweep.solve import reference as ref
from focalsweep.solve.api import SolverParams
from focalsweep.solve.boundary import prepare
from focalsweep.workloads import disk, solve_workload

RADII = (6, 8, 10)


def captures(shape, n):
    out = []
    for k in range(n):
        cap, gt, _ = solve_workload(shape, radii=RADII, seed=k)
        out.append(cap)
    return out, gt


def psnr(a, b):
    return 10 * np.log10(1 / np.mean((np.clip(a, 0, 1) - b) ** 2))


def per_image(f, items):
    ts, last = [], None
    for x in items:
        t0 = time.perf_counter()
        last = f(x)
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), float(np.sum(ts)), last


def fft_floor(sol, iterations):
    """Seconds of only the transforms of *iterations* iterations, on the warm engine's own buffers
    with its FFT backend (what the solve cannot go below)."""
    sol.engine.transforms_only()
    ts = []
    for _ in range(40):
        t0 = time.perf_counter()
        sol.engine.transforms_only()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)) * iterations


def through_files(caps, psfs, dev, tmp: Path, dask: bool, rounds: int = 4):
    """Seconds per image of run_batch over files: one process, and LocalClusters of 1 and 2
    workers (two threads each), all warm, interleaved over *rounds* rounds, the order reversed
    every other round: {row: (median s/image, mean solve s, [this row / one process, per round])}.
    The per-round ratios are the overhead's measure: this shared machine's speed drifts by more
    than 5 % between minutes, and within a round both rows see the same minute."""
    import contextlib

    from focalsweep.batch.cluster import reconstruct_batch
    from focalsweep.batch.reconstruct import LOG_NAME, Solvers, run_batch
    from focalsweep.jsonl import read_records
    from focalsweep.psf.table import PSFTable
    from focalsweep.psf.tablefile import write_table
    from focalsweep.solve.api import SolverParams

    src = tmp / "caps"
    for k, c in enumerate(caps):
        write_image(src / f"c{k:03d}.tif", c, {"sensor": "synthetic"}, preview=False)
    table = tmp / "psf.h5"
    write_table(table, PSFTable(np.stack([np.stack([p, p]) for p in psfs]), np.array([1.5, np.inf]), "rgb",
                                {"design": "bench"}))
    kw = dict(psf_path=table, params={}, device_pattern=dev.info.label)
    solvers = Solvers(SolverParams().resolved(), dev, None)  # warm across calls, as every worker is
    runs = {"one process (run_batch)": lambda out: run_batch([src], out=out, solvers=solvers, **kw)}
    with contextlib.ExitStack() as stack:
        if dask:
            import distributed

            for n in (1, 2):
                lc = stack.enter_context(distributed.LocalCluster(
                    n_workers=n, threads_per_worker=2, processes=True, resources={"opencl": 1},
                    dashboard_address=None, silence_logs=40))
                cl = stack.enter_context(distributed.Client(lc))
                runs[f"LocalCluster, {n} worker(s)"] = lambda out, cl=cl: reconstruct_batch([src], out=out, client=cl, **kw)
        times: dict = {k: [] for k in runs}
        solve: dict = {k: [] for k in runs}
        for r in range(rounds + 1):  # round 0 warms every contender (kernels, engines on every worker)
            for k, f in (list(runs.items()) if r % 2 else list(runs.items())[::-1]):
                out = tmp / f"{r}-{abs(hash(k))}"
                t0 = time.perf_counter()
                f(out)
                if r:
                    times[k].append((time.perf_counter() - t0) / len(caps))
                    solve[k] += [rec["solve_s"] for rec in read_records(out / LOG_NAME)[0] if "solve_s" in rec]
    base = times["one process (run_batch)"]
    return {k: (float(np.median(v)), float(np.mean(solve[k])), [a / b for a, b in zip(v, base)])
            for k, v in times.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--size", default="600x512")
    ap.add_argument("--captures", type=int, default=12)
    ap.add_argument("--reference-images", type=int, default=3)
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument("--rounds", type=int, default=4, help="interleaved rounds of the through-files rows")
    ap.add_argument("--psf-only", action="store_true", help="only the PSF table: one process against a 2-worker "
                                                            "LocalCluster (written to batch-psf-*.md)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args(argv)
    H, W = (int(v) for v in args.size.split("x"))
    workers = min(2, len(os.sched_getaffinity(0)))
    dev = select_device(args.device)
    print(f"device: {dev.describe()}")
    if args.psf_only:
        return psf_table(args, argv, dev)
    caps, gt = captures((H, W), args.captures)
    psfs = [disk(r, 21) for r in RADII]
    p = SolverParams().resolved()
    kw = dict(channel_axis=-1, device=dev)
    _, rep = deconvolve(caps[0], psfs, return_report=True, iterations_tv=1, iterations_cross=1, **kw)  # kernels, FFT
    print(f"FFT: {rep.fft}; padded {rep.padded_shape}")

    def numpy_solve(c):
        pp = prepare(np.moveaxis(c, -1, 0), np.stack(psfs), unknown=True)
        return np.moveaxis(ref.solve(pp, p, dtype=np.float32, workers=workers), 0, -1)

    sol = Solver(psfs, caps[0].shape, **kw)
    t_build = time.perf_counter()
    sol(caps[0])
    t_first = time.perf_counter() - t_build
    # interleaved image by image (numpy, plain loop, warm), so a slower minute slows all three alike
    ts = {"numpy": [], "loop": [], "warm": []}
    for c in caps[: args.reference_images]:
        for name, f in (("numpy", numpy_solve), ("loop", lambda c: deconvolve(c, psfs, **kw)), ("warm", sol)):
            t0 = time.perf_counter()
            out = f(c)
            ts[name].append(time.perf_counter() - t0)
            if name == "numpy":
                r_np = out
    t_np, t_loop = float(np.median(ts["numpy"])), float(np.median(ts["loop"]))
    t_warm_i = float(np.median(ts["warm"]))
    print(f"interleaved over {args.reference_images} images: numpy {t_np:.2f} s, plain loop {t_loop:.2f} s, "
          f"warm {t_warm_i:.2f} s per image")
    t_warm, t_sum, r_warm = per_image(sol, caps)
    print(f"warm batch of {len(caps)}: {t_warm:.2f} s/image (first image {t_first:.2f} s with the engine build)")
    floor = fft_floor(sol, sol.iterations)
    print(f"FFT floor: {floor:.2f} s/image")
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        rows = through_files(caps, psfs, dev, Path(tmp), dask=not args.no_dask, rounds=args.rounds)
    for k, (v, sv, ratios) in rows.items():
        print(f"{k}: {v:.2f} s/image (the solve alone {sv:.2f} s); per round / one process: "
              + " ".join(f"{x:.3f}" for x in ratios))
    write_report(args, argv, dev, (H, W), rep, t_np, t_loop, t_warm_i, t_warm, t_first, floor, rows,
                 psnr(r_np, gt), psnr(r_warm, gt))


def write_report(args, argv, dev, shape, rep, t_np, t_loop, t_warm_i, t_warm, t_first, floor, rows, p_np, p_ours):
    tag = dev.info.file_tag
    args.out.mkdir(parents=True, exist_ok=True)
    md = args.out / f"batch-{shape[0]}x{shape[1]}-{tag}.md"
    L = [f"# Batch reconstruction, {shape[0]}×{shape[1]} RGB — {dev.info.device_name}", "",
         f"- date {_dt.date.today()}; focalsweep {__version__}; python {platform.python_version()}; "
         f"numpy {np.__version__}; {len(os.sched_getaffinity(0))} cores",
         f"- device: {dev.describe()}", f"- FFT: {rep.fft}; padded grid {rep.padded_shape}",
         f"- workload: {args.captures} captures (astronaut, own noise each), 21×21 disk PSFs r = 6/8/10 px, "
         "defaults: 50 + 50 iterations, unknown boundaries",
         f"- command: `python bench/batch.py {' '.join(argv if argv is not None else sys.argv[1:])}`", "",
         f"The first three rows are interleaved image by image over {args.reference_images} images (medians).", "",
         "| per image | seconds | numpy reference / this |", "|---|---|---|",
         f"| numpy/scipy.fft reference (float32, 2 workers) | {t_np:.2f} | 1.00× |",
         f"| plain loop of `deconvolve` | {t_loop:.2f} | {t_np / t_loop:.2f}× |",
         f"| warm `Solver` | {t_warm_i:.2f} | {t_np / t_warm_i:.2f}× |",
         f"| warm batch, all {args.captures} images (not interleaved) | {t_warm:.2f} | {t_np / t_warm:.2f}× |",
         f"| FFT floor (only the transforms of those iterations, same buffers and backend) | {floor:.2f} | "
         f"{t_np / floor:.2f}× |"]
    for k, (v, sv, _) in rows.items():
        L.append(f"| through files: {k} (the solve alone, from the run log: {sv:.2f} s) | {v:.2f} | {t_np / v:.2f}× |")
    L += ["", f"First image of the warm batch, with the engine build: {t_first:.2f} s. "
          f"PSNR: ours {p_ours:.3f} dB, numpy {p_np:.3f} dB (the last image, against the ground truth)."]
    if "LocalCluster, 1 worker(s)" in rows:
        (_, one_s, _), (_, d1_s, ratios) = rows["one process (run_batch)"], rows["LocalCluster, 1 worker(s)"]
        L.append(f"Dask's overhead at equal worker count (1 worker against one process, both through files, "
                 f"{len(ratios)} interleaved rounds, the order reversed every other round): median of the per-round "
                 f"ratios {(np.median(ratios) - 1) * 100:+.1f} % per image (rounds: "
                 + ", ".join(f"{(x - 1) * 100:+.1f} %" for x in ratios)
                 + f"); the solve itself inside the worker {(d1_s / one_s - 1) * 100:+.1f} % (means).")
    write_text_atomic(md, "\n".join(L) + "\n")
    print(f"wrote {md}")


def psf_table(args, argv, dev):
    """A novem-focal 2D table (3 channels x 5 depths, 64 px, the default preset) computed in one
    process and as wavelength groups on LocalClusters of 1 and 2 workers, entry cache off, warm."""
    import distributed

    from focalsweep.batch.cluster import psf_batch_on
    from focalsweep.optics.designs import novem_focal
    from focalsweep.psf.builder import TableBuilder
    from focalsweep.psf.optic import DOEOptic
    from focalsweep.psf.settings import preset
    from focalsweep.psf.spectrum import channel_spectra

    st = preset("default")
    depths = [1.5, 2.25, 3.0, 5.0, 9.0]

    def builder():
        return TableBuilder(DOEOptic(novem_focal()), spectra=channel_spectra("rgb", "narrowband", st.wavelength_samples),
                            sensor_range_mm=(50.75, 51.25), pitch_um=6.45, window_px=64, settings=st, device=dev, cache=False)

    b = builder()
    b.table(depths)  # warm: kernels, FFT and GEMM choices
    t0 = time.perf_counter()
    one = b.table(depths)
    rows = {"one process": time.perf_counter() - t0}
    err = {}
    for n in (1, 2):
        with distributed.LocalCluster(n_workers=n, threads_per_worker=2, processes=True, resources={"opencl": 1},
                                      dashboard_address=None, silence_logs=40) as lc, distributed.Client(lc) as cl:
            bc = builder()
            bc.table(depths, batch=psf_batch_on(bc, cl))  # warm every worker
            t0 = time.perf_counter()
            two = bc.table(depths, batch=psf_batch_on(bc, cl))
            rows[f"LocalCluster, {n} worker(s), {bc.last_stats['cluster_groups']} groups"] = time.perf_counter() - t0
            err[n] = float(np.abs(two.psf - one.psf).max() / one.psf.max())
    L = [f"# PSF table through a dask LocalCluster — {dev.info.device_name}", "",
         f"- date {_dt.date.today()}; device {dev.describe()}; {len(os.sched_getaffinity(0))} cores",
         f"- novem-focal, 2D path, 3 channels × {len(depths)} depths, 64 px, default preset, entry cache off, warm",
         f"- command: `python bench/batch.py {' '.join(argv if argv is not None else sys.argv[1:])}`", "",
         "| how | seconds | one process / this |", "|---|---|---|"]
    base = rows["one process"]
    for k, v in rows.items():
        L.append(f"| {k} | {v:.2f} | {base / v:.2f}× |")
    L += ["", "Largest difference from the one-process table (relative to its peak): "
          + ", ".join(f"{n} worker(s) {e:.1e}" for n, e in err.items()) + " (the groups' sums are added in group order)."]
    md = args.out / f"batch-psf-{dev.info.file_tag}.md"
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(md, "\n".join(L) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
