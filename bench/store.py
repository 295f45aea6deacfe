"""The capture store's cost per frame as a run grows: append-only frames.jsonl against rewriting the
whole manifest after every frame (what the store did before; the reference, in the same run).

    python bench/store.py [--frames 1500] [--out bench/results]
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from focalsweep.capture.store import CaptureStore
from focalsweep.paths import atomic_write, write_text_atomic


class RewritingStore(CaptureStore):
    """The reference: the frame list kept in manifest.json, rewritten whole after every frame."""

    def add(self, name, image, meta, *, valid, reasons):
        entry = super().add(name, image, meta, valid=valid, reasons=reasons)
        with atomic_write(self.path, "w") as fh:
            json.dump({**self.run, "frames": self.frames}, fh, indent=2)
        return entry


def per_frame(cls, folder: Path, n: int) -> list[float]:
    st = cls(folder, run_info={"settings": {"positions_mm": list(np.linspace(50.75, 51.25, 50))}})
    img = np.zeros((64, 64), np.uint16)
    meta = {"cfa": "RGGB", "sweep_log": {"polls": [{"t_s": 0.01 * i, "x_mm": 50.75 + 0.01 * i} for i in range(40)]}}
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        st.add(st.next_name("f"), img, meta, valid=True, reasons=[])
        ts.append(time.perf_counter() - t0)
    return ts


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1500)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args(argv)
    n = args.frames
    with tempfile.TemporaryDirectory() as d:
        ours = per_frame(CaptureStore, Path(d) / "a", n)
        ref = per_frame(RewritingStore, Path(d) / "b", n)
    marks = [m for m in (100, 500, 1000, n - 10) if m + 10 <= n]
    L = ["# Capture store: milliseconds per frame as the run grows", "",
         f"- date {_dt.date.today()}; {n} frames of 64×64 uint16 with a 40-poll sweep log each; every file fsynced",
         f"- command: `python bench/store.py {' '.join(argv if argv is not None else sys.argv[1:])}`", "",
         "| frames | append-only frames.jsonl [ms] | manifest rewritten per frame (reference) [ms] | reference / ours |",
         "|---|---|---|---|"]
    for m in marks:
        a, b = np.median(ours[m : m + 10]) * 1e3, np.median(ref[m : m + 10]) * 1e3
        L.append(f"| {m}–{m + 10} | {a:.1f} | {b:.1f} | {b / a:.2f}× |")
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out / "store.md", "\n".join(L) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
