"""Solver benchmark: focalsweep's OpenCL Eq. 4 + Eq. 5 against the numpy/scipy.fft reference.

    python bench/solve.py [--device PATTERN] [--size 1036x1384] [--repeat 3] [--out bench/results]

Workload (fixed, so runs compare across machines): scikit-image's astronaut resized to the GS3
sensor (1036 x 1384 RGB), blurred per channel by disks of radius 3 / 4 / 5 px (stand-ins for the
channel PSFs until the PSF engine lands) as a 'valid' linear convolution of a larger scene (so the
capture is not periodic), plus 0.5 % Gaussian noise. Default parameters (mu = 8000, gamma = 0.75).

Reference: focalsweep.solve.reference — the same algorithm in numpy + scipy.fft, float32,
2 FFT workers, on the same padded grid. Everything below is measured in the same run:
per-iteration time (ratio), the whole 50 + 50 solve (ratio, PSNR of both), the split of an
iteration between FFT and kernels, and PSNR against iterations / seconds / precision / boundary
model (the accuracy-versus-time table and a Pareto plot).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import platform
import sys
from pathlib import Path

import numpy as np

from focalsweep import __version__
from focalsweep.paths import save_figure, write_text_atomic
from focalsweep.runtime.device import select_device
from focalsweep.runtime.fft_choice import choose_backend
from focalsweep.solve import deconvolve
from focalsweep.solve import reference as ref
from focalsweep.solve.api import SolverParams, reference_table
from focalsweep.solve.boundary import prepare
from focalsweep.solve.engine import ADMMEngine
from focalsweep.timing import interleaved, measure, timed
from focalsweep.workloads import SOLVE_RADII, solve_workload


def workload(shape, seed=0):
    return solve_workload(shape, seed=seed)


def psnr(a, b):
    return 10 * np.log10(1 / np.mean((np.clip(a, 0, 1) - b) ** 2))


def reference_solve(cap, psfs, p: SolverParams, boundary: str, workers: int, iters=(50, 50), dtype=np.float32):
    """The reference, end to end (padding, Eq. 4, Eq. 5, crop), on the host FFT's padded grid."""
    pp = prepare(np.moveaxis(cap, -1, 0), np.stack(psfs), unknown=boundary == "unknown")
    out = ref.solve(pp, p, iterations=iters, dtype=dtype, workers=workers)
    kw = dict(mask=pp.mask, observed=pp.observed) if pp.mask is not None else {}
    return np.moveaxis(np.clip(out, 0, 1), 0, -1), (pp.b, pp.otf, kw, pp.plan)


def per_iteration(dev, backend, b, otf, kw, p, workers, repeat, n=5):
    """Median seconds per iteration (3 channels) for ours and the reference, interleaved."""
    C = b.shape[0]
    refs, _ = reference_table(C, "all")
    eng = ADMMEngine(dev, backend, b, refs, mask=kw.get("mask"))
    out = {}
    for phase, use_refs, gamma in (("eq4", False, 0.0), ("eq5", True, p.gamma)):
        eng.configure(otf, alpha=p.mu, rho=p.rho_tv, use_refs=use_refs)
        eng.run(1, beta=1, gamma=gamma, rho=p.rho_tv)  # warm-up (kernel build)
        r = refs if use_refs else np.full((C, 1), -1)
        t = interleaved({
            "theirs": lambda r=r, gamma=gamma: ref.admm(b, otf, r, alpha=p.mu, beta=1, gamma=gamma, rho=p.rho_tv, iterations=n,
                                                       dtype=np.float32, workers=workers, ref_images=b, **kw),
            "ours": lambda gamma=gamma: eng.run(n, beta=1, gamma=gamma, rho=p.rho_tv),
        }, repeat, warmup=False)
        out[phase] = (t["ours"]["median_s"] / n, t["theirs"]["median_s"] / n)
    # split of one Eq. 5 iteration: FFTs alone vs the whole step
    eng.configure(otf, alpha=p.mu, rho=p.rho_tv, use_refs=True)
    t_fft = measure(lambda: [eng.transforms_only() for _ in range(n)], repeat, warmup=False)[1]["median_s"] / n
    out["fft_share"] = t_fft
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--size", default="1036x1384")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--no-sweep", action="store_true", help="skip the accuracy-versus-time sweep")
    args = ap.parse_args(argv)
    H, W = (int(v) for v in args.size.split("x"))
    workers = min(2, len(os.sched_getaffinity(0)))
    dev = select_device(args.device)
    cap, gt, psfs = workload((H, W))
    p = SolverParams().resolved()
    print(f"device: {dev.describe()}")
    lines_iter, lines_full, sweep = [], [], []
    for boundary in ("mirror", "unknown"):
        # whole solve, 50 + 50, end to end
        (ref_img, (b, otf, kw, plan)), t_ref = timed(lambda: reference_solve(cap, psfs, p, boundary, workers))
        deconvolve(cap[:64, :64], psfs, channel_axis=-1, device=dev, boundary=boundary,
                   iterations_tv=1, iterations_cross=1)  # warm-up: kernel builds, FFT choice
        (ours, rep), t_ours = timed(lambda: deconvolve(cap, psfs, channel_axis=-1, device=dev, boundary=boundary,
                                                       return_report=True))
        p_ref, p_ours = psnr(ref_img, gt), psnr(ours, gt)
        lines_full.append((boundary, t_ours, t_ref, p_ours, p_ref, rep.fft, plan.padded))
        print(f"[{boundary}] 50+50 RGB {H}x{W}: ours {t_ours:.2f} s ({p_ours:.3f} dB), reference {t_ref:.2f} s "
              f"({p_ref:.3f} dB): {t_ref / t_ours:.2f}x; FFT {rep.fft}")
        choice = choose_backend(dev, (3,) + plan.padded, dev.real_dtype, pad=False)
        pi = per_iteration(dev, choice.backend, b, otf, kw, p, workers, args.repeat)
        lines_iter.append((boundary, pi))
        for ph in ("eq4", "eq5"):
            o, r = pi[ph]
            print(f"[{boundary}] {ph} per iteration (3 channels): ours {o * 1e3:.1f} ms, reference {r * 1e3:.1f} ms: {r / o:.2f}x")
        print(f"[{boundary}] FFTs of one iteration: {pi['fft_share'] * 1e3:.1f} ms of {pi['eq5'][0] * 1e3:.1f} ms")
        if args.no_sweep:
            continue
        for it in (10, 25, 50, 100, 200):
            o, t = timed(lambda: deconvolve(cap, psfs, channel_axis=-1, device=dev, boundary=boundary, iterations_tv=it,
                                            iterations_cross=it))
            sweep.append((boundary, "float32", f"{it}+{it}", None, t, psnr(o, gt)))
        for tol in (1e-2, 3e-3, 1e-3):
            (o, rep), t = timed(lambda: deconvolve(cap, psfs, channel_axis=-1, device=dev, boundary=boundary,
                                                   iterations_tv=200, iterations_cross=200, tol=tol, return_report=True))
            sweep.append((boundary, "float32", f"tol {tol:g} ({rep.iterations} it)", tol, t, psnr(o, gt)))
    if not args.no_sweep and dev.info.fp64:
        d64 = select_device(args.device, precision="float64")
        deconvolve(cap[:64, :64], psfs, channel_axis=-1, device=d64, iterations_tv=1, iterations_cross=1)
        o, t = timed(lambda: deconvolve(cap, psfs, channel_axis=-1, device=d64))
        sweep.append(("unknown", "float64", "50+50", None, t, psnr(o, gt)))
    write_report(args, dev, (H, W), lines_full, lines_iter, sweep, argv)


def write_report(args, dev, shape, full, iters, sweep, argv):
    tag = dev.info.file_tag
    args.out.mkdir(parents=True, exist_ok=True)
    md = args.out / f"solve-{tag}.md"
    L = [
        f"# Solver: focalsweep (OpenCL) vs the numpy/scipy.fft reference — {dev.info.device_name}",
        "",
        f"- date {_dt.date.today()}; focalsweep {__version__}; python {platform.python_version()}; numpy {np.__version__}",
        f"- device: {dev.describe()}",
        f"- workload: astronaut resized to {shape[0]}×{shape[1]} RGB, disk PSFs r = {'/'.join(map(str, SOLVE_RADII))} px, valid-mode blur, "
        "σ = 0.005 (focalsweep.workloads, as `focalsweep bench`); mu 8000, gamma 0.75",
        "- reference: focalsweep.solve.reference, float32, scipy.fft with 2 workers, same padded grid",
        f"- command: `python bench/solve.py {' '.join(argv if argv is not None else sys.argv[1:])}`",
        "",
        "## Whole solve, Eq. 4 + Eq. 5 at 50 + 50 iterations (3 channels, end to end)",
        "",
        "| boundary | ours [s] | reference [s] | speed-up | PSNR ours [dB] | PSNR reference [dB] | padded grid | FFT |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for b, to, tr, po, pr, fftd, pad in full:
        L.append(f"| {b} | {to:.2f} | {tr:.2f} | {tr / to:.2f}× | {po:.3f} | {pr:.3f} | {pad[0]}×{pad[1]} | {fftd} |")
    L += ["", "## Per iteration (all 3 channels)", "",
          "| boundary | step | ours [ms] | reference [ms] | speed-up | FFTs in ours [ms] |", "|---|---|---|---|---|---|"]
    for b, pi in iters:
        for ph in ("eq4", "eq5"):
            o, r = pi[ph]
            L.append(f"| {b} | {ph} | {o * 1e3:.1f} | {r * 1e3:.1f} | {r / o:.2f}× | {pi['fft_share'] * 1e3:.1f} |")
    if sweep:
        L += ["", "## What accuracy costs in time", "",
              "PSNR against the ground truth (the reference's PSNR at 50 + 50 is in the first table).", "",
              "| boundary | precision | iterations (Eq. 4 + Eq. 5) | seconds | PSNR [dB] |", "|---|---|---|---|---|"]
        for b, prec, it, _, t, ps in sweep:
            L.append(f"| {b} | {prec} | {it} | {t:.2f} | {ps:.3f} |")
        plot(sweep, args.out / f"solve-{tag}.png")
        L += ["", f"![PSNR against seconds](solve-{tag}.png)"]
    write_text_atomic(md, "\n".join(L) + "\n")
    print(f"wrote {md}")


def plot(sweep, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for b in ("mirror", "unknown"):
        pts = [(t, ps, it) for bb, prec, it, tol, t, ps in sweep if bb == b and prec == "float32" and tol is None]
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=f"{b} boundary (iterations)")
        for t, ps, it in pts:
            ax.annotate(it, (t, ps), fontsize=6, xytext=(3, -8), textcoords="offset points")
        tl = [(t, ps) for bb, prec, it, tol, t, ps in sweep if bb == b and tol is not None]
        ax.plot([p[0] for p in tl], [p[1] for p in tl], "x", label=f"{b}, tolerance stops")
    f64 = [(t, ps) for bb, prec, it, tol, t, ps in sweep if prec == "float64"]
    if f64:
        ax.plot(*zip(*f64), "s", label="float64, 50+50")
    ax.set_xlabel("seconds (whole RGB solve)")
    ax.set_ylabel("PSNR [dB]")
    ax.set_title("Solver: accuracy against time")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


if __name__ == "__main__":
    main()
