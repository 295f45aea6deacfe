"""Table 1 of the paper: average PSNR of tri-/novem-focal reconstructions without and with
cross-channel regularization, on natural RGB images available offline.

    python bench/table1.py [--rows 256] [--accuracy default] [--out bench/results]

Images: scikit-image's bundled natural RGB photographs astronaut, chelsea, coffee and rocket,
resized to ``--rows`` rows (aspect kept), each placed at 1.5, 3 and 9 m (12 captures per lens),
0.5 % Gaussian noise (seeded), PSFs from our simulated designs (narrowband, 6.45 µm pixels, the
Eq. 1 sweep of 50.75-51.25 mm). Columns: tri w/o cross, tri with cross (green as the reference),
novem w/o cross, novem with cross. Each kernel is reconstructed twice: with the solver's general
cross-channel settings (green as the reference for the tri-focal lens, every channel for the
novem-focal one, gamma 0.75) and with the lens's tuned settings its table carries
(psf/solver_defaults.py, chosen on dead leaves by bench/solver_defaults.py: what `focalsweep
reconstruct` uses by default). The paper used 100 BSDS500 images,
which are not available offline, so absolute values are not comparable; the shape is.

Honest simulation (as the demo): the captures are rendered with the light that reaches the
sensor (scene.kernels.render_tables: the 96 px core inside a halo out to the sensor's diagonal at 5 x 5
pixels (tri-focal) / a 256 px window (novem-focal); what lands beyond or reaches no window is
missing), noise added, a flat-field gain applied. Rows: the reconstruction with the 96 px core a
user would have, halo-aware (what `focalsweep reconstruct` does with a table that carries its halo:
scene.halo_solve, the 256 px near kernels in the model and the far light subtracted), and
(``--wide``) with the render's kernel at the sensor pitch out to
WHOLE_PX (512 px; the whole of the novem-focal one), normalized. ``--windowed-render`` reproduces the old, optimistic setting (rendered with
the normalized 96 px kernel) for comparison. ``--oracle`` adds the default path's Eq. 5 given the
ground truth as its references: not a method, the upper bound of what the cross-channel term can
add on these captures (where the gain stops short of it, the references are the limit).
The numpy/scipy reference solver is not re-run here (bench/solve.py compares it at equal
iterations: identical PSNR to 3 decimals).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
import time
from pathlib import Path

import numpy as np
from skimage.metrics import peak_signal_noise_ratio

from focalsweep import __version__
from focalsweep.optics.designs import novem_focal, tri_focal
from focalsweep.optics.thinlens import plan_sweep
from focalsweep.paths import write_text_atomic
from focalsweep.psf.builder import TableBuilder
from focalsweep.psf.optic import DOEOptic
from focalsweep.psf.settings import preset
from focalsweep.psf.solver_defaults import solver_settings
from focalsweep.psf.spectrum import channel_spectra
from focalsweep.runtime.device import select_device
from focalsweep.scene.halo_solve import NEAR_PX, halo_data
from focalsweep.scene.kernels import PITCH_UM, SIGMA, WINDOW_PX, render_description, render_kernels, render_tables
from focalsweep.scene.render import CoarseHaloKernels, add_gaussian_noise, blur, flat_fielded_capture
from focalsweep.scene.scene import load_image
from focalsweep.solve import deconvolve

PAPER = {"tri w/o cross": 20.392, "tri with cross": 23.299, "novem w/o cross": 23.523, "novem with cross": 24.625}
IMAGES = ("astronaut", "chelsea", "coffee", "rocket")
DEPTHS = (1.5, 3.0, 9.0)


ORACLE = "halo-aware, Eq. 5 given the ground truth as its references (an upper bound, not a method)"
WHOLE_PX = 512  # the widest kernel --wide deconvolves with (a 256-row solve with it: about 9 s)


def whole_kernel(kern) -> np.ndarray:
    """The render kernel at the sensor pitch (a coarse halo spread over its blocks), at most
    WHOLE_PX wide, normalized: the largest kernel a solver is given here."""
    k = kern.fine(WHOLE_PX) if isinstance(kern, CoarseHaloKernels) else np.asarray(kern)
    return k / k.sum(axis=(-2, -1), keepdims=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=256)
    ap.add_argument("--accuracy", default="default")
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--wide", action="store_true", help="also reconstruct with the render's whole kernel")
    ap.add_argument("--windowed-render", action="store_true", help="render with the normalized 96 px kernel (the old setting)")
    ap.add_argument("--oracle", action="store_true", help="also Eq. 5 with the ground truth as its references (the "
                    "default path): an upper bound of the cross-channel term, not a method")
    ap.add_argument("--sigma", type=float, default=SIGMA, help="the captures' noise (0: noise-free, where the limit is the optics)")
    ap.add_argument("--lenses", default="tri,novem", help="which lenses (tri, novem)")
    ap.add_argument("--images", default=",".join(IMAGES),
                    help="comma-separated scikit-image names or image files (held-out images: never used in tuning)")
    args = ap.parse_args(argv)
    names = [x for x in args.images.split(",") if x]
    dev = select_device(args.device)
    plan = plan_sweep(50.0, 1.5, 9.0, 0.5)
    settings = preset(args.accuracy)
    spectra = channel_spectra("rgb", "narrowband", settings.wavelength_samples)
    t_start = time.perf_counter()
    rows_out = {}  # (kernel, settings) -> {column: [PSNR]}
    rng = np.random.default_rng(2018)
    imgs = [(Path(n).stem if Path(n).suffix else n, load_image(n if Path(n).suffix else f"skimage:{n}", ".", args.rows))
            for n in names]
    tuned_used = {}
    lenses = [x for x in (("tri", tri_focal(focal_lengths_mm=plan.focal_lengths_mm), "g"),
                          ("novem", novem_focal(focal_lengths_mm=plan.focal_lengths_mm), "all")) if x[0] in args.lenses.split(",")]
    for label, design, ref in lenses:
        optic = DOEOptic(design)
        table = TableBuilder(optic, spectra=spectra, sensor_range_mm=plan.sensor_range_mm, pitch_um=PITCH_UM,
                             window_px=WINDOW_PX, settings=settings, device=dev).table(list(DEPTHS))
        tuned = {"reference": ref, **solver_settings(table.attr("solver_defaults"))}
        tuned_used[label] = tuned
        wide = None if args.windowed_render else render_tables(optic, list(DEPTHS), plan.sensor_range_mm, settings, dev)[0]
        for name, img in imgs:
            for k, depth in enumerate(DEPTHS):
                psf = table.psf[:, k]
                if wide is None:
                    cap = np.clip(add_gaussian_noise(blur(img, psf), args.sigma, rng), 0, 1)
                else:
                    kern = render_kernels(table, wide, k)
                    cap = flat_fielded_capture(img, kern, args.sigma, rng)
                kernels = [(f"the {WINDOW_PX} px kernel", cap, psf)]
                if wide is not None:  # the default path of reconstruct: the table carries its halo
                    kernels.append((f"halo-aware ({NEAR_PX} px near kernels, far light subtracted)", *halo_data(cap, kern)))
                if args.wide and wide is not None:
                    kernels.append(("the render's whole kernel", cap, whole_kernel(kern)))
                for kname, data, kernel in kernels:
                    tv = peak_signal_noise_ratio(img, deconvolve(data, kernel, channel_axis=-1, device=dev, reference="none"),
                                                 data_range=1)
                    for sname, kw in (("general", {"reference": ref}), ("tuned", tuned)):
                        sc = rows_out.setdefault((kname, sname), {c: [] for c in PAPER})
                        cross = peak_signal_noise_ratio(img, deconvolve(data, kernel, channel_axis=-1, device=dev, **kw), data_range=1)
                        sc[f"{label} w/o cross"].append(tv)
                        sc[f"{label} with cross"].append(cross)
                        print(f"{label} {name} @ {depth:g} m, {kernel.shape[-1]} px kernel, {sname} settings: TV {tv:.2f} dB, "
                              f"TV + cross {cross:.2f} dB", flush=True)
                    if args.oracle and kname.startswith("halo-aware"):
                        sc = rows_out.setdefault((ORACLE, "tuned"), {c: [] for c in PAPER})
                        best = peak_signal_noise_ratio(img, deconvolve(data, kernel, channel_axis=-1, device=dev,
                                                                       references=img, **tuned), data_range=1)
                        sc[f"{label} w/o cross"].append(tv)
                        sc[f"{label} with cross"].append(best)
                        print(f"{label} {name} @ {depth:g} m: TV + cross with the ground truth as references {best:.2f} dB",
                              flush=True)
    wall = time.perf_counter() - t_start
    means = {key: {c: float(np.mean(v)) if v else float("nan") for c, v in sc.items()} for key, sc in rows_out.items()}
    render = ("normalized 96 px kernel (optimistic: the light outside it is put inside)" if args.windowed_render else
              render_description())
    tuned_txt = "; ".join(f"{lab}: reference {t['reference']}, γ = {t.get('gamma', 0.75):g}, reference sharpness "
                          f"{t.get('reference_sharpness', 1.0):g}" for lab, t in tuned_used.items())
    lines = [
        "# Table 1: average PSNR [dB], ours beside the paper's", "",
        f"- date {_dt.date.today()}; focalsweep {__version__}; device {dev.describe()}",
        f"- images: {', '.join(n for n, _ in imgs)} at {args.rows} rows, each at {', '.join(f'{d:g}' for d in DEPTHS)} m "
        f"({len(imgs) * len(DEPTHS)} captures per lens); σ = {args.sigma}; PSF preset {args.accuracy}, "
        f"{WINDOW_PX} px window at {PITCH_UM} µm",
        f"- captures rendered with {render}",
        "- solver: μ = 8000, 50 + 50 iterations, unknown boundaries; general cross-channel settings: reference g (tri) / "
        f"all (novem), γ = 0.75; tuned (the tables' solver_defaults, chosen on dead leaves): {tuned_txt}",
        f"- wall time {wall:.0f} s; command: `python bench/table1.py {' '.join(sys.argv[1:] if argv is None else argv)}`", "",
        "| deconvolved with | cross-channel settings | " + " | ".join(PAPER) + " |", "|---|---|" + "---|" * len(PAPER),
    ]
    for (kname, sname), m in means.items():
        lines.append(f"| {kname} | {sname} | " + " | ".join("–" if np.isnan(m[c]) else f"{m[c]:.3f}" for c in PAPER) + " |")
    lines += ["| paper (100 BSDS500 images) | | " + " | ".join(f"{PAPER[c]:.3f}" for c in PAPER) + " |", ""]
    for (kname, sname), m in means.items():
        gains = [f"{lab} {m[f'{lab} with cross'] - m[f'{lab} w/o cross']:+.2f} dB (paper {paper})"
                 for lab, paper in (("tri", "+2.91"), ("novem", "+1.10")) if not np.isnan(m[f"{lab} with cross"])]
        lines.append(f"Cross-channel gain, {kname}, {sname} settings: " + ", ".join(gains) + ".")
    args.out.mkdir(parents=True, exist_ok=True)
    name = "table1-windowed-render.md" if args.windowed_render else "table1.md"
    if args.sigma != SIGMA or args.lenses != "tri,novem":
        name = name.replace(".md", f"-sigma{args.sigma:g}-{args.lenses.replace(',', '-')}.md")
    if names != list(IMAGES):
        name = name.replace(".md", "-held-out.md")
    write_text_atomic(args.out / name, "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
