"""Per-lens cross-channel settings chosen by data: the grid of references, weights and reference
sharpness on dead-leaves captures, and the choice recorded for the lens's PSF tables.

    python bench/solver_defaults.py [--images 3] [--rows 256] [--accuracy default]

For the tri-focal and novem-focal lenses of the demo's sweep plan, optimize.solver_tuning.tune_cross
renders dead-leaves images (seeded; never an image any result is reported on) at 1.5, 3 and 9 m
with the physical render (scene.kernels.render_tables), adds 0.5 % noise and the flat-field gain,
and deconvolves them as `focalsweep reconstruct` does with the table `focalsweep psf` writes
(halo-aware, scene.halo_solve) by TV alone and by TV + cross-channel at every
(reference, gamma, reference sharpness: the Eq. 4 reference pass's data weight in units of mu),
the best weight or sharpness doubled past the grid's top until the PSNR falls. The reference is
TV alone and the solver's general settings (all, 0.75, sharpness 1), in
the same run; a lens's own settings are recorded only where they beat the general ones by
solver_tuning.MARGIN_DB. Writes
bench/results/solver_defaults.md (the whole grid) and src/focalsweep/psf/solver_defaults.json
(the best per lens, keyed by the optic's content hash: what `focalsweep psf` tables carry).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import time
from pathlib import Path

from focalsweep import __version__
from focalsweep.optics.designs import novem_focal, tri_focal
from focalsweep.optics.thinlens import plan_sweep
from focalsweep.optimize.solver_tuning import GENERAL, MARGIN_DB, PLATEAU_DB, REFERENCES, tune_cross
from focalsweep.paths import write_text_atomic
from focalsweep.psf.optic import DOEOptic
from focalsweep.psf.solver_defaults import DATA, FORMAT
from focalsweep.runtime.device import select_device


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=3)
    ap.add_argument("--rows", type=int, default=256)
    ap.add_argument("--accuracy", default="default")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--data", type=Path, default=DATA, help="where the chosen settings go")
    args = ap.parse_args(argv)
    dev = select_device()
    print(f"device {dev.describe()}", flush=True)
    plan = plan_sweep(50.0, 1.5, 9.0, 0.5)
    t0 = time.perf_counter()
    lenses, results = {}, {}
    for make in (tri_focal, novem_focal):
        d = make(focal_lengths_mm=plan.focal_lengths_mm)
        r = results[d.name] = tune_cross(d, sensor_range_mm=plan.sensor_range_mm, images=args.images, rows=args.rows,
                                         accuracy=args.accuracy, device=dev, progress=lambda s: print(s, flush=True))
        b = r["best"]
        lenses[DOEOptic(d).content_hash] = {
            "lens": d.name, "reference": b["reference"], "gamma": b["gamma"], "reference_sharpness": b["reference_sharpness"],
            "tuned_on": (f"{r['images']} dead-leaves images of {r['rows']} rows at {', '.join(f'{x:g}' for x in r['depths_m'])} m, "
                         f"sigma {r['sigma']}, physical render, halo-aware model, {r['accuracy']} preset: "
                         f"{b['psnr_db']:.2f} dB, {b['gain_db']:+.2f} dB over TV "
                         f"(bench/solver_defaults.py, {_dt.date.today()})")}
        print(f"{d.name}: reference {b['reference']}, gamma {b['gamma']:g}, sharpness {b['reference_sharpness']:g}: "
              f"{b['psnr_db']:.2f} dB "
              f"({b['gain_db']:+.2f} over TV)", flush=True)
    wall = time.perf_counter() - t0
    write_text_atomic(args.data, json.dumps({"format": FORMAT, "lenses": lenses}, indent=2) + "\n")
    lines = [f"# Cross-channel settings per lens, chosen on dead leaves ({_dt.date.today()})", "",
             f"`python bench/solver_defaults.py --images {args.images} --rows {args.rows} --accuracy {args.accuracy}`; "
             f"focalsweep {__version__}; {dev.describe()}; {wall:.0f} s.", "",
             "Mean PSNR [dB] of TV + cross-channel over the captures (3 depths x the images), by reference, gamma and "
             "reference sharpness (the Eq. 4 reference pass's data weight in units of mu; 1 is the paper's scheme); TV "
             "alone (Eq. 4) in the same run. The best of each lens is what its tables carry "
             f"(`{DATA.name}`).", ""]
    for name, r in results.items():
        gs = sorted({g for _, g, _ in r["grid"]})  # the grid and any doublings past its top
        lines += [f"## {name}", "", f"TV alone: {r['tv_db']:.2f} dB", "",
                  "| reference | sharpness | " + " | ".join(f"γ = {g:g}" for g in gs) + " |", "|---|---|" + "---|" * len(gs)]
        b = r["best"]
        for ref in REFERENCES:
            for sh in sorted({s for rr, _, s in r["grid"] if rr == ref}):
                cells = []
                for g in gs:
                    v = r["grid"].get((ref, g, sh))
                    best = (ref, g, sh) == (b["reference"], b["gamma"], b["reference_sharpness"])
                    cells.append("" if v is None else f"**{v:.2f}**" if best else f"{v:.2f}")
                lines.append(f"| {ref} | {sh:g} | " + " | ".join(cells) + " |")
        top = max(g for ref, g, sh in r["grid"] if (ref, sh) == (b["reference"], b["reference_sharpness"]))
        if b["gamma"] == top and not b["general"]:
            lines += ["", f"The best weight is still the largest tried ({top:g}): not bracketed."]
        best_any = max(r["grid"].values())
        if not b["general"] and b["psnr_db"] < best_any:
            lines += ["", f"The best of the grid is {best_any:.3f} dB; the choice ({b['psnr_db']:.3f} dB) is the mildest "
                      f"setting within {PLATEAU_DB} dB of it (a plateau: the smallest sharpness, then the smallest weight)."]
        lines += ["", f"Chosen: reference {b['reference']}, γ = {b['gamma']:g}, sharpness {b['reference_sharpness']:g} "
                  f"({b['gain_db']:+.2f} dB over TV)"
                  + (f": no setting beats the general one by {MARGIN_DB} dB, so the general settings stand." if b["general"] else
                     f", {b['psnr_db'] - r['grid'][GENERAL]:+.2f} dB over the general settings (all, γ = 0.75, sharpness 1)."),
                  ""]
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out / "solver_defaults.md", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
