"""Does the image-free lens merit (focalsweep.optimize.merit) rank lenses as simulated captures do?

    python bench/merit.py [--rows 128] [--extra DESIGN.toml ...] [--out bench/results]

Candidates: the paper's tri- and novem-focal lenses, a single Fresnel lens, a bi-focal lens, tri-focal
lenses with a narrower and a wider focal span, five foci, unequal ring areas, nine rings (three
focal lengths x three design wavelengths, rotationally symmetric), the novem-focal layout at phase
orders 3, 4 and 5 (the direction `focalsweep optimize` moves in), and any ``--extra`` designs (e.g. a
search's best.toml). For each: the merit (expected
Wiener PSNR over 1.5 / 3 / 9 m, sigma 0.005) from PSF tables at the fast and the default preset, and
the reference it must follow: the Table 1 protocol (bench/table1.py: captures rendered with the
light that reaches the sensor, 0.5 % noise, flat-field gain; TV + cross-channel reconstruction with
the 96 px kernel, solver defaults) on scikit-image's astronaut and coffee at 1.5 / 3 / 9 m. Reported:
Spearman and Kendall rank correlations of the merit with the mean PSNR, both presets, and the time of
each (the merit is meant to be cheap enough for a search).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
import time
from pathlib import Path

from scipy.stats import kendalltau, spearmanr

from focalsweep import __version__
from focalsweep.demo import PITCH_UM, SIGMA, WINDOW_PX
from focalsweep.optics.designs import load_design, novem_focal, single_fresnel, tri_focal
from focalsweep.optics.doe import Focus, LensDesign
from focalsweep.optics.fusion import Fusion
from focalsweep.optimize.merit import lens_merit
from focalsweep.optimize.protocol import load_images, protocol_psnr
from focalsweep.paths import write_text_atomic
from focalsweep.psf.builder import TableBuilder
from focalsweep.psf.optic import DOEOptic
from focalsweep.psf.settings import preset
from focalsweep.psf.spectrum import channel_spectra
from focalsweep.runtime.device import select_device

DEPTHS = (1.5, 3.0, 9.0)
RHO = 0.9  # the joint merit's channel correlation (natural photographs: ~0.9 between R, G, B)
IMAGES = ("astronaut", "coffee")
SENSOR_RANGE = (50.75, 51.25)


def nine_rings() -> LensDesign:
    foci = tuple(Focus(f, lam) for f in (49.5, 50.0, 50.5) for lam in (640.0, 550.0, 460.0))
    return LensDesign(name="nine-rings", foci=foci, fusion=Fusion("rings", n_rings=9, assignment=(0, 4, 8, 1, 5, 6, 2, 3, 7)))


def rings(name: str, focal_lengths_mm, edges=()) -> LensDesign:
    """Fresnel lenses at 550 nm fused as rings (equal area unless edges are given)."""
    return LensDesign(name=name, foci=tuple(Focus(f, 550.0) for f in focal_lengths_mm),
                      fusion=Fusion("rings", n_rings=len(focal_lengths_mm), ring_edges=tuple(edges)))


def candidates() -> list[LensDesign]:
    """The lenses ranked (the cross-channel reference of each: protocol.reference_for)."""
    from dataclasses import replace

    return [
        single_fresnel(),
        rings("bi-focal", (49.75, 50.25)),
        rings("tri-focal-0.6", (49.7, 50.0, 50.3)),
        tri_focal(),
        rings("tri-focal-1.4", (49.3, 50.0, 50.7)),
        rings("penta-focal", (49.5, 49.75, 50.0, 50.25, 50.5)),
        rings("tri-focal-unequal", (49.5, 50.0, 50.5), edges=(0.45, 0.8, 1.0)),
        nine_rings(),
        novem_focal(),
    ] + [replace(novem_focal(phase_order=p), name=f"novem-focal-{2 * p}pi") for p in (3, 4, 5)]


def table(design, accuracy, dev):
    st = preset(accuracy)
    b = TableBuilder(DOEOptic(design), spectra=channel_spectra("rgb", "narrowband", st.wavelength_samples),
                     sensor_range_mm=SENSOR_RANGE, pitch_um=PITCH_UM, window_px=WINDOW_PX, settings=st, device=dev)
    return b.table(list(DEPTHS))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=128)
    ap.add_argument("--extra", type=Path, action="append", default=[], help="a further design TOML to rank")
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--warm-cache", action="store_true", help="use the PSF entry cache (default: a fresh one, so the "
                    "table times are cold)")
    args = ap.parse_args(argv)
    if not args.warm_cache:
        import os
        import tempfile

        os.environ["FOCALSWEEP_CACHE_DIR"] = tempfile.mkdtemp(prefix="focalsweep-merit-cache-")
    dev = select_device(args.device)
    imgs = load_images(IMAGES, args.rows)
    rows = []
    t_all = time.perf_counter()
    extra = [load_design(p) for p in args.extra]
    for design in candidates() + extra:
        row = {"lens": design.name}
        for acc in ("fast", "default"):
            t0 = time.perf_counter()
            t = table(design, acc, dev)
            row[f"table_{acc}_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            m = lens_merit(t)
            row[f"merit_{acc}_s"] = time.perf_counter() - t0
            row[f"merit_{acc}"] = m["merit_db"]
            t0 = time.perf_counter()
            row[f"joint_{acc}"] = lens_merit(t, rho=RHO)["merit_db"]
            row[f"joint_{acc}_s"] = time.perf_counter() - t0
            if acc == "default":
                core = t
        t0 = time.perf_counter()
        sim = protocol_psnr(design, imgs, sensor_range_mm=SENSOR_RANGE, depths_m=DEPTHS, accuracy="default", device=dev,
                            core=core, tv=False)
        row["psnr"] = sim["cross_db"]
        row["simulate_s"] = time.perf_counter() - t0
        rows.append(row)
        print(f"{design.name}: merit fast {row['merit_fast']:.2f} dB, default {row['merit_default']:.2f} dB, joint "
              f"{row['joint_default']:.2f} dB; "
              f"simulated TV + cross {row['psnr']:.2f} dB ({row['simulate_s']:.0f} s)", flush=True)
    wall = time.perf_counter() - t_all
    psnr = [r["psnr"] for r in rows]
    corr = {k: (spearmanr([r[k] for r in rows], psnr)[0], kendalltau([r[k] for r in rows], psnr)[0])
            for k in ("merit_fast", "merit_default", "joint_fast", "joint_default")}
    lines = [
        "# The image-free lens merit against simulated captures", "",
        f"- date {_dt.date.today()}; focalsweep {__version__}; device {dev.describe()}",
        f"- merit: expected Wiener PSNR over {', '.join(f'{d:g}' for d in DEPTHS)} m, σ = {SIGMA}, natural 1/f² spectrum, "
        f"the depth-mean {WINDOW_PX} px kernel (optimize/merit.py)",
        f"- reference: Table 1 protocol (bench/table1.py), {', '.join(IMAGES)} at {args.rows} rows x {len(DEPTHS)} depths, "
        f"TV + cross-channel with the 96 px kernel; sensor 50.75-51.25 mm; wall time {wall:.0f} s "
        f"({'warm' if args.warm_cache else 'cold'} PSF entry cache)",
        f"- command: `python bench/merit.py {' '.join(sys.argv[1:] if argv is None else argv)}`", "",
        "| lens | per-channel merit, fast / default preset [dB] | joint merit (ρ = 0.9), fast / default [dB] "
        "| simulated PSNR [dB] | table fast / default [s] | merit / joint [ms] | captures + solves [s] |",
        "|---|---|---|---|---|---|---|",
    ] + [f"| {r['lens']} | {r['merit_fast']:.2f} / {r['merit_default']:.2f} | {r['joint_fast']:.2f} / {r['joint_default']:.2f} | "
         f"{r['psnr']:.2f} | {r['table_fast_s']:.1f} / {r['table_default_s']:.1f} | "
         f"{1e3 * r['merit_default_s']:.0f} / {1e3 * r['joint_default_s']:.0f} | {r['simulate_s']:.0f} |" for r in rows] + [
        "",
        f"Rank correlation with the simulated PSNR ({len(rows)} lenses), Spearman / Kendall: per-channel merit fast "
        f"{corr['merit_fast'][0]:.2f} / {corr['merit_fast'][1]:.2f}, default {corr['merit_default'][0]:.2f} / "
        f"{corr['merit_default'][1]:.2f}; joint merit fast {corr['joint_fast'][0]:.2f} / {corr['joint_fast'][1]:.2f}, "
        f"default {corr['joint_default'][0]:.2f} / {corr['joint_default'][1]:.2f}.",
    ]
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out / "merit.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
