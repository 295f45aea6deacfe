"""Where a solver iteration's time goes: each kernel's bytes and bandwidth against a copy kernel.

    python bench/kernels.py [--device PATTERN] [--sizes 600x512,1036x1384] [--repeat 15] [--out bench/results]

For each image size and boundary model, one warm ``ADMMEngine`` (3 channels, the cross-channel
step: every channel references the other two, as the default novem-focal solve) on the workloads'
capture (focalsweep.workloads, the same as bench/solve.py). Measured in the same run, interleaved,
medians of ``--repeat`` rounds:

- every kernel of one iteration (admm_shrink, admm_divergence, the Fourier update) on the engine's
  own buffers, with the bytes it moves (every array element it reads or writes once: neighbours
  come from cache) and the bandwidth that gives;
- the reference: ``copy_real`` over one image-sized field (one read, one write) on the same device,
  and numpy's ``copyto`` on the host: the memory bandwidth a pass can reach here;
- the transforms of one iteration as the engine runs them (mapped device buffers) against the same
  pocketfft calls on preallocated host arrays (the FFT floor), and the whole ``step``.

Writes bench/results/kernels-<device>.md.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import platform
import sys
import time
from pathlib import Path

import numpy as np
import scipy.fft

from focalsweep import __version__
from focalsweep.paths import write_text_atomic
from focalsweep.runtime.device import select_device
from focalsweep.runtime.fft import pocketfft_with_out
from focalsweep.runtime.fft_choice import choose_backend
from focalsweep.solve.api import SolverParams, reference_table
from focalsweep.solve.boundary import prepare
from focalsweep.solve.engine import ADMMEngine
from focalsweep.threads import cpu_workers
from focalsweep.workloads import solve_workload

HERE = Path(__file__).parent


def reals_moved(kernel: str, nref: int, unknown: bool) -> tuple[int, int]:
    """(reals read, reals written) per element of one channel, as kernels/solver.cl accesses them:
    per pixel for the real-space kernels, per half-spectrum element for the Fourier ones."""
    if kernel == "admm_shrink":
        reads = 1 + nref + 2 + 2 * nref + (4 if unknown else 0)  # img, refs, u, v (+ kx, dv, wb, wm)
        writes = 2 + 2 * nref + 2 + (2 if unknown else 0)  # u, v, q (+ dv, s)
        return reads, writes
    if kernel == "admm_divergence":
        return 2, 1  # q -> r
    if kernel == "admm_fourier":
        return 5, 2  # ktb, den, R -> R
    if kernel == "admm_fourier_unknown":
        return 7, 4  # otf, den, R, S -> R, S
    raise ValueError(kernel)


def _timer(queue, repeat: int):
    def run(fns: dict) -> dict:
        ts: dict = {k: [] for k in fns}
        for f in fns.values():  # warm-up
            f()
        queue.finish()
        for _ in range(repeat):
            for k, f in fns.items():
                t0 = time.perf_counter()
                f()
                queue.finish()
                ts[k].append(time.perf_counter() - t0)
        return {k: (float(np.median(v)), float(min(v)), float(max(v))) for k, v in ts.items()}
    return run


def measure_point(dev, shape, boundary: str, repeat: int) -> dict:
    """Every row of one (size, boundary) point (see the module notes)."""
    cap, _, psfs = solve_workload(shape, seed=0)
    pp = prepare(np.moveaxis(cap, -1, 0), np.stack(psfs), unknown=boundary == "unknown")
    p = SolverParams().resolved()
    C = pp.b.shape[0]
    refs, _ = reference_table(C, "all")
    choice = choose_backend(dev, (C,) + pp.plan.padded, dev.real_dtype, pad=False)
    eng = ADMMEngine(dev, choice.backend, pp.b, refs, mask=pp.mask)
    eng.configure(pp.otf, alpha=p.mu, rho=p.rho_tv, use_refs=True)
    beta, gamma, rho = 1.0, p.gamma, p.rho_tv
    eng.run(2, beta=beta, gamma=gamma, rho=rho)  # builds and tunes admm_shrink
    C, H, W = eng.shape
    unk = eng.unknown
    fourier = "admm_fourier_unknown" if unk else "admm_fourier"
    n = eng.img.size
    kern = {
        "admm_shrink": lambda: eng._shrink(beta, gamma, rho, eng.vec, eng.shrink_local),
        "admm_divergence": eng._divergence,
        fourier: (lambda: eng._k_fourier_unk((eng.R.size,), None, eng.otf, eng.den, eng.R, eng.S, rho, eng.rho_v))
        if unk else (lambda: eng._k_fourier((eng.R.size,), None, eng.ktb, eng.den, eng.R, rho)),
        "copy_real": lambda: eng._copy(eng.img, eng.ref),
    }
    host_a, host_b = np.random.default_rng(0).random((C, H, W), dtype=np.float32), np.empty((C, H, W), np.float32)
    pf, workers = pocketfft_with_out(), cpu_workers()
    Xh = np.empty((C, H, W // 2 + 1), np.complex64)

    def host_floor():  # the transforms of one iteration on host arrays, into preallocated outputs
        for _ in range(2 if unk else 1):  # the engine's irfft2: columns in place, then rows into the output
            if pf is None:  # scipy's binding cannot write into given arrays: its public calls
                host_b[...] = scipy.fft.irfft2(scipy.fft.rfft2(host_a, workers=workers), s=(H, W), workers=workers)
                continue
            pf.r2c(host_a, (-2, -1), True, 0, Xh, workers)
            pf.c2c(Xh, (-2,), False, 2, Xh, workers)
            pf.c2r(Xh, (-1,), W, False, 2, host_b, workers)

    fns = {**kern, "numpy copyto": lambda: np.copyto(host_b, host_a),
           "transforms (engine)": eng.transforms_only, "transforms (host arrays)": host_floor,
           "step": lambda: eng.step(beta, gamma, rho)}
    t = _timer(eng.queue, repeat)(fns)
    isz = dev.real_dtype.itemsize
    half = C * H * (W // 2 + 1)
    rows = []
    for name in (*kern, "numpy copyto"):
        if name == "copy_real" or name == "numpy copyto":
            nbytes = 2 * n * isz
        elif name == "admm_shrink":
            nbytes = sum(cnt * sum(reals_moved(name, nref, unk)) for _, cnt, nref in eng._groups) * H * W * isz
        else:
            nbytes = sum(reals_moved(name, 0, unk)) * (half if "fourier" in name else n) * isz
        rows.append((name, t[name], nbytes))
    return {"shape": shape, "grid": (C, H, W), "boundary": boundary, "rows": rows, "times": t,
            "fft": choice.describe(), "groups": list(eng._groups), "vec": f"{eng.vec}/{eng.shrink_local or 'auto'}"}


def ms(x: float) -> str:
    return f"{x * 1e3:.2f}"


def report(dev, points, argv, out: Path) -> Path:
    L = [f"# Solver kernels: bytes and bandwidth — {dev.info.device_name}", "",
         f"- date {_dt.date.today()}; focalsweep {__version__}; python {platform.python_version()}; numpy {np.__version__}",
         f"- device: {dev.describe()}",
         f"- command: `python bench/kernels.py {' '.join(argv)}`",
         "- workload: focalsweep.workloads (bench/solve.py's capture) resized; 3 channels, every channel "
         "referencing the other two (Eq. 5); medians (min-max) of interleaved rounds",
         "- bytes: every element a kernel reads or writes, counted once (bench/kernels.py `reals_moved`); "
         "the reference is `copy_real` (one read + one write of an image-sized field, one element per work-item) "
         "on the same device: admm_shrink's 8-wide passes can exceed it", ""]
    for pt in points:
        C, H, W = pt["grid"]
        t = pt["times"]
        copy_bw = pt["rows"][[r[0] for r in pt["rows"]].index("copy_real")][2] / t["copy_real"][0]
        L += [f"## {pt['shape'][0]}×{pt['shape'][1]}, {pt['boundary']} boundaries (grid {C}×{H}×{W}; "
              f"admm_shrink {pt['vec']}; FFT {pt['fft']})", "",
              "| kernel | ms (min-max) | MB moved | GB/s | of copy_real's bandwidth |", "|---|---|---|---|---|"]
        for name, (med, lo, hi), nb in pt["rows"]:
            L.append(f"| {name} | {ms(med)} ({ms(lo)}-{ms(hi)}) | {nb / 1e6:.0f} | {nb / med / 1e9:.1f} | "
                     f"{nb / med / copy_bw * 100:.0f} % |")
        kernels = sum(r[1][0] for r in pt["rows"] if r[0].startswith("admm"))
        te, th, st = t["transforms (engine)"][0], t["transforms (host arrays)"][0], t["step"][0]
        L += ["", "| one iteration | ms (min-max) |", "|---|---|"]
        for k in ("transforms (host arrays)", "transforms (engine)", "step"):
            L.append(f"| {k} | {ms(t[k][0])} ({ms(t[k][1])}-{ms(t[k][2])}) |")
        L += ["", f"Kernels alone {ms(kernels)} ms. Transforms / step (the share of the FFT floor reached): "
              f"{te / st * 100:.0f} % with the engine's transforms, {th / st * 100:.0f} % with the host-array ones; "
              f"the engine's transforms take {te / th:.2f}× the host-array ones.", ""]
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"kernels-{dev.info.file_tag}.md"
    write_text_atomic(path, "\n".join(L) + "\n")
    return path


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--sizes", default="600x512,1036x1384")
    ap.add_argument("--boundaries", default="unknown,mirror")
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--out", type=Path, default=HERE / "results")
    args = ap.parse_args(argv)
    dev = select_device(args.device)
    print(f"device: {dev.describe()}")
    points = []
    for size in args.sizes.split(","):
        shape = tuple(int(v) for v in size.split("x"))
        for boundary in args.boundaries.split(","):
            pt = measure_point(dev, shape, boundary, args.repeat)
            points.append(pt)
            print(f"{size} {boundary}: " + ", ".join(f"{name} {ms(tt[0])} ms ({nb / tt[0] / 1e9:.1f} GB/s)"
                                                     for name, tt, nb in pt["rows"])
                  + f"; step {ms(pt['times']['step'][0])} ms, transforms {ms(pt['times']['transforms (engine)'][0])} "
                  f"(engine) / {ms(pt['times']['transforms (host arrays)'][0])} ms (host arrays)")
    print(f"wrote {report(dev, points, argv, args.out)}")


if __name__ == "__main__":
    main()
