"""Depth of field against a conventional lens (the paper's Fig. 8).

    python bench/dof.py [--rows 128] [--out bench/results]

An ideal refractive lens of the same focal length (50 mm) at f/6.25 and f/12, focused mid-range
(at the middle of the range in 1/u, no sweep), against the tri-focal lens with the Eq. 1 sweep
plus reconstruction (TV + cross-channel, green reference), over 1.5-3.5 m and 1.5-9 m; the
novem-style lens (the same foci at 640 / 550 / 460 nm in sectors) with the same sweep is added.
Eq. 1 plans the foci per range (2 foci suffice for 1.5-3.5 m, 3 for 1.5-9 m).
Sharpness: PSNR of scikit-image's astronaut (a test chart) at 6 depths per range, 0.5 % noise at
f/6.25; f/12 collects (6.25/12)^2 of the light, so its shot-noise-limited sigma is 12/6.25 times
larger. The conventional captures are scored as captured (no deconvolution), as in Fig. 8.

Honest simulation (as the demo): every capture is rendered with the light that reaches the
sensor (scene.kernels.render_tables: the 96 px core in a halo (coarse, out to the sensor's diagonal, for
radial lenses; a 256 px window and that halo beyond it for 2D ones), every diffraction order's
light where it lands), noise added, a flat-field gain applied; the reconstructions are the
default path of `focalsweep reconstruct` with a table that carries its halo (halo-aware, the
lens's tuned cross-channel settings where its table carries them).
``--windowed-render`` renders with the normalized 96 px kernel instead (the old setting).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
from pathlib import Path

import numpy as np
from skimage.metrics import peak_signal_noise_ratio

from focalsweep import __version__
from focalsweep.optics.designs import novem_focal, tri_focal
from focalsweep.optics.thinlens import image_distance_mm, plan_sweep
from focalsweep.paths import save_figure, write_text_atomic
from focalsweep.psf.builder import TableBuilder
from focalsweep.psf.optic import DOEOptic, IdealLens
from focalsweep.psf.settings import preset
from focalsweep.psf.solver_defaults import solver_settings
from focalsweep.psf.spectrum import channel_spectra
from focalsweep.runtime.device import select_device
from focalsweep.scene.halo_solve import halo_data
from focalsweep.scene.kernels import PITCH_UM, SIGMA, WINDOW_PX, render_description, render_kernels, render_tables
from focalsweep.scene.render import add_gaussian_noise, blur, flat_fielded_capture
from focalsweep.scene.scene import load_image
from focalsweep.solve import deconvolve

RANGES = ((1.5, 3.5), (1.5, 9.0))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=128)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--windowed-render", action="store_true", help="render with the normalized 96 px kernel (the old setting)")
    args = ap.parse_args(argv)
    dev = select_device()
    img = load_image("skimage:astronaut", ".", args.rows)
    settings = preset("default")
    spectra = channel_spectra("rgb", "narrowband", settings.wavelength_samples)
    rng = np.random.default_rng(8)
    rows = []
    for near, far in RANGES:
        depths = list(1 / np.linspace(1 / near, 1 / far, 6))
        u_focus = 2 / (1 / near + 1 / far)
        d_focus = image_distance_mm(50.0, u_focus)
        plan = plan_sweep(50.0, near, far, 0.5)
        systems = [
            (f"ideal f/6.25 focused at {u_focus:.2f} m", IdealLens(50.0, 8.0), d_focus, SIGMA, False),
            (f"ideal f/12 focused at {u_focus:.2f} m", IdealLens(50.0, 50.0 / 12), d_focus, SIGMA * 12 / 6.25, False),
            (f"{len(plan.focal_lengths_mm)}-focal (ring design at 550 nm), sweep {plan.sensor_range_mm[0]:.2f}-"
             f"{plan.sensor_range_mm[1]:.2f} mm + reconstruction",
             DOEOptic(tri_focal(focal_lengths_mm=plan.focal_lengths_mm)), plan.sensor_range_mm, SIGMA, "g"),
            (f"novem-style ({3 * len(plan.focal_lengths_mm)} foci), same sweep + reconstruction",
             DOEOptic(novem_focal(focal_lengths_mm=plan.focal_lengths_mm)), plan.sensor_range_mm, SIGMA, "all"),
        ]
        for name, optic, sweep, sigma, recon in systems:
            t = TableBuilder(optic, spectra=spectra, sensor_range_mm=sweep, pitch_um=PITCH_UM, window_px=WINDOW_PX,
                             settings=settings, device=dev).table(depths)
            wide = None if args.windowed_render else render_tables(optic, depths, sweep, settings, dev)[0]
            scores = []
            for k in range(len(depths)):
                data, psf = None, t.psf[:, k]
                if wide is None:
                    cap = np.clip(add_gaussian_noise(blur(img, t.psf[:, k]), sigma, rng), 0, 1)
                else:
                    kern = render_kernels(t, wide, k)
                    cap = flat_fielded_capture(img, kern, sigma, rng)
                    if recon:  # as `focalsweep reconstruct` with a table that carries its halo
                        data, psf = halo_data(cap, kern)
                if recon:  # the lens's tuned cross-channel settings where its table carries them
                    kw = {"reference": recon, **solver_settings(t.attr("solver_defaults"))}
                    cap = deconvolve(cap if data is None else data, psf, channel_axis=-1, device=dev, **kw)
                scores.append(peak_signal_noise_ratio(img, cap, data_range=1))
            rows.append(((near, far), name, depths, scores))
            print(f"{near:g}-{far:g} m | {name}: " + ", ".join(f"{d:.2f} m {s:.2f} dB" for d, s in zip(depths, scores)), flush=True)
    lines = [
        "# Depth of field: conventional lens vs tri-focal sweep + reconstruction (paper Fig. 8)", "",
        f"- date {_dt.date.today()}; focalsweep {__version__}; device {dev.describe()}",
        f"- test chart: scikit-image astronaut at {args.rows} rows; PSNR [dB] per depth; σ = {SIGMA} at f/6.25",
        "- captures rendered with " + ("the normalized 96 px kernel (optimistic)" if args.windowed_render else
                                       render_description()),
        f"- command: `python bench/dof.py {' '.join(sys.argv[1:] if argv is None else argv)}`", "",
    ]
    for rng_ in RANGES:
        sel = [r for r in rows if r[0] == rng_]
        lines += [f"## {rng_[0]:g}–{rng_[1]:g} m", "", "| system | " + " | ".join(f"{d:.2f} m" for d in sel[0][2]) + " | min | mean |",
                  "|---|" + "---|" * (len(sel[0][2]) + 2)]
        for _, name, _, sc in sel:
            lines.append(f"| {name} | " + " | ".join(f"{s:.2f}" for s in sc) + f" | {min(sc):.2f} | {np.mean(sc):.2f} |")
        lines.append("")
    lines.append("![PSNR against depth](dof.png)")
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "dof-windowed-render" if args.windowed_render else "dof"
    lines[-1] = f"![PSNR against depth]({stem}.png)"
    write_text_atomic(args.out / f"{stem}.md", "\n".join(lines) + "\n")
    plot(rows, args.out / f"{stem}.png")
    print("\n".join(lines))


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(RANGES), figsize=(11, 3.8), dpi=120)
    for ax, rng_ in zip(axes, RANGES):
        for r, name, depths, sc in rows:
            if r == rng_:
                ax.plot(depths, sc, "o-", label=name)
        ax.set_xscale("log")
        ax.set_xlabel("object distance [m]")
        ax.set_ylabel("PSNR [dB]")
        ax.set_title(f"{rng_[0]:g}–{rng_[1]:g} m")
        ax.legend(fontsize=6)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


if __name__ == "__main__":
    main()
