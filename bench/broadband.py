"""What Bayer-like (broadband) accuracy costs: the folded spectrum's bins and ``fold_efficiency``
against a dense reference, same run.

    python bench/broadband.py [--lens tri-focal] [--window 96] [--depths 11] [--bins 3,4,5] [--presets fast,default,high]

The table: the lens's 96 px swept kernels (radial path where it applies, the preset's other
settings) for the Bayer-like r / g / b spectra at ``--depths`` depths from 1.5 to 9 m (even in
1/z), as absolute kernels (PSF x the light in the window). The reference is the same table at 21
bins (41 bins agree with it to 0.1 %). Rows: the default preset as it was before ``broadband_samples``
(3 bins, no correction: the reference time), each preset, and the default preset at each of
``--bins`` with and without ``fold_efficiency``. Each row: the worst relative L2 over the depths per
channel, and the table's time over the first row's.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from focalsweep import __version__
from focalsweep.paths import write_text_atomic
from focalsweep.psf.engine import PSFEngine
from focalsweep.psf.optic import resolve_optic
from focalsweep.psf.settings import preset
from focalsweep.psf.spectrum import channel_spectra
from focalsweep.runtime.device import select_device


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lens", default="tri-focal")
    ap.add_argument("--window", type=int, default=96)
    ap.add_argument("--depths", type=int, default=11)
    ap.add_argument("--device", default=None)
    ap.add_argument("--bins", type=lambda s: [int(v) for v in s.split(",")], default=[3, 4, 5],
                    help="the default preset's bin counts to compare (comma-separated)")
    ap.add_argument("--presets", type=lambda s: s.split(","), default=["fast", "default", "high"])
    ap.add_argument("--out", default="bench/results")
    a = ap.parse_args(argv)
    optic, dev = resolve_optic(a.lens), select_device(a.device)
    depths = list(1 / np.linspace(1 / 1.5, 1 / 9, a.depths))

    def run(st):
        sps = channel_spectra("rgb", "broadband", st.samples_for("broadband"))
        t = time.perf_counter()
        psf, out, _ = PSFEngine(optic, settings=st, device=dev).entries(sps, depths, (50.75, 51.25), pitch_um=6.45,
                                                                        window_px=a.window)
        return psf * (1 - out)[..., None, None], time.perf_counter() - t

    base = preset("default")
    run(replace(base, broadband_samples=3, fold_efficiency=False))  # warm-up (kernels, plans)
    ref, t_ref = run(replace(base, broadband_samples=21, fold_efficiency=False))
    rows = []
    t0 = None
    # the first row is the default preset as it was before broadband_samples (3 bins, no correction): the reference time
    cases = [("default (before)", replace(base, broadband_samples=3, fold_efficiency=False))]
    for name in a.presets:
        st = preset(name)
        cases.append((f"{name} (preset)", st))
        for n in a.bins:
            for fe in (False, True):
                if (n, fe) != (st.samples_for("broadband"), st.fold_efficiency) and name == "default":
                    cases.append((name, replace(st, broadband_samples=n, fold_efficiency=fe)))
    for name, st in cases:
        n, fe = st.samples_for("broadband"), st.fold_efficiency
        k, t = run(st)
        t0 = t if t0 is None else t0
        err = (np.linalg.norm(k - ref, axis=(-2, -1)) / np.linalg.norm(ref, axis=(-2, -1))).max(axis=1)
        rows.append((name, n, fe, err, t, t / t0))
        print(f"{name:18s} bins {n} fold_efficiency {fe!s:5s}: r/g/b {' / '.join(f'{100 * e:.2f}' for e in err)} %"
              f"  {t:.1f} s ({t / t0:.2f}x)", flush=True)
    lines = [f"# Broadband accuracy: bins and fold_efficiency ({a.lens}, {a.window} px)", "",
             f"- date {_dt.date.today()}; focalsweep {__version__}; device {dev.describe()}",
             f"- command: `python bench/broadband.py --lens {a.lens} --window {a.window} --depths {a.depths} "
             f"--bins {','.join(map(str, a.bins))} --presets {','.join(a.presets)}`",
             f"- Bayer-like r / g / b, {a.depths} depths 1.5-9 m, sweep 50.75-51.25 mm; reference: 21 bins "
             f"({t_ref:.1f} s); error: the worst relative L2 over the depths of the absolute kernel; time over the "
             "first row's (the default preset before broadband_samples: 3 bins, no correction)", "",
             "| preset | bins | fold_efficiency | r / g / b relative L2 | time | ratio |", "|---|---|---|---|---|---|"]
    for name, n, fe, err, t, r in rows:
        lines.append(f"| {name} | {n} | {'on' if fe else 'off'} | {' / '.join(f'{100 * e:.2f}' for e in err)} % | "
                     f"{t:.1f} s | {r:.2f}x |")
    out = Path(a.out) / f"broadband-{a.lens}.md"
    write_text_atomic(out, "\n".join(lines) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
