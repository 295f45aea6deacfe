"""Which boundary model should be the default? Both on eight images, PSNR inside and in the border band, and time.

    python bench/boundary.py [--device PATTERN] [--rows 384] [--out bench/results]

Images: the paper's Table 1 set available offline (scikit-image astronaut, chelsea, coffee,
rocket), two more natural RGB images (immunohistochemistry, hubble_deep_field) and two stationary
textures (grass, gravel; grey, solved as one channel), cropped to ``--rows`` rows (at most 512
columns). Each is blurred per channel by 21 x 21 disks (r = 6 / 8 / 10 px) as a 'valid' linear
convolution of a larger crop, so the capture is not periodic, plus σ = 0.005 noise. Defaults
(50 + 50 iterations). Per model: PSNR of the whole image, of the interior (more than one PSF
support, 21 px, from every edge) and of that border band; the seconds of a warm solve (a second
call on one Solver). Measured in the same run; the table says which model wins where.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
import time
from pathlib import Path

import numpy as np
import scipy.signal as ss

from focalsweep import __version__
from focalsweep.paths import write_text_atomic
from focalsweep.runtime.device import select_device
from focalsweep.solve import Solver
from focalsweep.workloads import disk

IMAGES = ("astronaut", "chelsea", "coffee", "rocket", "immunohistochemistry", "hubble_deep_field", "grass", "gravel")
RADII, SUPPORT, SIGMA = (6, 8, 10), 21, 0.005


def capture(name, rows, seed=0):
    from skimage import data

    img = getattr(data, name)().astype(np.float64) / 255
    m = SUPPORT // 2
    big = img[: rows + 2 * m, : 512 + 2 * m]
    psfs = [disk(r, SUPPORT) for r in RADII[: (3 if big.ndim == 3 else 1)]]
    if big.ndim == 2:
        cap, truth = ss.fftconvolve(big, psfs[0], mode="valid"), big[m:-m, m:-m]
    else:
        cap = np.stack([ss.fftconvolve(big[..., c], psfs[c], mode="valid") for c in range(3)], -1)
        truth = big[m:-m, m:-m]
    cap = cap + SIGMA * np.random.default_rng(seed).standard_normal(cap.shape)
    return cap, truth, psfs


def psnr(a, b, mask=None):
    d = (np.clip(a, 0, 1) - b) ** 2
    if mask is not None:
        d = d[mask]
    return 10 * np.log10(1 / np.mean(d))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--rows", type=int, default=384)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args(argv)
    dev = select_device(args.device)
    print(f"device: {dev.describe()}")
    rows = []
    for name in IMAGES:
        cap, truth, psfs = capture(name, args.rows)
        H, W = cap.shape[:2]
        inner = np.zeros((H, W), bool)
        inner[SUPPORT:-SUPPORT, SUPPORT:-SUPPORT] = True
        if cap.ndim == 3:
            inner = np.repeat(inner[..., None], 3, -1)
        row = {"image": name, "shape": cap.shape}
        for boundary in ("unknown", "mirror"):
            sol = Solver(psfs if cap.ndim == 3 else psfs[0], cap.shape, channel_axis=-1 if cap.ndim == 3 else None,
                         device=dev, boundary=boundary)
            sol(cap)
            t0 = time.perf_counter()
            out = sol(cap)
            t = time.perf_counter() - t0
            row[boundary] = (psnr(out, truth), psnr(out, truth, inner), psnr(out, truth, ~inner), t)
            print(f"{name} {boundary}: whole {row[boundary][0]:.2f} dB, interior {row[boundary][1]:.2f}, "
                  f"border {row[boundary][2]:.2f}, {t:.2f} s")
        rows.append(row)
    write_report(args, argv, dev, rows)


def write_report(args, argv, dev, rows):
    md = args.out / f"boundary-{dev.info.file_tag}.md"
    args.out.mkdir(parents=True, exist_ok=True)
    L = [f"# Boundary model: unknown (Almeida–Figueiredo) against mirror + taper — {dev.info.device_name}", "",
         f"- date {_dt.date.today()}; focalsweep {__version__}; device {dev.describe()}",
         f"- captures: 'valid' blur by 21×21 disks r = 6/8/10 px, σ = {SIGMA}, ≤ {args.rows} rows × 512 columns; "
         "defaults (50 + 50 iterations); border band = the outer 21 px",
         f"- command: `python bench/boundary.py {' '.join(argv if argv is not None else sys.argv[1:])}`", "",
         "| image | size | whole unknown / mirror [dB] | interior unknown / mirror [dB] | border band unknown / mirror [dB] "
         "| seconds unknown / mirror |", "|---|---|---|---|---|---|"]
    d_whole, d_in, d_border, ratio = [], [], [], []
    for r in rows:
        u, m = r["unknown"], r["mirror"]
        L.append(f"| {r['image']} | {'×'.join(map(str, r['shape']))} | {u[0]:.2f} / {m[0]:.2f} | {u[1]:.2f} / {m[1]:.2f} | "
                 f"{u[2]:.2f} / {m[2]:.2f} | {u[3]:.2f} / {m[3]:.2f} |")
        d_whole.append(u[0] - m[0])
        d_in.append(u[1] - m[1])
        d_border.append(u[2] - m[2])
        ratio.append(u[3] / m[3])
    L += ["", f"unknown − mirror, mean over the {len(rows)} images: whole {np.mean(d_whole):+.2f} dB "
          f"(range {min(d_whole):+.2f} to {max(d_whole):+.2f}), interior {np.mean(d_in):+.2f} dB, border band "
          f"{np.mean(d_border):+.2f} dB (range {min(d_border):+.2f} to {max(d_border):+.2f}); time × {np.mean(ratio):.2f}."]
    write_text_atomic(md, "\n".join(L) + "\n")
    print("\n".join(L[-1:]))
    print(f"wrote {md}")


if __name__ == "__main__":
    main()
