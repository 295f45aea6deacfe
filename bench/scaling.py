"""How the cost grows: image size, PSF table size and batch size, against numpy and the FFT floor.

    python bench/scaling.py [--device PATTERN] [--sizes 600x512,1024x1536,2048x3072,4096x6144]
                            [--iterations 10] [--repeats 3] [--boundary unknown|mirror]
                            [--batches 1,4,16] [--tables] [--out bench/results]

Image size: each point is measured in processes of their own (so each peak memory is that solve's):
ours (a warm ``Solver``: built, one solve to warm it, then ``--iterations`` + ``--iterations`` timed,
and the FFT floor: only the transforms of those iterations on the engine's own buffers and backend)
and the numpy/scipy.fft reference (focalsweep.solve.reference, float32, the same model and
iterations). The two alternate, ``--repeats`` times (once at 24 MP and above), so a slower minute of
this shared machine slows both; medians, and the spread as min-max. Memory: the peak resident set of
the solve (engine build included) less the resident set just before it (Python, numpy, the OpenCL
runtime, the float64 capture and truth), per RGB pixel; the peak itself is reported too. The numpy
reference is left out where the previous size's bytes per pixel say it would not fit in the memory
available. The growth exponent is the least-squares slope of log time per iteration on log pixels.

Batch size (``--batches``): ``focalsweep reconstruct`` on a folder of B 600x512 captures, the whole
process timed (start-up, table read, engine build, every image, writing), per image, against B
numpy reference solves per image.

Table size (``--tables``): the tri-focal (radial) and novem-focal (2D) tables at 64 px over
(depths x sweep samples x wavelengths), against the numpy float64 propagation per pair (bench/psf.py's
``numpy_psf``, sampled, times the pairs).

Results: bench/results/scaling-<device>.md and scaling-<device>.png (``-mirror`` added with
``--boundary mirror``).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RADII = (6, 8, 10)


def _status_bytes(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024  # kB
    raise RuntimeError(f"no {field} in /proc/self/status")


def _reset_peak() -> None:
    """Restart the peak resident set (VmHWM) from the current one (Linux >= 4.0: clear_refs 5)."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def _capture(shape, seed=0):
    """A synthetic RGB capture of *shape* (H, W): the workloads' test image resized to it, blurred
    per channel, with noise (focalsweep.workloads.solve_workload)."""
    from focalsweep.workloads import solve_workload

    cap, gt, psfs = solve_workload(shape, radii=RADII, seed=seed)
    return cap, gt, psfs


def child(args) -> dict:
    """One point, in this process: 'ours' or 'numpy'."""
    H, W = (int(v) for v in args.size.split("x"))
    n = args.iterations
    out: dict = {"size": args.size}
    if args.child == "ours":
        from focalsweep.runtime.device import select_device
        from focalsweep.solve import Solver

        dev = select_device(args.device)
        out["device"] = dev.describe()
    cap, gt, psfs = _capture((H, W))
    import gc

    gc.collect()
    base = _status_bytes("VmRSS")  # the interpreter, the runtime, the capture and its truth (float64)
    _reset_peak()
    if args.child == "ours":
        t0 = time.perf_counter()  # the first image with the engine build: kernels, FFT choice, buffers
        sol = Solver(psfs, cap.shape, channel_axis=-1, device=dev, iterations_tv=n, iterations_cross=n,
                     boundary=args.boundary)
        sol(cap)
        out["first_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        x = sol(cap)
        out["solve_s"] = time.perf_counter() - t0
        sol.engine.transforms_only()
        ts = []
        for _ in range(5 if H * W > 4e6 else 20):
            t0 = time.perf_counter()
            sol.engine.transforms_only()
            ts.append(time.perf_counter() - t0)
        out["floor_iter_s"] = float(np.median(ts))
        out["fft"] = sol.choice.describe()
        out["padded"] = list(sol.grid.plan.padded)
    else:
        from focalsweep.solve import reference as ref
        from focalsweep.solve.boundary import prepare
        from focalsweep.solve.params import SolverParams

        p = SolverParams(boundary=args.boundary).resolved()
        t0 = time.perf_counter()
        pp = prepare(np.moveaxis(cap, -1, 0), np.stack(psfs), unknown=args.boundary == "unknown")
        x = np.moveaxis(ref.solve(pp, p, dtype=np.float32, workers=min(2, len(os.sched_getaffinity(0))),
                                  iterations=(n, n)), 0, -1)
        out["solve_s"] = time.perf_counter() - t0
    out["iter_s"] = out["solve_s"] / (2 * n)
    out["peak_bytes"] = _status_bytes("VmHWM")
    out["base_bytes"] = base
    out["bytes_per_px"] = (out["peak_bytes"] - base) / (H * W)
    out["psnr"] = float(10 * np.log10(1 / np.mean((np.clip(x, 0, 1) - gt) ** 2)))
    return out


def run_child(kind: str, size: str, args) -> dict:
    cmd = [sys.executable, __file__, "--child", kind, "--size", size, "--iterations", str(args.iterations),
           "--boundary", args.boundary] + (["--device", args.device] if args.device else [])
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    if r.returncode:
        raise SystemExit(f"{kind} at {size} failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def spread(v) -> str:
    return f"{np.median(v):.3g} ({min(v):.3g}-{max(v):.3g})" if len(v) > 1 else f"{v[0]:.3g}"


def _available_bytes() -> int:
    with open("/proc/meminfo") as f:
        return next(int(x.split()[1]) * 1024 for x in f if x.startswith("MemAvailable:"))


def image_sizes(args) -> list[dict]:
    rows: list[dict] = []
    for size in args.sizes.split(","):
        H, W = (int(v) for v in size.split("x"))
        reps = 1 if H * W >= 24e6 else args.repeats
        runs: dict = {"ours": [], "numpy": []}
        kinds = ["ours", "numpy"]
        if rows and rows[-1]["numpy"]:
            need = max(x["peak_bytes"] / rows[-1]["pixels"] for x in rows[-1]["numpy"]) * H * W * 1.2
            if need > 0.9 * _available_bytes():
                print(f"{size} numpy: left out (about {need / 2**30:.1f} GiB needed, {_available_bytes() / 2**30:.1f} "
                      "GiB available)", flush=True)
                kinds = ["ours"]
        for r in range(reps):  # alternate, the order reversed every other repeat
            for kind in (kinds if r % 2 == 0 else kinds[::-1]):
                runs[kind].append(run_child(kind, size, args))
                o = runs[kind][-1]
                print(f"{size} {kind}: {o['iter_s'] * 1e3:.1f} ms/iteration, peak {o['peak_bytes'] / 2**30:.2f} GiB "
                      f"({o['bytes_per_px']:.0f} B/px)", flush=True)
        rows.append({"size": size, "pixels": H * W, "reps": reps, **{k: v for k, v in runs.items()}})
    return rows


def batches(args) -> list[dict]:
    """focalsweep reconstruct on B captures, whole process, per image; numpy reference per image."""
    from focalsweep.io import write_image
    from focalsweep.psf.table import PSFTable
    from focalsweep.psf.tablefile import write_table

    out = []
    H, W = 512, 600
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        caps = []
        for k in range(max(args.batch_list)):
            cap, _, psfs = _capture((H, W), seed=k)
            caps.append(cap)
        table = t / "psf.h5"
        write_table(table, PSFTable(np.stack([np.stack([p, p]) for p in psfs]), np.array([1.5, np.inf]), "rgb",
                                    {"design": "bench"}))
        ref_s = [run_child("numpy", f"{H}x{W}", argparse.Namespace(**{**vars(args), "iterations": 50}))["solve_s"]
                 for _ in range(2)]
        for B in args.batch_list:
            src = t / f"b{B}"
            for k in range(B):
                write_image(src / f"c{k:03d}.tif", caps[k], {"sensor": "synthetic"}, preview=False)
            ts = []
            for r in range(2):
                dst = t / f"o{B}-{r}"
                cmd = [sys.executable, "-m", "focalsweep", "reconstruct", str(src), "--psf", str(table), "--out", str(dst),
                       "--boundary", args.boundary, "--quiet"] + (["--device", args.device] if args.device else [])
                t0 = time.perf_counter()
                r_ = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
                ts.append(time.perf_counter() - t0)
                if r_.returncode:
                    raise SystemExit(f"reconstruct failed:\n{r_.stderr[-3000:]}")
            out.append({"B": B, "per_image": [x / B for x in ts], "total": ts, "numpy": ref_s})
            print(f"batch {B}: {np.median(ts) / B:.2f} s/image through the CLI, numpy {np.median(ref_s):.2f} s/image", flush=True)
    return out


def tables(dev) -> list[dict]:
    sys.path.insert(0, str(HERE))
    from psf import numpy_psf  # bench/psf.py's float64 reference

    from focalsweep.optics.designs import novem_focal, tri_focal
    from focalsweep.psf.builder import TableBuilder
    from focalsweep.psf.optic import DOEOptic
    from focalsweep.psf.sampling import pixel_nodes
    from focalsweep.psf.settings import PSFSettings
    from focalsweep.psf.spectrum import channel_spectra

    sweep = (50.75, 51.25)
    rows = []
    grids = [(1, 5, 1), (3, 5, 3), (5, 11, 3), (11, 21, 3), (11, 21, 9)]
    for name, design, method in (("tri-focal", tri_focal(), "radial"), ("novem-focal", novem_focal(), "2d")):
        optic = DOEOptic(design)
        st0 = PSFSettings(method=method, pupil_n=256, subsamples=2, sweep_samples=5, allow_coarse=True)
        t_ref = None
        if method == "2d":  # the numpy float64 per-pair reference at this sampling, mean of 2 pairs
            ts = []
            for lam, u, d in ((550.0, 3000.0, 51.0), (480.0, 1500.0, 50.8)):
                t0 = time.perf_counter()
                numpy_psf(optic, lam, u, d, 256, 2, 64, pixel_nodes(st0, optic.aperture_radius_mm, lam, d, 6.45), 6.45)
                ts.append(time.perf_counter() - t0)
            t_ref = float(np.mean(ts))
        for D, S, L in grids:
            st = PSFSettings(method=method, pupil_n=256, subsamples=2, sweep_samples=S, wavelength_samples=L,
                             broadband_samples=None, allow_coarse=True)
            depths = list(np.geomspace(1.5, 9.0, D)) if D > 1 else [3.0]
            b = TableBuilder(optic, spectra=channel_spectra("rgb", "narrowband", L), sensor_range_mm=sweep, pitch_um=6.45,
                             window_px=64, settings=st, device=dev, cache=False)
            b.table(depths[:1])  # warm: kernels, GEMM and FFT choices
            t0 = time.perf_counter()
            b.table(depths)
            t = time.perf_counter() - t0
            pairs = 3 * L * S * D
            rows.append({"lens": name, "method": method, "D": D, "S": S, "L": L, "pairs": pairs, "s": t,
                         "propagations": b.last_stats.get("propagations"), "ref_s": None if t_ref is None else t_ref * pairs})
            print(f"{name} {D}x{S}x{L}: {t:.2f} s, {rows[-1]['propagations']} propagations for {pairs} pairs", flush=True)
    return rows


def slope(x, y) -> float:
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def report(args, argv, dev, sizes, batch, tabs) -> None:
    from focalsweep import __version__
    from focalsweep.paths import write_text_atomic

    tag = dev.info.file_tag + ("" if args.boundary == "unknown" else f"-{args.boundary}")
    o0 = sizes[0]["ours"][0] if sizes else {}
    L = [f"# Cost growth — {dev.info.device_name}", "",
         f"- date {_dt.date.today()}; focalsweep {__version__}; python {platform.python_version()}; numpy {np.__version__}; "
         f"{len(os.sched_getaffinity(0))} cores",
         f"- device: {dev.describe()}",
         f"- command: `python bench/scaling.py {' '.join(argv if argv is not None else sys.argv[1:])}`"]
    if sizes:
        L += [f"- FFT: {o0.get('fft')}; boundary {args.boundary}; {args.iterations} + {args.iterations} iterations timed "
              "on a warm Solver; numpy: focalsweep.solve.reference (float32, scipy.fft, 2 workers), same model and "
              "iterations; each in a process of its own, alternating; medians (min-max)", "",
              "## Image size", "",
              "| image | repeats | ours ms/iter | numpy ms/iter | numpy / ours | FFT floor ms/iter | floor / ours | "
              "ours ms/iter/MP | first image − warm image, s | peak GiB ours | B per RGB px ours | peak GiB numpy | B/px numpy | "
              "PSNR ours / numpy |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in sizes:
            o, n = r["ours"], r["numpy"]
            it = [x["iter_s"] * 1e3 for x in o]
            fl = [x["floor_iter_s"] * 1e3 for x in o]
            if n:
                itn = [x["iter_s"] * 1e3 for x in n]
                num = (f"{spread(itn)} | {np.median(itn) / np.median(it):.2f}×", f"{max(x['peak_bytes'] for x in n) / 2**30:.2f} | "
                       f"{np.median([x['bytes_per_px'] for x in n]):.0f}", f"{n[0]['psnr']:.2f}")
            else:
                num = ("not run (would not fit) | –", "– | –", "–")
            L.append(f"| {r['size']} ({r['pixels'] / 1e6:.2f} MP) | {r['reps']} | {spread(it)} | {num[0]} | {spread(fl)} | "
                     f"{np.median(fl) / np.median(it) * 100:.0f} % | {np.median(it) / (r['pixels'] / 1e6):.1f} | "
                     f"{spread([x['first_s'] - x['solve_s'] for x in o])} | "
                     f"{max(x['peak_bytes'] for x in o) / 2**30:.2f} | {np.median([x['bytes_per_px'] for x in o]):.0f} | "
                     f"{num[1]} | {o[0]['psnr']:.2f} / {num[2]} |")
        px = [r["pixels"] for r in sizes]
        if len(px) > 1:
            e_o = slope(px, [np.median([x["iter_s"] for x in r["ours"]]) for r in sizes])
            pn = [r for r in sizes if r["numpy"]]
            e_n = slope([r["pixels"] for r in pn], [np.median([x["iter_s"] for x in r["numpy"]]) for r in pn]) \
                if len(pn) > 1 else float("nan")
            e_f = slope(px, [np.median([x["floor_iter_s"] for x in r["ours"]]) for r in sizes])
            L += ["", f"Growth exponent of time per iteration in pixels (least squares, log-log): ours {e_o:.2f}, "
                  f"numpy {e_n:.2f} (over the sizes it ran at), FFT floor {e_f:.2f}. First solve of a fresh engine "
                  "(build, kernels, FFT choice) "
                  f"at {sizes[0]['size']}: {np.median([x['first_s'] for x in sizes[0]['ours']]):.2f} s against "
                  f"{np.median([x['solve_s'] for x in sizes[0]['ours']]):.2f} s warm ({args.iterations} + {args.iterations})."]
    if batch:
        L += ["", "## Batch size (600×512, `focalsweep reconstruct`, whole process, 50 + 50 iterations)", "",
              "| captures | s per image through the CLI (2 runs) | numpy s per image | numpy / CLI |", "|---|---|---|---|"]
        for b in batch:
            L.append(f"| {b['B']} | {spread(b['per_image'])} | {spread(b['numpy'])} | "
                     f"{np.median(b['numpy']) / np.median(b['per_image']):.2f}× |")
        if len(batch) > 1:
            lo, hi = batch[0], batch[-1]
            steady = (np.median(hi["total"]) - np.median(lo["total"])) / (hi["B"] - lo["B"])
            L += ["", f"Steady cost per image (the slope between {lo['B']} and {hi['B']} captures): {steady:.2f} s; a process's "
                  f"fixed cost (start-up, table, engine; the intercept): {np.median(lo['total']) - lo['B'] * steady:.2f} s."]
    if tabs:
        L += ["", "## PSF table size (64 px, pupil 256² × 2², 3 narrowband channels; warm; entry cache off)", "",
              "| lens (path) | depths × sweep × λ | pairs | propagations | seconds | numpy float64 per pair × pairs | ratio |",
              "|---|---|---|---|---|---|---|"]
        for t in tabs:
            ref = f"{t['ref_s']:.0f} s" if t["ref_s"] else "–"
            ratio = f"{t['ref_s'] / t['s']:.0f}×" if t["ref_s"] else "–"
            L.append(f"| {t['lens']} ({t['method']}) | {t['D']} × {t['S']} × {t['L']} | {t['pairs']} | {t['propagations']} | "
                     f"{t['s']:.2f} | {ref} | {ratio} |")
        for lens in sorted({t["lens"] for t in tabs}):
            rr = [t for t in tabs if t["lens"] == lens]
            L.append(f"\n{lens}: growth exponent of seconds in pairs {slope([t['pairs'] for t in rr], [t['s'] for t in rr]):.2f}.")
    args.out.mkdir(parents=True, exist_ok=True)
    md = args.out / f"scaling-{tag}.md"
    if sizes:
        L += ["", "Each point is a process of its own started after others (pyopencl's kernel binaries and the FFT "
              "choice are in their caches): 'first image − warm image' is what the first image of such a process "
              "costs beyond a warm one (the engine build, the kernels loaded, the FFT choice read)."]
        L += ["", f"![time and memory against image size](scaling-{tag}.png)"]
        plot(sizes, args.out / f"scaling-{tag}.png", dev.info.device_name)
    write_text_atomic(md, "\n".join(L) + "\n")
    print("\n".join(L))
    print(f"wrote {md}")


def plot(sizes, path, title) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mp = np.array([r["pixels"] / 1e6 for r in sizes])
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for key, label in (("iter_s", "ours"), ("floor_iter_s", "FFT floor")):
        a.loglog(mp, [np.median([x[key] for x in r["ours"]]) * 1e3 for r in sizes], "o-", label=label)
    pn = [r for r in sizes if r["numpy"]]
    a.loglog([r["pixels"] / 1e6 for r in pn], [np.median([x["iter_s"] for x in r["numpy"]]) * 1e3 for r in pn], "s--",
             label="numpy reference")
    a.set(xlabel="image (MP, RGB)", ylabel="ms per iteration", title="time per iteration")
    a.legend()
    for kind, m in (("ours", "o-"), ("numpy", "s--")):
        rr = [r for r in sizes if r[kind]]
        b.semilogx([r["pixels"] / 1e6 for r in rr], [np.median([x["bytes_per_px"] for x in r[kind]]) for r in rr], m, label=kind)
    b.axhline(120, color="grey", lw=0.8, ls=":", label="120 B/px")
    b.set(xlabel="image (MP, RGB)", ylabel="peak bytes per RGB pixel", title="memory")
    b.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--sizes", default="600x512,1024x1536,2048x3072,4096x6144")
    ap.add_argument("--iterations", type=int, default=10, help="TV and cross-channel iterations timed per point")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--boundary", default="unknown", choices=("unknown", "mirror"))
    ap.add_argument("--batches", default="1,4,16", help="batch sizes through the CLI ('' for none)")
    ap.add_argument("--tables", action="store_true", help="also the PSF table sizes")
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--child", choices=("ours", "numpy"), help=argparse.SUPPRESS)
    ap.add_argument("--size", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args)))
        return
    from focalsweep.runtime.device import select_device

    dev = select_device(args.device)
    print(f"device: {dev.describe()}", flush=True)
    args.batch_list = [int(b) for b in args.batches.split(",") if b]
    sizes = image_sizes(args) if args.sizes else []
    batch = batches(args) if args.batch_list else []
    tabs = tables(dev) if args.tables else []
    report(args, argv, dev, sizes, batch, tabs)


if __name__ == "__main__":
    main()
