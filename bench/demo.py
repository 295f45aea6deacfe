"""What the demo's accuracy presets cost in time and give in PSNR: `focalsweep demo --accuracy fast`
against the default demo, in the same process, on the same device.

    python bench/demo.py [--accuracy fast default] [--out bench/results]

Each run goes through ``demo.run_demo`` (the function `focalsweep demo` calls) into a temporary
folder with the PSF entry cache emptied first, so every PSF is propagated; the per-machine
caches (kernel binaries, kernel tuning, FFT choice, transform rates) are warmed by one untimed
tiny run, as they are on any machine after its first run. The reference is the default demo:
the table gives each preset's wall time per stage, its ratio to the default's, and the mean
PSNR of TV + cross-channel per lens (fast uses 128-row images and 25 + 25 iterations, so its
PSNR is of other captures: the column says what a user sees, not an error against the default).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from focalsweep import __version__
from focalsweep.demo import run_demo
from focalsweep.paths import cache_dir, write_text_atomic
from focalsweep.runtime.device import select_device


def _one(accuracy: str, dev, **kw) -> dict:
    shutil.rmtree(cache_dir() / "psf-entries", ignore_errors=True)
    stages: list[tuple[str, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = run_demo(Path(tmp), device=dev, accuracy=accuracy, stages=stages, **kw)
        wall = time.perf_counter() - t0
    lenses = sorted({r["lens"] for r in res["results"]})
    psnr = {lens: float(np.mean([r["psnr_cross"] for r in res["results"] if r["lens"] == lens])) for lens in lenses}
    return {"wall": wall, "stages": stages, "psnr": psnr, "rows": res["rows"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--accuracy", nargs="+", default=["fast", "default"])
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    dev = select_device()
    print(f"device {dev.describe()}", flush=True)
    _one("fast", dev, rows=32, grid=64)  # warms the per-machine caches (not timed)
    runs = {}
    for acc in dict.fromkeys(["default", *args.accuracy]):  # the reference first
        runs[acc] = _one(acc, dev)
        print(f"{acc}: {runs[acc]['wall']:.1f} s", flush=True)
    ref = runs["default"]["wall"]
    lenses = list(runs["default"]["psnr"])
    lines = [f"# The demo's accuracy presets: time and PSNR ({_dt.date.today().isoformat()})", "",
             f"`python bench/demo.py`, focalsweep {__version__}, {platform.processor() or platform.machine()}, "
             f"{dev.describe()}.", "",
             "Each run propagates every PSF (entry cache emptied); kernel binaries, tuning and FFT choice were warm. "
             "Reference: the default demo, same process.", "",
             "| preset | image rows | wall time | ratio to default | " + " | ".join(f"{x} TV + cross (dB)" for x in lenses) + " |",
             "|---|---|---|---|" + "---|" * len(lenses)]
    for acc, r in runs.items():
        lines.append(f"| {acc} | {r['rows']} | {r['wall']:.1f} s | {r['wall'] / ref:.2f}x | "
                     + " | ".join(f"{r['psnr'][x]:.2f}" for x in lenses) + " |")
    lines += ["", "Stages (s):", "", "| stage | " + " | ".join(runs) + " |", "|---|" + "---|" * len(runs)]
    names = [n.split(" (")[0] for n, _ in runs["default"]["stages"]]  # each run's details (halo sizes) differ
    for i, n in enumerate(names):
        lines.append(f"| {n} | " + " | ".join(f"{r['stages'][i][1]:.1f}" if i < len(r["stages"]) else "" for r in runs.values()) + " |")
    text = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out / "demo.md", text)
    print(text)


if __name__ == "__main__":
    main()
