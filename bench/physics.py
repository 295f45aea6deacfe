"""Honest-physics checks of the PSF engine, measured: pixel integration against the closed form,
the energy each window holds, and the convergence of the spectral quadrature.

    python bench/physics.py [--out bench/results]

1. An in-focus f/6.25 ideal lens at 550 nm on 6.45 um pixels (96 px, default preset) against the
   Airy pattern integrated over each pixel (a 24-node Gauss-Legendre rule per side): the centre
   pixel and its 3 x 3, both paths, and the energy outside the window against the closed form.
2. The light a window holds, per channel (min-max over 1.5 / 3 / 9 m), default preset: the
   tri-focal lens at 96 / 256 / 512 px, the novem-focal lens at 96 px, and the part that reaches no
   window; with the table's time.
3. The spectral quadrature (tri-focal, green, 9 m, narrowband 10 nm): equal-bin samples and
   Gauss-Hermite nodes against 61 Gauss-Hermite nodes, relative L2, and the entry's time.
Reference in the same run: the closed forms (1) and the converged quadrature (3).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import sys
import time
from pathlib import Path

import numpy as np
import scipy.special as sps

from focalsweep import __version__
from focalsweep.optics.designs import novem_focal, tri_focal
from focalsweep.paths import write_text_atomic
from focalsweep.psf.builder import TableBuilder
from focalsweep.psf.engine import PSFEngine
from focalsweep.psf.optic import DOEOptic, IdealLens
from focalsweep.psf.radial import pixel_integrate_radial
from focalsweep.psf.settings import preset
from focalsweep.psf.spectrum import CENTRES_NM, ChannelSpectrum, channel_spectra
from focalsweep.runtime.device import select_device

LAM, D_MM, A_MM, PITCH = 550e-6, 50.0, 4.0, 6.45
SWEEP = (50.75, 51.25)


def airy(r_mm):
    v = 2 * np.pi * A_MM * r_mm / (LAM * D_MM)
    return np.where(v > 0, (2 * sps.j1(v) / np.where(v > 0, v, 1)) ** 2, 1.0)


def airy_pixel(iy, ix, n=24):
    k = 2 * np.pi * A_MM / (LAM * D_MM)
    g, w = np.polynomial.legendre.leggauss(n)
    p = PITCH * 1e-3
    Y, X = np.meshgrid((iy + g / 2) * p, (ix + g / 2) * p, indexing="ij")
    return (airy(np.hypot(X, Y)) * np.outer(w, w)).sum() * (p / 2) ** 2 * k**2 / (4 * np.pi)


def airy_outside(window):
    k = 2 * np.pi * A_MM / (LAM * D_MM)
    rho = np.linspace(0, (window + 2) * PITCH * 1e-3, 100001)
    return 1 - pixel_integrate_radial(rho, airy(rho) * k**2 / (4 * np.pi), window, PITCH, 12).sum()


def gauss_hermite(channel, n, fwhm=10.0):
    x, w = np.polynomial.hermite.hermgauss(n)
    lam = CENTRES_NM[channel] + math.sqrt(2) * fwhm / (2 * math.sqrt(2 * math.log(2))) * x
    return ChannelSpectrum(channel, tuple(float(v) for v in lam), tuple(float(v) for v in w / w.sum()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args(argv)
    dev = select_device()
    L = [f"# Honest physics of the PSF engine — {dev.info.device_name}", "",
         f"- date {_dt.date.today()}; focalsweep {__version__}; device {dev.describe()}",
         f"- command: `python bench/physics.py {' '.join(sys.argv[1:] if argv is None else argv)}`", "",
         "## 1. Pixel-integrated Airy pattern (f/6.25, 550 nm, 6.45 µm, 96 px, default preset)", "",
         "| path | centre pixel | worst of the 3 × 3 | energy outside (closed form) | seconds |", "|---|---|---|---|---|"]
    ref = np.array([[airy_pixel(i, j) for j in (-1, 0, 1)] for i in (-1, 0, 1)])
    out_ref = airy_outside(96)
    mono = ChannelSpectrum("g", (550.0,), (1.0,))
    for method in ("radial", "2d"):
        eng = PSFEngine(IdealLens(D_MM, 2 * A_MM), settings=preset("default", method=method), device=dev)
        t0 = time.perf_counter()
        e = eng.entry(mono, math.inf, D_MM, pitch_um=PITCH, window_px=96)
        t = time.perf_counter() - t0
        got = e.psf[47:50, 47:50] * (1 - e.energy_outside)
        rel = got / ref - 1
        L.append(f"| {method} | {rel[1, 1]:+.4%} | {np.abs(rel).max():.4%} | {e.energy_outside:.5f} ({out_ref:.5f}) | {t:.2f} |")
        print(L[-1], flush=True)
    L += ["", "## 2. The light a window holds (default preset; min–max over 1.5 / 3 / 9 m)", "",
          "| lens | window | r | g | b | of which no window holds (r / g / b) | seconds |", "|---|---|---|---|---|---|---|"]
    st = preset("default")
    sp = channel_spectra("rgb", "narrowband", st.wavelength_samples)
    for optic, windows in ((DOEOptic(tri_focal()), (96, 256, 512)), (DOEOptic(novem_focal()), (96,))):
        for W in windows:
            b = TableBuilder(optic, spectra=sp, sensor_range_mm=SWEEP, pitch_um=PITCH, window_px=W, settings=st, device=dev, cache=False)
            t0 = time.perf_counter()
            tab = b.table([1.5, 3.0, 9.0])
            t = time.perf_counter() - t0
            held = 1 - tab.energy()
            lost = tab.energy("energy_lost")
            cells = [f"{held[c].min():.1%}–{held[c].max():.1%}" for c in range(3)]
            L.append(f"| {optic.name} | {W} px | " + " | ".join(cells) + " | "
                     + " / ".join(f"{lost[c].max():.1%}" for c in range(3)) + f" | {t:.1f} |")
            print(L[-1], flush=True)
    L += ["", "## 3. Spectral quadrature (tri-focal, green, 9 m; against 61 Gauss–Hermite nodes)", "",
          "| samples | equal bins (the presets) | Gauss–Hermite | seconds (equal bins) |", "|---|---|---|---|"]
    eng = PSFEngine(DOEOptic(tri_focal()), settings=st)

    def entry(spec):
        t0 = time.perf_counter()
        e = eng.entry(spec, 9.0, SWEEP, pitch_um=PITCH, window_px=96)
        return e.psf * (1 - e.energy_outside), time.perf_counter() - t0

    conv, _ = entry(gauss_hermite("g", 61))
    for n in (3, 5, 9, 15, 25):
        eq, t = entry(channel_spectra("g", "narrowband", n)[0])
        gh, _ = entry(gauss_hermite("g", n))
        L.append(f"| {n} | {np.linalg.norm(eq - conv) / np.linalg.norm(conv):.2%} | "
                 f"{np.linalg.norm(gh - conv) / np.linalg.norm(conv):.2%} | {t:.2f} |")
        print(L[-1], flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out / "physics.md", "\n".join(L) + "\n")
    print(f"wrote {args.out / 'physics.md'}")


if __name__ == "__main__":
    main()
