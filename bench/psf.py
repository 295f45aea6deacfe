"""PSF engine benchmark: cost per PSF and per table against a numpy reference of the same
physics, measured in the same run, and what each accuracy knob costs in time.

    python bench/psf.py [--device PATTERN] [--quick] [--full] [--peers] [--out bench/results]

``--peers`` (``--peers-only``: only that) runs the four workloads of the 2D path against hcipy
(``pip install hcipy``, the ``bench`` extra) and a numpy complex64 matrix DFT in the same run: an
ideal f/6.25 50 mm lens, pupil N^2 point-sampled, onto a window at 6.45 um with 3 Gauss-Legendre
nodes per pixel side (every contender computes the field at the same nodes and sums the same
weights, so all agree to float32 rounding), pupil synthesis included, medians of interleaved runs.

``--full`` adds the issue's full novem-focal table (3 channels, broadband 31 wavelengths, 21 sweep
samples, 11 depths, 256 px at 6.45 um; about 4 minutes on 2 cores) beside the numpy reference of
the same physics, timed on a sample of its (wavelength, depth, sensor position) PSFs and scaled
to the table's count (running all 21483 would take hours).

Reference: the same 2D model in plain numpy float64 (pupil sub-sampled and averaged with numpy,
matrix DFT with numpy BLAS, intensity and binning), i.e. the code a user would write. Errors in
the accuracy table are relative L2 distances to the ``high`` preset's PSF of the same entry.
"""

from __future__ import annotations

import focalsweep  # first: it sets OpenBLAS's thread timeout before numpy loads OpenBLAS

# isort: split
import argparse
import datetime as _dt
import platform
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from focalsweep import __version__
from focalsweep.optics.designs import novem_focal, tri_focal
from focalsweep.paths import save_figure, write_text_atomic
from focalsweep.psf.builder import TableBuilder
from focalsweep.psf.engine import PSFEngine
from focalsweep.psf.optic import DOEOptic
from focalsweep.psf.quadrature import per_pair_grid
from focalsweep.psf.reference import numpy_psf
from focalsweep.psf.settings import PRESETS, PSFSettings
from focalsweep.psf.spectrum import ChannelSpectrum, channel_spectra
from focalsweep.runtime.device import select_device
from focalsweep.timing import timed

SWEEP = (50.75, 51.25)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--quick", action="store_true", help="smaller tables (for a smoke run)")
    ap.add_argument("--full", action="store_true", help="also the full-size novem-focal table")
    ap.add_argument("--full-only", action="store_true", help="only the full-size table (written to psf-full-*.md)")
    ap.add_argument("--peers", action="store_true", help="also the 2D path against hcipy and a numpy MFT")
    ap.add_argument("--peers-only", action="store_true", help="only that (written to psf-peers-*.md)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args(argv)
    dev = select_device(args.device)
    print(f"device: {dev.describe()}")
    print(f"host BLAS: {focalsweep.BLAS_THREAD_TIMEOUT}")
    tag = dev.info.file_tag
    for flag, section, name, title in ((args.full_only, full_table, "full", "full table"),
                                       (args.peers_only, peers, "peers", "against its peers")):
        if flag:  # one section alone, in its own file
            L = section(dev)
            args.out.mkdir(parents=True, exist_ok=True)
            path = args.out / f"psf-{name}-{tag}.md"
            write_text_atomic(path, "\n".join([f"# PSF engine, {title} — {dev.info.device_name}", "",
                                                f"- date {_dt.date.today()}; focalsweep {__version__}; numpy {np.__version__}",
                                                f"- device: {dev.describe()}", f"- host BLAS: {focalsweep.BLAS_THREAD_TIMEOUT}",
                                                f"- command: `python bench/psf.py --{name}-only"
                                                + (f" --device {args.device}`" if args.device else "`")] + L)
                              + "\n")
            print(f"wrote {path}")
            return
    L = peers(dev) if args.peers else []
    mono = ChannelSpectrum("g", (550.0,), (1.0,))
    novem = DOEOptic(novem_focal())
    tri = DOEOptic(tri_focal())

    # -- one PSF (one wavelength, one sensor position), 2D path vs numpy ------------------------
    L += ["## One PSF: one wavelength, one sensor position, 64 px window at 6.45 µm", "",
          "| optic | path | pupil | ours [s] | numpy float64 [s] | ratio | rel. L2 difference |", "|---|---|---|---|---|---|---|"]
    for N in (512, 1024):
        st = PSFSettings(method="2d", pupil_n=N, subsamples=4, sweep_samples=1)  # pixel nodes: automatic
        eng = PSFEngine(novem, settings=st, device=dev)
        eng.entry(mono, 2000.0 / 1e3, 51.0, pitch_um=6.45, window_px=64)  # pupil synthesis + builds, excluded
        e, t_ours = timed(lambda: eng.entry(mono, 2.0, 51.0, pitch_um=6.45, window_px=64), 3)
        nodes = eng.nodes_per_pixel(per_pair_grid([mono], [2.0], 51.0, st, novem.aperture_radius_mm), 6.45)
        ref, t_ref = timed(lambda: numpy_psf(novem, 550.0, 2000.0, 51.0, N, 4, 64, nodes, 6.45))
        _, t_pupil = timed(lambda: PSFEngine(novem, settings=st, device=dev).pupil(550.0, 51.0))
        rel = np.linalg.norm(e.psf - ref) / np.linalg.norm(ref)
        L.append(f"| novem-focal | 2d (pupil shared) | {N}² × 4² | {t_ours:.3f} | {t_ref:.3f} | {t_ref / t_ours:.1f}× | {rel:.2e} |")
        L.append(f"| novem-focal | 2d (incl. pupil synthesis) | {N}² × 4² | {t_ours + t_pupil:.3f} | {t_ref:.3f} | "
                 f"{t_ref / (t_ours + t_pupil):.1f}× | |")
        print(L[-2], "\n", L[-1])
    st = PSFSettings(method="radial", oversample=3, sweep_samples=1)
    eng = PSFEngine(tri, settings=st)
    eng.entry(mono, 2.0, 51.0, pitch_um=6.45, window_px=64)
    e, t_rad = timed(lambda: eng.entry(mono, 3.0, 51.0, pitch_um=6.45, window_px=64), 3)
    ref, t_ref = timed(lambda: numpy_psf(tri, 550.0, 3000.0, 51.0, 1024, 4, 64, 6, 6.45))
    rel = np.linalg.norm(e.psf - ref) / np.linalg.norm(ref)
    L.append(f"| tri-focal | radial | 2000 annuli | {t_rad:.3f} | {t_ref:.3f} (2D, 1024²) | {t_ref / t_rad:.0f}× | {rel:.2e} |")
    print(L[-1])

    # -- tables ----------------------------------------------------------------------------------
    depths = [1.5, 2.25, 3.0, 4.5, 9.0] if args.quick else list(np.round(1 / np.linspace(1 / 1.5, 1 / 9, 11), 4))
    L += ["", f"## Tables (3 channels × {len(depths)} depths, 64 px, default preset, entry cache off)", "",
          "| optic | path | seconds | per entry [s] |", "|---|---|---|---|"]
    for optic in (tri, novem):
        sp = channel_spectra("rgb", "narrowband", PRESETS["default"].wavelength_samples)
        b = TableBuilder(optic, spectra=sp, sensor_range_mm=SWEEP, pitch_um=6.45, window_px=64, settings=PRESETS["default"],
                         device=dev, cache=False)
        _, t = timed(lambda: b.table(depths))
        L.append(f"| {optic.name} | {b.engine.method} | {t:.1f} | {t / (3 * len(depths)):.2f} |")
        print(L[-1])
        if b.last_stats:
            st = b.last_stats
            L.append(f"| | ({st['propagations']} propagations over {st['wavelengths']} wavelengths, spectrum "
                     f"{'folded' if st.get('folded') else 'as lines'}; {st['pairs_unshared']} per pair with the spectrum as lines) | | |")

    if args.full:
        L += full_table(dev)

    # -- accuracy against time --------------------------------------------------------------------
    sp = channel_spectra("g", "narrowband", 9)[0]
    L += ["", "## What accuracy costs in time (one green entry at 3 m, 0.5 mm sweep, 64 px)", "",
          "Error: relative L2 distance to the `high` preset's PSF of the same entry (same path).", "",
          "| optic | setting | seconds | error |", "|---|---|---|---|"]
    rows = []
    for optic, knobs in ((tri, {"radial_annuli": (500, 1000, 2000), "subsamples": (1, 2, 4),
                                "wavelength_samples": (1, 3, 5, 9), "fold_spectrum": (False,), "sweep_factor": (0.5, 1.0, 2.0),
                                "psi_step": (0.0, 0.4, 1.0, 1.5, 2.0)}),
                         (novem, {"pupil_n": (256, 512, 1024), "subsamples": (1, 2, 4), "wavelength_samples": (1, 3, 5),
                                  "fold_spectrum": (False,),
                                  "oversample": (2, 3, 4, 6), "tolerance": (3e-2, 3e-3, 3e-4),
                                  "psi_step": (0.0, 0.4, 1.0, 1.5, 2.0)})):
        hi = replace(PRESETS["high"], pupil_n=1024 if args.quick else PRESETS["high"].pupil_n)
        if optic is novem and args.quick:
            hi = replace(hi, wavelength_samples=5, sweep_factor=2.0)
        ref = PSFEngine(optic, settings=hi, device=dev).entry(sp_for(sp, hi), 3.0, SWEEP, pitch_um=6.45, window_px=64).psf
        trials = [(f"preset {n}", PRESETS[n]) for n in ("fast", "default")]
        trials += [("share = False (one exact propagation per pair; the spectrum as its 3 samples' lines)",
                    replace(PRESETS["default"], share=False))]
        trials += [("the default before 2026-12-18 (5 lines, unfolded)", replace(PRESETS["default"], fold_spectrum=False,
                                                                                  wavelength_samples=5))]
        # allow_coarse: these rows measure what a coarse knob costs in accuracy, so none is refused
        trials += [(f"{k} = {v}", replace(PRESETS["default"], allow_coarse=True, **{k: v})) for k, vals in knobs.items() for v in vals]
        for label, st in trials:
            e, t = timed(lambda: PSFEngine(optic, settings=st, device=dev).entry(sp_for(sp, st), 3.0, SWEEP, pitch_um=6.45, window_px=64))
            err = np.linalg.norm(e.psf - ref) / np.linalg.norm(ref)
            rows.append((optic.name, label, t, err))
            L.append(f"| {optic.name} | {label} | {t:.2f} | {err:.2e} |")
            print(L[-1])
    plot(rows, args.out)
    head = [
        f"# PSF engine — {dev.info.device_name}", "",
        f"- date {_dt.date.today()}; focalsweep {__version__}; python {platform.python_version()}; numpy {np.__version__}",
        f"- device: {dev.describe()}",
        f"- command: `python bench/psf.py {' '.join(argv if argv is not None else sys.argv[1:])}`",
        "- presets: " + "; ".join(f"{n}: {PRESETS[n].as_dict()}" for n in PRESETS), "",
    ]
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"psf-{tag}.md"
    write_text_atomic(path, "\n".join(head + L + ["", "![error against time](psf-accuracy.png)"]) + "\n")
    print(f"wrote {path}")


def full_table(dev) -> list[str]:
    """The issue's full novem-focal table on this device, and the numpy reference's cost for it."""
    from focalsweep.psf.ranges import parse_depths

    depths = parse_depths("1.5:9:11")
    sp = channel_spectra("rgb", "broadband", 31)
    out = []
    from focalsweep.psf.sampling import pixel_nodes

    # the default preset (pixel nodes per wavelength for its tolerance, the transform it allows), and
    # the same with psi_step = 0 (the psi nodes every sweep sample, the grid before 2026-12-25) in the
    # same run: its time is the reference, its table the one the default's error is measured against
    novem = DOEOptic(novem_focal())
    tables = {}
    for step in (0.0, PSFSettings().psi_step):
        st = PSFSettings(method="2d", pupil_n=1024, subsamples=4, oversample=0, sweep_samples=21, transform="auto",
                         psi_step=step)
        b = TableBuilder(novem, spectra=sp, sensor_range_mm=SWEEP, pitch_um=6.45, window_px=256, settings=st,
                         device=dev, cache=False)
        tab, t = timed(lambda: b.table(depths))
        tables[step] = (tab, t)
        s = b.last_stats
        used = sorted(set(b.engine.transforms_used.values()))
        err = ""
        if step:
            ref = tables[0.0][0]
            a, r = (x.psf * (1 - np.asarray(x.energy("energy_outside")))[..., None, None] for x in (tab, ref))
            e = np.sqrt(((a - r) ** 2).sum(axis=(-2, -1)) / (r**2).sum(axis=(-2, -1)))
            err = (f"{e.max() * 100:.4f} % (worst entry; r / g / b {' / '.join(f'{v * 100:.4f}' for v in e.max(axis=1))} %), "
                   f"{tables[0.0][1] / t:.2f}× faster")
        label = ": a node every sweep sample (the spacing before 2026-12-25, with this version's taps)" if not step else " (default)"
        out += [f"| psi_step {step:g}{label}, transform auto → "
                f"{'/'.join(used)} | {t:.0f} s ({s['propagations']} propagations, {t / s['propagations'] * 1e3:.0f} ms per "
                f"propagation, all included) | {err or 'reference'} |"]
        print(out[-1], flush=True)
    # numpy float64 reference of the same physics: per (wavelength, depth, sensor position), shared
    # wavelengths across channels counted once (what a careful numpy user would do), at the engine's
    # pixel nodes for that wavelength
    samples = [(sp[0].wavelengths_nm[i], depths[k], d) for i, k, d in ((3, 0, 50.8), (15, 5, 51.0), (27, 10, 51.2))]
    t_ref = float(np.mean([timed(lambda a=a: numpy_psf(novem, a[0], a[1] * 1e3, a[2], 1024, 4, 256,
                                                    pixel_nodes(st, novem.aperture_radius_mm, a[0], a[2], 6.45), 6.45))[1]
                           for a in samples]))
    n_ref = 31 * 21 * len(depths)
    t = tables[PSFSettings().psi_step][1]
    out += ["", f"numpy float64 reference: {t_ref:.2f} s × {n_ref} = {t_ref * n_ref / 60:.0f} min (extrapolated, mean of 3 "
            f"samples): {t_ref * n_ref / t:.0f}× the default's time."]
    print(out[-1], flush=True)
    return ["", "## The full novem-focal table (3 ch, broadband 31 λ, 21 sweep samples, 11 depths, 256² at 6.45 µm, "
            "pupil 1024² × 4²)", "", "Target on this CPU: ≤ 45 s (issue 31). Error: relative L2 per entry (each entry times the "
            "light inside its window) against the psi_step 0 table of the same run; the default preset's stated accuracy "
            "is 0.84 % (docs/accuracy.md).", "",
            "| table | time | error against psi_step 0 |", "|---|---|---|"] + out


PEER_WORKLOADS = (  # (label, wavelengths nm, pupil N, window px, sweep positions)
    ("1 λ, 1024² pupil → 256²", (550.0,), 1024, 256, 1),
    ("1 λ, 4096² pupil → 256²", (550.0,), 4096, 256, 1),
    ("9 λ (500–600 nm), 1024² → 256²", tuple(np.linspace(500.0, 600.0, 9)), 1024, 256, 1),
    ("21 sweep positions, 1024² → 128²", (550.0,), 1024, 128, 21),
)


def peer_psf(kind, lens, lams, N, M, ds, wd, u_mm, d_ref, OS=3, pitch_um=6.45):
    """The same physics as the engine's 2D path with hcipy or numpy: the pupil point-sampled (lens
    + the sensor sphere at d_ref, reduced mod 2 pi in float64), the residual defocus chirp, the
    matrix DFT onto the Gauss-Legendre nodes of every pixel (complex64), the weighted node sum."""
    import math

    from focalsweep.psf.propagate import chirp, pixel_rule

    R = lens.aperture_radius_mm
    xi = (np.arange(N) + 0.5) * (2 * R / N) - R
    X, Y = np.meshgrid(xi, xi)
    r2 = X * X + Y * Y
    sphere = r2 / (np.sqrt(r2 + d_ref**2) + d_ref)
    base = lens.lens_base(X, Y)
    g, om = pixel_rule(OS)
    xf = (((np.arange(M) - M // 2)[:, None] + 0.5 * g[None, :]) * pitch_um * 1e-3).ravel()
    out = np.zeros((M, M))
    for lam in lams:
        k = 2 * math.pi / (lam * 1e-6)
        t = np.where(r2 <= R * R, np.exp(1j * np.mod(lens.phase_from_base(base, lam) + k * sphere, 2 * math.pi)), 0)
        t = t.astype(np.complex64)
        for d, w in zip(ds, wd):
            c = chirp(xi, 1 / u_mm + 1 / d - 1 / d_ref, lam, np.complex64)
            if kind == "numpy":
                B = (np.exp(-1j * np.mod(2 * math.pi * np.outer(xi, xf) / (lam * 1e-6 * d), 2 * math.pi)) * c[:, None])
                B = B.astype(np.complex64)
                F = B.T @ (t @ B)
            else:
                import hcipy

                gi = hcipy.CartesianGrid(hcipy.SeparatedCoords([xi, xi]))
                uo = 2 * math.pi * xf / (lam * 1e-6 * d)
                go = hcipy.CartesianGrid(hcipy.SeparatedCoords([uo, uo]))
                mft = hcipy.MatrixFourierTransform(gi, go)
                F = np.asarray(mft.forward(hcipy.Field((t * np.outer(c, c)).ravel(), gi))).reshape(len(xf), len(xf))
            inten = (F.real**2 + F.imag**2).reshape(M, OS, M, OS)
            out += w / len(lams) / (lam * 1e-6 * d) ** 2 * np.einsum("iajb,a,b->ij", inten, om, om)
    return out / out.sum()


def peers(dev) -> list[str]:
    """The 2D path against hcipy and a numpy complex64 MFT on the issue's four workloads."""
    from focalsweep.psf.optic import IdealLens
    from focalsweep.psf.quadrature import sweep_positions
    from focalsweep.timing import interleaved

    try:
        import hcipy  # noqa: F401
    except ImportError:
        return ["", "## Against the peers", "", "hcipy is not installed (`pip install hcipy`): section skipped."]
    lens = IdealLens(50.0, 8.0)
    U, sweep = 3000.0, (50.75, 51.25)
    out = ["", "## The 2D path against its peers (ideal f/6.25 lens, 3 Gauss-Legendre nodes per pixel side, pupil synthesis "
           "included; medians of interleaved runs)", "",
           "| workload | ours, pupil 1² | ours, pupil 4² sub-samples | ours 4² / 1² | numpy complex64 MFT | hcipy MFT | "
           "best peer / ours | rel. L2 ours–numpy | rel. L2 hcipy–numpy |", "|---|---|---|---|---|---|---|---|---|"]
    for label, lams, N, M, n_d in PEER_WORKLOADS:
        ds, wd = sweep_positions(sweep, n_d) if n_d > 1 else (np.array([51.0]), np.array([1.0]))
        sp = ChannelSpectrum("g", lams, tuple([1.0 / len(lams)] * len(lams)))

        def ours(S):
            st = PSFSettings(method="2d", pupil_n=N, subsamples=S, oversample=3, allow_coarse=True, sweep_samples=n_d,
                             wavelength_samples=len(lams), fold_spectrum=False)
            # a new engine per call: its pupil and factors are built inside the timing, as the peers' are
            return lambda: PSFEngine(lens, settings=st, device=dev).entry(sp, U / 1e3, sweep if n_d > 1 else 51.0, pitch_um=6.45,
                                                                          window_px=M).psf

        d_ref = float(np.mean(ds))
        runs = {"ours1": ours(1), "ours4": ours(4),
                "numpy": lambda: peer_psf("numpy", lens, lams, N, M, ds, wd, U, d_ref),
                "hcipy": lambda: peer_psf("hcipy", lens, lams, N, M, ds, wd, U, d_ref)}
        res = {k: f() for k, f in runs.items()}
        st = interleaved(runs, 1 if N > 2048 else 3, warmup=False)
        t = {k: v["median_s"] for k, v in st.items()}
        rel = lambda a, b: float(np.linalg.norm(res[a] - res[b]) / np.linalg.norm(res[b]))  # noqa: E731
        best = min(t["numpy"], t["hcipy"])
        out.append(f"| {label} | {t['ours1']:.3f} s | {t['ours4']:.3f} s | {t['ours4'] / t['ours1']:.2f}× | {t['numpy']:.3f} s | "
                   f"{t['hcipy']:.3f} s | {best / t['ours1']:.2f}× | {rel('ours1', 'numpy'):.1e} | {rel('hcipy', 'numpy'):.1e} |")
        print(out[-1], flush=True)
    return out


def sp_for(spec, st):
    """The channel spectrum at the settings' number of wavelength samples."""
    return channel_spectra(spec.channel, "narrowband", st.wavelength_samples)[0]


def plot(rows, out: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for name, marker in (("tri-focal", "o"), ("novem-focal", "s")):
        pts = [(t, e, lab) for n, lab, t, e in rows if n == name]
        ax.scatter([p[0] for p in pts], [max(p[1], 1e-6) for p in pts], marker=marker, label=name)
        for t, e, lab in pts:
            ax.annotate(lab, (t, max(e, 1e-6)), fontsize=5, xytext=(2, 2), textcoords="offset points")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("seconds per entry")
    ax.set_ylabel("relative L2 error vs the high preset")
    ax.set_title("PSF engine: accuracy against time")
    ax.legend(fontsize=7)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    save_figure(fig, out / "psf-accuracy.png")
    plt.close(fig)


if __name__ == "__main__":
    main()
