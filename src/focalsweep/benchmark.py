"""`focalsweep bench`: the same fixed workloads on every OpenCL device, side by side.

Workloads (inputs fixed and documented so runs compare across machines; ``size`` S / M / L):

``fft``       complex64 2D transforms, every backend of the device; reference scipy.fft (host);
              accuracy: relative L2 error against numpy float64.
``psf``       one novem-focal PSF on the 2D path (one wavelength, one sensor position) and a
              tri-focal table (radial path, 3 channels x 3 depths); reference: the same model in
              plain numpy float64 (psf/reference.py); accuracy: relative L2 against it.
``solve``     Eq. 4 + Eq. 5 on an RGB capture (S 128x160, M 512x640, L 1036x1384) at fixed
              iterations; reference: the numpy/scipy.fft float32 ADMM; accuracy: max |difference|
              against the same solve in numpy float64.
``pipeline``  design -> PSF entries -> simulated capture -> reconstruction (tri-focal, fast preset).

Every case records median and spread over ``repeat`` runs (warm-up excluded), throughput where it
means something, the device memory its buffers take, the FFT backend and precision in effect.
Accuracy against time: the solver over iterations and precision, the PSF engine over presets.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .timing import measure
from .workloads import solve_workload

SIZES: dict[str, dict[str, Any]] = {
    "S": {"fft": [(256, 256)], "pupil": 256, "window": 32, "image": (128, 160), "iters": (10, 10)},
    "M": {"fft": [(1024, 1024), (3, 1080, 1440)], "pupil": 512, "window": 64, "image": (512, 640), "iters": (25, 25)},
    "L": {"fft": [(1024, 1024), (1036, 1384), (3, 1080, 1440)], "pupil": 1024, "window": 64, "image": (1036, 1384), "iters": (50, 50)},
}
WORKLOADS = ("fft", "psf", "solve", "pipeline")
SCHEMA_VERSION = 1


@dataclass
class Case:
    workload: str
    name: str
    ours: dict
    reference: dict | None = None
    accuracy: dict = field(default_factory=dict)
    throughput: dict = field(default_factory=dict)
    memory_bytes: int | None = None
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = {"workload": self.workload, "name": self.name, "ours": self.ours, "reference": self.reference,
             "accuracy": self.accuracy, "throughput": self.throughput, "memory_bytes": self.memory_bytes, **self.extra}
        if self.reference:
            d["ratio_reference_over_ours"] = self.reference["median_s"] / self.ours["median_s"]
        return d


# --------------------------------------------------------------------------------------------
def bench_fft(dev, size: str, repeat: int) -> list[Case]:
    import pyopencl.array as cla
    import scipy.fft as sfft

    from .runtime import fft

    cases = []
    workers = len(os.sched_getaffinity(0))
    for shape in SIZES[size]["fft"]:
        rng = np.random.default_rng(0)
        x = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64)
        ref64 = np.fft.fft2(x.astype(np.complex128))
        _, tref = measure(lambda: sfft.fft2(x, workers=workers), repeat)
        for name, why in fft.available_backends(dev).items():
            if why:
                continue
            b = fft.get_backend(dev, name)
            xd = cla.to_device(dev.queue, x)
            yd = cla.empty_like(xd)

            def run():
                b.fft2(xd, yd)
                dev.queue.finish()

            _, t = measure(run, repeat)
            y = yd.get()
            err = float(np.linalg.norm(y - ref64) / np.linalg.norm(ref64))
            n = int(np.prod(shape))
            cases.append(Case("fft", f"{'x'.join(map(str, shape))} {name}", t, tref, {"rel_l2_vs_float64": err},
                              {"GB_per_s": 2 * x.nbytes / t["median_s"] / 1e9, "Mpix_per_s": n / t["median_s"] / 1e6},
                              2 * x.nbytes, {"fft_backend": name}))
    return cases


def bench_psf(dev, size: str, repeat: int) -> list[Case]:
    from .optics.designs import novem_focal, tri_focal
    from .psf.builder import TableBuilder
    from .psf.engine import PSFEngine
    from .psf.optic import DOEOptic
    from .psf.quadrature import per_pair_grid
    from .psf.reference import numpy_psf
    from .psf.settings import PRESETS, PSFSettings
    from .psf.spectrum import ChannelSpectrum, channel_spectra

    cfg = SIZES[size]
    N, W = cfg["pupil"], cfg["window"]
    mono = ChannelSpectrum("g", (550.0,), (1.0,))
    novem = DOEOptic(novem_focal())
    st = PSFSettings(method="2d", pupil_n=N, subsamples=4, sweep_samples=1, precision=dev.precision)
    eng = PSFEngine(novem, settings=st, device=dev)
    e, t = measure(lambda: eng.entry(mono, 2.0, 51.0, pitch_um=6.45, window_px=W), repeat)
    nodes = eng.nodes_per_pixel(per_pair_grid([mono], [2.0], 51.0, st, novem.aperture_radius_mm), 6.45)
    ref, tref = measure(lambda: numpy_psf(novem, 550.0, 2000.0, 51.0, N, 4, W, nodes, 6.45), 1)
    err = float(np.linalg.norm(e.psf - ref) / np.linalg.norm(ref))
    mem = N * N * 8 + 2 * N * W * nodes * 8 * 2 + (W * nodes) ** 2 * 8
    cases = [Case("psf", f"novem-focal one PSF, 2D, pupil {N}^2, {W} px", t, tref, {"rel_l2_vs_numpy_float64": err},
                  {"PSFs_per_s": 1 / t["median_s"]}, mem, {"precision": dev.precision})]
    tri = DOEOptic(tri_focal())
    sp = channel_spectra("rgb", "narrowband", PRESETS["fast"].wavelength_samples)

    def table():
        return TableBuilder(tri, spectra=sp, sensor_range_mm=(50.75, 51.25), pitch_um=6.45, window_px=W,
                            settings=PRESETS["fast"], cache=False).table([1.5, 3.0, 9.0])

    _, t = measure(table, repeat)
    cases.append(Case("psf", f"tri-focal table 3x3, radial, fast preset, {W} px", t, None, {},
                      {"PSFs_per_s": 9 / t["median_s"]}, None, {"path": "radial (host)"}))
    fast2d = PSFSettings(**{**PRESETS["fast"].as_dict(), "pupil_n": N, "precision": dev.precision})

    def novem_table():
        return TableBuilder(novem, spectra=sp, sensor_range_mm=(50.75, 51.25), pitch_um=6.45, window_px=W,
                            settings=fast2d, device=dev, cache=False).table([1.5, 3.0, 9.0])

    _, t = measure(novem_table, 1 if size == "L" else repeat)
    cases.append(Case("psf", f"novem-focal table 3x3, 2D, fast preset at pupil {N}^2, {W} px", t, None, {},
                      {"PSFs_per_s": 9 / t["median_s"]}, None, {"path": "2d (device pupils)"}))
    # accuracy against time: presets on the 2D path, against the high preset
    hi = PSFSettings(method="2d", pupil_n=max(N, 512), subsamples=6, sweep_samples=5, wavelength_samples=5, tolerance=3e-4,
                     precision=dev.precision)
    g5 = channel_spectra("g", "narrowband", 5)[0]
    href = PSFEngine(novem, settings=hi, device=dev).entry(g5, 3.0, (50.75, 51.25), pitch_um=6.45, window_px=W).psf
    matched = PSFSettings(method="2d", pupil_n=max(N, 512), subsamples=4, sweep_samples=5, wavelength_samples=5)
    knobs = [("fast", PRESETS["fast"]), ("matched to high but sub-samples 4, default tolerance", matched)]
    knobs += [(f"matched, {k} = {v}", PSFSettings(**{**matched.as_dict(), k: v}))
              for k, v in (("pupil_n", max(N // 2, 128)), ("subsamples", 2), ("oversample", 2), ("wavelength_samples", 3),
                           ("sweep_samples", 3))]
    for label, s in knobs:
        s = PSFSettings(**{**s.as_dict(), "method": "2d", "precision": dev.precision, "allow_coarse": True})
        spec = channel_spectra("g", "narrowband", s.wavelength_samples)[0]
        p, t1 = measure(lambda: PSFEngine(novem, settings=s, device=dev).entry(spec, 3.0, (50.75, 51.25), pitch_um=6.45,
                                                                               window_px=W).psf, 1, warmup=False)
        cases.append(Case("psf-accuracy", f"novem entry, {label}", t1, None,
                          {"rel_l2_vs_high": float(np.linalg.norm(p - href) / np.linalg.norm(href))}, {}, None,
                          {"settings": s.as_dict()}))
    return cases


def bench_solve(dev, size: str, repeat: int) -> list[Case]:
    from .solve import deconvolve
    from .solve import reference as ref
    from .solve.api import SolverParams
    from .solve.boundary import prepare

    cfg = SIZES[size]
    cap, _, psfs = solve_workload(cfg["image"])
    it4, it5 = cfg["iters"]
    (out, report), t = measure(lambda: deconvolve(cap, psfs, channel_axis=-1, device=dev, iterations_tv=it4,
                                                  iterations_cross=it5, boundary="mirror", clip=False, return_report=True),
                               repeat)
    info = report.as_dict()
    # the reference: same ADMM, numpy float32 (timed) and float64 (the accuracy yardstick)
    p = SolverParams().resolved()
    pp = prepare(np.moveaxis(cap, -1, 0), np.stack(psfs), unknown=False)
    plan = pp.plan

    def reference(dtype):
        return np.moveaxis(ref.solve(pp, p, iterations=(it4, it5), dtype=dtype, workers=2), 0, -1)

    _, tref = measure(lambda: reference(np.float32), 1)
    r64 = reference(np.float64)
    H, W = cfg["image"]
    from .solve.tiles import bytes_per_pixel

    mem = plan.padded[0] * plan.padded[1] * bytes_per_pixel(3, 2, dev.real_dtype.itemsize)
    t4 = measure(lambda: deconvolve(cap, psfs, channel_axis=-1, device=dev, iterations_tv=it4, reference="none",
                                  boundary="mirror", clip=False), repeat)[1]
    cases = [Case("solve", f"RGB {H}x{W}, Eq.4 only {it4}, mirror", t4, None, {}, {"Mpix_per_s": H * W / t4["median_s"] / 1e6},
                  None, {"precision": dev.precision})]
    cases += [Case("solve", f"RGB {H}x{W}, Eq.4 + Eq.5 {it4}+{it5}, mirror", t, tref,
                  {"max_abs_vs_float64": float(np.abs(out - r64).max())},
                  {"Mpix_per_s": H * W / t["median_s"] / 1e6}, int(mem),
                  {"fft_backend": info.get("fft_backend"), "precision": dev.precision})]
    # accuracy against time: iterations (and float64 where the device has it)
    long64 = r64
    for k in (2, 5, max(it4, 10)):
        o, t1 = measure(lambda: deconvolve(cap, psfs, channel_axis=-1, device=dev, iterations_tv=k, iterations_cross=k,
                                           boundary="mirror", clip=False), 1, warmup=False)
        cases.append(Case("solve-accuracy", f"{k}+{k} iterations, {dev.precision}", t1, None,
                          {"max_abs_vs_float64_at_full_iterations": float(np.abs(o - long64).max())}, {}, None, {}))
    for tol in (1e-2, 1e-3):
        (o, rep), t1 = measure(lambda: deconvolve(cap, psfs, channel_axis=-1, device=dev, iterations_tv=4 * it4,
                                                  iterations_cross=4 * it5, boundary="mirror", clip=False, tol=tol,
                                                  check_every=5, return_report=True), 1, warmup=False)
        cases.append(Case("solve-accuracy", f"tol {tol:g} ({rep.iterations} iterations), {dev.precision}", t1, None,
                          {"max_abs_vs_float64_at_full_iterations": float(np.abs(o - long64).max())}, {}, None, {}))
    if dev.info.fp64 and dev.precision == "float32":
        from .runtime.device import Device

        d64 = Device(dev.cl_device, precision="float64")
        deconvolve(cap[:32, :32], psfs, channel_axis=-1, device=d64, iterations_tv=1, iterations_cross=1)
        o, t1 = measure(lambda: deconvolve(cap, psfs, channel_axis=-1, device=d64, iterations_tv=it4, iterations_cross=it5,
                                           boundary="mirror", clip=False), 1, warmup=False)
        cases.append(Case("solve-accuracy", f"{it4}+{it5} iterations, float64", t1, None,
                          {"max_abs_vs_float64_at_full_iterations": float(np.abs(o - long64).max())}, {}, None, {}))
    return cases


def bench_pipeline(dev, size: str, repeat: int) -> list[Case]:
    from .optics.designs import tri_focal
    from .psf.builder import TableBuilder
    from .psf.optic import DOEOptic
    from .psf.settings import PRESETS
    from .psf.spectrum import channel_spectra
    from .scene.render import add_gaussian_noise, blur
    from .scene.scene import load_image
    from .solve import deconvolve

    rows = {"S": 64, "M": 192, "L": 512}[size]

    def run():
        d = tri_focal()
        t = TableBuilder(DOEOptic(d), spectra=channel_spectra("rgb", "narrowband", 3), sensor_range_mm=(50.75, 51.25),
                         pitch_um=6.45, window_px=32, settings=PRESETS["fast"], cache=False).table([2.0])
        img = load_image("skimage:astronaut", ".", rows)
        cap = np.clip(add_gaussian_noise(blur(img, t.psf[:, 0]), 0.005, np.random.default_rng(0)), 0, 1)
        out = deconvolve(cap, t.psf[:, 0], channel_axis=-1, device=dev, reference="g", iterations_tv=20, iterations_cross=20)
        return float(10 * np.log10(1 / np.mean((out - img) ** 2)))

    psnr, t = measure(run, repeat)
    return [Case("pipeline", f"design -> table -> capture -> reconstruction, {rows} rows", t, None, {"psnr_db": psnr},
                 {}, None, {})]


RUNNERS = {"fft": bench_fft, "psf": bench_psf, "solve": bench_solve, "pipeline": bench_pipeline}


# --------------------------------------------------------------------------------------------
def environment() -> dict:
    import importlib.metadata as md

    def ver(p):
        try:
            return md.version(p)
        except md.PackageNotFoundError:
            return None

    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent,
                             timeout=5).stdout.strip() or None
    except Exception:
        rev = None
    return {
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"), "focalsweep": __version__, "git_revision": rev,
        "python": platform.python_version(), "platform": platform.platform(), "cpu_model": cpu, "cpu_count": os.cpu_count(),
        "packages": {p: ver(p) for p in ("numpy", "scipy", "pyopencl", "pocl-binary-distribution", "reikna", "pyvkfft", "scikit-image")},
    }


def run_bench(devices, workloads, size: str, repeat: int, progress=None) -> dict:
    """Runs every workload on every device; a failing device is recorded with its reason and the
    run goes on; Ctrl-C stops and returns what has finished (marked interrupted)."""
    result: dict[str, Any] = {"schema_version": SCHEMA_VERSION, "environment": environment(), "size": size, "repeat": repeat,
              "workloads": list(workloads), "devices": [], "interrupted": False}
    try:
        for label, make in devices:
            entry = {"label": label, "status": "ok", "cases": [], "errors": []}
            result["devices"].append(entry)
            try:
                dev = make()
                entry["device"] = dev.info.as_dict()
                entry["precision"] = dev.precision
            except Exception as exc:
                entry["status"] = "failed"
                entry["errors"].append({"workload": "device", "error": f"{type(exc).__name__}: {exc}"})
                continue
            for w in workloads:
                if progress:
                    progress(label, w)
                try:
                    entry["cases"] += [c.as_dict() for c in RUNNERS[w](dev, size, repeat)]
                except KeyboardInterrupt:
                    raise
                except Exception as exc:  # out of resources, build failure: report, go on
                    entry["status"] = "partial"
                    entry["errors"].append({"workload": w, "error": f"{type(exc).__name__}: {exc}"})
    except KeyboardInterrupt:
        result["interrupted"] = True
    return result


def compare(new: dict, old: dict) -> list[dict]:
    """Ratios old/new of median time per (device key, case); flagged when beyond the spread."""
    def index(r):
        out = {}
        for d in r.get("devices", []):
            key = d.get("device", {}).get("key", d["label"])
            for c in d.get("cases", []):
                out[(key, c["workload"], c["name"])] = c["ours"]
        return out

    a, b = index(new), index(old)
    rows = []
    for k in sorted(set(a) & set(b)):
        na, ob = a[k], b[k]
        ratio = ob["median_s"] / na["median_s"]
        spread = max((na["max_s"] - na["min_s"]) / na["median_s"], (ob["max_s"] - ob["min_s"]) / ob["median_s"], 0.05)
        rows.append({"device": k[0], "workload": k[1], "case": k[2], "old_s": ob["median_s"], "new_s": na["median_s"],
                     "speedup": ratio, "significant": abs(math.log(ratio)) > math.log1p(spread)})
    return rows


SCHEMA = {
    "type": "object",
    "required": ["schema_version", "environment", "size", "repeat", "devices", "interrupted"],
    "properties": {
        "schema_version": {"const": SCHEMA_VERSION},
        "size": {"enum": list(SIZES)},
        "repeat": {"type": "integer", "minimum": 1},
        "interrupted": {"type": "boolean"},
        "environment": {"type": "object", "required": ["date", "focalsweep", "python", "cpu_model", "packages"]},
        "devices": {"type": "array", "items": {
            "type": "object", "required": ["label", "status", "cases", "errors"],
            "properties": {
                "status": {"enum": ["ok", "partial", "failed"]},
                "cases": {"type": "array", "items": {
                    "type": "object", "required": ["workload", "name", "ours", "accuracy"],
                    "properties": {"ours": {"type": "object", "required": ["median_s", "min_s", "max_s", "runs"]}}}},
            }}},
    },
}


def write_report(result: dict, out: Path) -> dict[str, Path]:
    from .paths import atomic_write

    out.mkdir(parents=True, exist_ok=True)
    stamp = result["environment"]["date"].replace(":", "").replace("-", "")[:15]
    paths = {"json": out / f"bench-{stamp}.json", "md": out / f"bench-{stamp}.md", "png": out / f"bench-{stamp}.png"}
    with atomic_write(paths["json"], "w") as fh:
        json.dump(result, fh, indent=1)
    env = result["environment"]
    L = [f"# focalsweep bench ({result['size']}, {result['repeat']} repeats)", "",
         f"- {env['date']}; focalsweep {env['focalsweep']} ({env['git_revision']}); {env['cpu_model']}; python {env['python']}",
         "- packages: " + ", ".join(f"{k} {v}" for k, v in env["packages"].items() if v),
         "- times are medians (min–max); ratio = reference time / ours (higher is better for us)" + (
             "; **interrupted: partial results**" if result["interrupted"] else ""), ""]
    for d in result["devices"]:
        dv = d.get("device", {})
        L += [f"## {d['label']} — {d['status']}", "",
              f"{dv.get('platform_version', '')}; driver {dv.get('driver_version', '')}; precision {d.get('precision', '')}", ""]
        for e in d["errors"]:
            L.append(f"- **{e['workload']} failed**: {e['error']}")
        L += ["", "| workload | case | ours [s] | reference [s] | ratio | accuracy | throughput |", "|---|---|---|---|---|---|---|"]
        for c in d["cases"]:
            o = c["ours"]
            r = c.get("reference")
            acc = ", ".join(f"{k} {v:.2e}" for k, v in c["accuracy"].items())
            thr = ", ".join(f"{k} {v:.3g}" for k, v in c["throughput"].items())
            L.append(f"| {c['workload']} | {c['name']} | {o['median_s']:.4f} ({o['min_s']:.4f}–{o['max_s']:.4f}) | "
                     f"{r['median_s']:.4f} |" if r else f"| {c['workload']} | {c['name']} | {o['median_s']:.4f} "
                     f"({o['min_s']:.4f}–{o['max_s']:.4f}) | – |")
            L[-1] += (f" {c['ratio_reference_over_ours']:.2f}× |" if r else " – |") + f" {acc} | {thr} |"
        L.append("")
    L += side_by_side(result)
    L.append(f"![accuracy against time]({paths['png'].name})")
    with atomic_write(paths["md"], "w") as fh:
        fh.write("\n".join(L) + "\n")
    _plot(result, paths["png"])
    return paths


def side_by_side(result: dict) -> list[str]:
    """Markdown: every case's median on every device in one table, the fastest marked, and one
    'fastest device' line per workload (by the sum of its cases' medians on devices that ran all)."""
    devs = [d for d in result["devices"] if d["cases"]]
    if len(devs) < 2:
        return []
    cases = []
    for d in devs:
        for c in d["cases"]:
            if (c["workload"], c["name"]) not in cases:
                cases.append((c["workload"], c["name"]))
    t = {(d["label"], c["workload"], c["name"]): c["ours"]["median_s"] for d in devs for c in d["cases"]}
    L = ["## Devices side by side (median seconds; fastest in bold)", "",
         "| workload | case | " + " | ".join(d["label"] for d in devs) + " |", "|---|---|" + "---|" * len(devs)]
    for wl, name in cases:
        vals = [t.get((d["label"], wl, name)) for d in devs]
        best = min(v for v in vals if v is not None)
        L.append(f"| {wl} | {name} | " + " | ".join("–" if v is None else (f"**{v:.4f}**" if v == best else f"{v:.4f}")
                                               for v in vals) + " |")
    L.append("")
    for wl in dict.fromkeys(w for w, _ in cases):
        names = [n for w, n in cases if w == wl]
        tot = {d["label"]: sum(t[(d["label"], wl, n)] for n in names) for d in devs
               if all((d["label"], wl, n) in t for n in names)}
        if len(tot) >= 2:
            order = sorted(tot, key=lambda k: tot[k])
            L.append(f"- fastest device for {wl}: **{order[0]}** ({tot[order[0]]:.3f} s over its {len(names)} cases; "
                     f"next {order[1]} {tot[order[1]] / tot[order[0]]:.2f}x slower)")
    return L + [""]


def _plot(result: dict, path: Path) -> None:
    from .figures import subplots
    from .paths import atomic_write

    fig, axes = subplots(1, 2, figsize=(11, 4), dpi=110)
    for ax, wl, key in ((axes[0], "solve-accuracy", "max_abs_vs_float64_at_full_iterations"), (axes[1], "psf-accuracy", "rel_l2_vs_high")):
        for d in result["devices"]:
            pts = [(c["ours"]["median_s"], c["accuracy"][key], c["name"])
                   for c in d["cases"] if c["workload"] == wl and key in c["accuracy"]]
            if pts:
                ax.plot([p[0] for p in pts], [max(p[1], 1e-9) for p in pts], "o", label=d["label"])
                for x, y, n in pts:
                    ax.annotate(n, (x, max(y, 1e-9)), fontsize=5)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("seconds")
        ax.set_ylabel(key)
        ax.set_title(wl)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    fig.tight_layout()
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png")
