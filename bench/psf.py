"""PSF engine benchmark: cost per PSF and per table against a numpy reference of the same
physics, measured in the same run, and what each accuracy knob costs in time.

    python bench/psf.py [--device PATTERN] [--quick] [--full] [--out bench/results]

``--full`` adds the issue's full novem-focal table (3 channels, broadband 31 wavelengths, 21 sweep
samples, 11 depths, 256 px at 6.45 um; about 4 minutes on 2 cores) beside the numpy reference of
the same physics, timed on a sample of its (wavelength, depth, sensor position) PSFs and scaled
to the table's count (running all 21483 would take hours).

Reference: the same 2D model in plain numpy float64 (pupil sub-sampled and averaged with numpy,
matrix DFT with numpy BLAS, intensity and binning), i.e. the code a user would write. Errors in
the accuracy table are relative L2 distances to the ``high`` preset's PSF of the same entry.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import platform
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from focalsweep import __version__
from focalsweep.device import select_device
from focalsweep.optics.doe import novem_focal, tri_focal
from focalsweep.paths import save_figure, write_text_atomic
from focalsweep.psf.builder import TableBuilder
from focalsweep.psf.engine import PSFEngine
from focalsweep.psf.optic import DOEOptic
from focalsweep.psf.quadrature import per_pair_grid
from focalsweep.psf.reference import numpy_psf
from focalsweep.psf.settings import PRESETS, PSFSettings
from focalsweep.psf.spectrum import ChannelSpectrum, channel_spectra
from focalsweep.timing import timed

SWEEP = (50.75, 51.25)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--quick", action="store_true", help="smaller tables (for a smoke run)")
    ap.add_argument("--full", action="store_true", help="also the full-size novem-focal table")
    ap.add_argument("--full-only", action="store_true", help="only the full-size table (written to psf-full-*.md)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args(argv)
    dev = select_device(args.device)
    print(f"device: {dev.describe()}")
    tag = dev.info.file_tag
    if args.full_only:
        L = full_table(dev)
        args.out.mkdir(parents=True, exist_ok=True)
        path = args.out / f"psf-full-{tag}.md"
        write_text_atomic(path, "\n".join([f"# PSF engine, full table — {dev.info.device_name}", "",
                                    f"- date {_dt.date.today()}; focalsweep {__version__}; numpy {np.__version__}",
                                    f"- device: {dev.describe()}", "- command: `python bench/psf.py --full-only`"] + L) + "\n")
        print(f"wrote {path}")
        return
    L = []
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
        b = TableBuilder(optic, spectra=sp, sweep_mm=SWEEP, pitch_um=6.45, window_px=64, settings=PRESETS["default"],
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
                                "wavelength_samples": (1, 3, 5, 9), "fold_spectrum": (False,), "sweep_factor": (0.5, 1.0, 2.0)}),
                         (novem, {"pupil_n": (256, 512, 1024), "subsamples": (1, 2, 4), "wavelength_samples": (1, 3, 5),
                                  "fold_spectrum": (False,),
                                  "oversample": (2, 3, 4, 6), "tolerance": (3e-2, 3e-3, 3e-4)})):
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
    for os_, how in ((2, "auto"), (3, "auto"), (3, "mft")):
        st = PSFSettings(method="2d", pupil_n=1024, subsamples=4, oversample=os_, sweep_samples=21, transform=how)
        b = TableBuilder(DOEOptic(novem_focal()), spectra=sp, sweep_mm=SWEEP, pitch_um=6.45, window_px=256, settings=st,
                         device=dev, cache=False)
        _, t = timed(lambda: b.table(depths))
        s = b.last_stats
        # numpy float64 reference of the same physics: per (wavelength, depth, sensor position), shared
        # wavelengths across channels counted once (what a careful numpy user would do)
        novem = DOEOptic(novem_focal())
        samples = [(sp[0].wavelengths_nm[i], depths[k], d) for i, k, d in ((3, 0, 50.8), (15, 5, 51.0), (27, 10, 51.2))]
        t_ref = min(timed(lambda a=a: numpy_psf(novem, a[0], a[1] * 1e3, a[2], 1024, 4, 256, os_, 6.45))[1] for a in samples)
        n_ref = 31 * 21 * len(depths)
        used = sorted(set(b.engine.transforms_used.values()))
        out += [f"| full novem-focal, oversample {os_}, transform {how} → {'/'.join(used)} | {t:.0f} s ({s['propagations']} propagations, "
                f"{t / s['propagations'] * 1e3:.0f} ms each) | {t_ref:.2f} s × {n_ref} = {t_ref * n_ref / 60:.0f} min "
                f"(extrapolated) | {t_ref * n_ref / t:.0f}× |"]
        print(out[-1])
    return ["", "## The full novem-focal table (3 ch, broadband 31 λ, 21 sweep samples, 11 depths, 256² at 6.45 µm, "
            "pupil 1024² × 4²)", "", "Target on this CPU: ≤ 5 min.", "",
            "| table | ours | numpy float64 reference | ratio |", "|---|---|---|---|"] + out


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
