"""FFT backends side by side against scipy.fft, measured in the same run.

    python bench/fft.py [--device PATTERN] [--repeat N] [--out bench/results]

For every size: each usable backend's median time for one device-resident complex64 2D
transform (warm-up and compilation excluded), scipy.fft's time on host memory with every core,
and the ratio backend / scipy. Sizes: 1024^2, 1024x1536, 1036x1384 (the GS3 sensor, 4*7*37 rows:
non-smooth), 1080x1440 (its 5-smooth padding) and 2048^2 (its power-of-two padding, reikna's
fast size). Writes bench/results/fft-<device>.md.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import platform
import sys
from pathlib import Path

import numpy as np
import scipy
import scipy.fft

from focalsweep import __version__
from focalsweep.paths import write_text_atomic
from focalsweep.runtime import fft, fft_choice
from focalsweep.runtime.device import select_device
from focalsweep.timing import measure

SIZES = [(1024, 1024), (1024, 1536), (1036, 1384), (1080, 1440), (2048, 2048)]


def time_scipy(shape, repeat, workers):
    rng = np.random.default_rng(0)
    x = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64)
    st = measure(lambda: scipy.fft.fft2(x, workers=workers), repeat)[1]
    return st["median_s"] * 1e3, (st["max_s"] - st["min_s"]) * 1e3


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--sizes", default=None, help="comma list like 512x512,1024x1024")
    args = ap.parse_args(argv)
    sizes = SIZES if not args.sizes else [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    dev = select_device(args.device)
    workers = len(os.sched_getaffinity(0))
    backends = [n for n, why in fft.available_backends(dev).items() if why is None]
    rows = []
    print(f"device: {dev.describe()}\nbackends: {', '.join(backends)}; scipy.fft {scipy.__version__} with {workers} workers")
    for shape in sizes:
        ref, ref_spread = time_scipy(shape, args.repeat, workers)
        row = {"shape": shape, "scipy": ref, "scipy_spread": ref_spread}
        for name in backends:
            b = fft.get_backend(dev, name)
            row[name] = fft_choice.time_backend(b, shape, np.complex64, repeats=args.repeat, budget_s=10.0)
        rows.append(row)
        print(f"{shape[0]}x{shape[1]}: scipy {ref:.2f} ms | " + " | ".join(
            f"{n} {row[n]:.2f} ms ({row[n] / ref:.2f}x scipy)" for n in backends))
    tag = dev.info.file_tag
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"fft-{tag}.md"
    lines = [
        f"# FFT backends vs scipy.fft — {dev.info.device_name}",
        "",
        f"- date: {_dt.date.today()}; focalsweep {__version__}; python {platform.python_version()}; "
        f"numpy {np.__version__}; scipy {scipy.__version__}",
        f"- device: {dev.describe()}",
        f"- reference: scipy.fft.fft2 on host memory, complex64, {workers} workers; {args.repeat} repeats, median",
        f"- command: `python bench/fft.py {' '.join(argv if argv is not None else sys.argv[1:])}`",
        "",
        "| size | scipy.fft [ms] | " + " | ".join(f"{n} [ms] | {n}/scipy" for n in backends) + " |",
        "|---|---|" + "---|---|" * len(backends),
    ]
    for r in rows:
        lines.append(
            f"| {r['shape'][0]}×{r['shape'][1]} | {r['scipy']:.2f} | "
            + " | ".join(f"{r[n]:.2f} | {r[n] / r['scipy']:.2f}×" for n in backends)
            + " |"
        )
    lines += [
        "",
        "Ratios above 1 are slower than scipy. The `host` backend runs pocketfft on zero-copy mapped",
        "buffers, so on a CPU device it should sit at about 1× scipy; the others show what a",
        "device-side FFT costs on this device. Non-smooth sizes (1036 = 4·7·37) are why callers",
        "pad to `fft.fast_shape` (1080×1440 for the host and VkFFT, powers of two for reikna).",
    ]
    write_text_atomic(path, "\n".join(lines) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
