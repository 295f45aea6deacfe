"""What the halo-aware model costs: one RGB capture deconvolved with the 96 px core alone and
halo-aware (the 256 px near kernels in the model, the far light subtracted), same run.

    python bench/halo.py [--size 1036x1384] [--lens tri-focal] [--repeat 1]

The capture is a dead-leaves image rendered through the lens at 3 m with the physical render
(scene.kernels), 0.5 % noise, flat-field gain; both solves run 50 + 50 iterations with the lens's
tuned cross-channel settings. The reference is the 96 px solve: the ratio is the halo-aware
solve's time (far-light subtraction included) over it; PSNR of both is reported too.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import time
from pathlib import Path

import numpy as np
from skimage.metrics import peak_signal_noise_ratio

from focalsweep import __version__
from focalsweep.optics.thinlens import plan_sweep
from focalsweep.optimize.verify import dead_leaves
from focalsweep.paths import write_text_atomic
from focalsweep.psf.builder import TableBuilder
from focalsweep.psf.optic import resolve_optic
from focalsweep.psf.settings import preset
from focalsweep.psf.solver_defaults import solver_settings
from focalsweep.psf.spectrum import channel_spectra
from focalsweep.runtime.device import select_device
from focalsweep.scene.halo_solve import NEAR_PX, halo_data
from focalsweep.scene.kernels import PITCH_UM, SIGMA, WINDOW_PX, render_kernels, render_tables
from focalsweep.scene.render import flat_fielded_capture
from focalsweep.solve import Solver


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="1036x1384")
    ap.add_argument("--lens", default="tri-focal")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args(argv)
    H, W = (int(v) for v in args.size.lower().split("x"))
    dev = select_device()
    print(f"device {dev.describe()}", flush=True)
    plan = plan_sweep(50.0, 1.5, 9.0, 0.5)
    st = preset("default")
    optic = resolve_optic(args.lens)
    core = TableBuilder(optic, spectra=channel_spectra("rgb", "narrowband", st.wavelength_samples), sensor_range_mm=plan.sensor_range_mm,
                        pitch_um=PITCH_UM, window_px=WINDOW_PX, settings=st, device=dev).table([3.0])
    wide = render_tables(optic, [3.0], plan.sensor_range_mm, st, dev)[0]
    kern = render_kernels(core, wide, 0)
    img = dead_leaves(H, W, seed=5)
    cap = flat_fielded_capture(img, kern, SIGMA, np.random.default_rng(1))
    kw = {"reference": "all", **solver_settings(core.attr("solver_defaults"))}
    rows = {}
    for label in ("96 px core (reference)", f"halo-aware ({NEAR_PX} px near + far light)"):
        halo = label.startswith("halo")
        times = []
        for _ in range(args.repeat + 1):  # the first builds the engine (kernels, plans): not timed
            t0 = time.perf_counter()
            if halo:
                y, psf = halo_data(cap, kern)
            else:
                y, psf = cap, core.psf[:, 0]
            t1 = time.perf_counter()
            solver = Solver(psf, y.shape, channel_axis=-1, device=dev, **kw)
            t2 = time.perf_counter()
            x = solver(y)
            t3 = time.perf_counter()
            times.append((t1 - t0, t2 - t1, t3 - t2))
        prep, build, solve = np.median(np.array(times[1:]), axis=0)
        rows[label] = {"prep": prep, "build": build, "solve": solve, "total": prep + solve,
                       "psnr": float(peak_signal_noise_ratio(img, x, data_range=1)), "grid": solver.grid.plan.padded}
        print(label, rows[label], flush=True)
    ref = rows["96 px core (reference)"]["total"]
    lines = [f"# Halo-aware deconvolution: cost and gain ({_dt.date.today()})", "",
             f"`python bench/halo.py --size {args.size} --lens {args.lens}`; focalsweep {__version__}; {dev.describe()}.", "",
             f"One {H} x {W} RGB dead-leaves capture through the {args.lens} lens at 3 m (physical render, σ = {SIGMA}), "
             f"50 + 50 iterations, the lens's tuned cross-channel settings ({kw}). Time per image: the far-light "
             "subtraction (host) plus the solve on a warm engine; engine build not counted (once per batch).", "",
             "| model | padded grid | far light [s] | solve [s] | per image [s] | ratio to the 96 px solve | PSNR [dB] |",
             "|---|---|---|---|---|---|---|"]
    for label, r in rows.items():
        lines.append(f"| {label} | {r['grid'][0]} x {r['grid'][1]} | {r['prep']:.2f} | {r['solve']:.2f} | {r['total']:.2f} | "
                     f"{r['total'] / ref:.2f}x | {r['psnr']:.2f} |")
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out / f"halo-{H}x{W}-{args.lens}.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
