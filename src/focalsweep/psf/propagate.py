"""Host side of kernels/propagate.cl: the 2D pupil, the transforms onto the sensor window and the
binning of the fine intensity into pixels (the engine that walks the nodes is psf/engine.py).

Pupil (``Pupils``): the area-averaged field of one wavelength at the reference sensor distance,
synthesised on the device (``pupil_average``) from sub-sample phases (lens + the exact
sensor-side sphere) reduced mod 2 pi in float64 on the host. The wavelength-independent
sub-sample geometry is computed once per d_ref.

Transforms onto the window (one interface: ``field(t, chirp, lam_nm, d_mm)`` returns the fine
field and how to read it; both take the residual defocus as a separable chirp c(xi) =
exp(i pi (psi - 1/d_ref) xi^2 / lambda), phases reduced mod 2 pi in float64):

``MatrixDFT``
    F = By^T (t By) with By = c x exp(-2 pi i xi x / (lambda d)): the pupil straight onto the
    fine sensor samples (cost ~ N^2 M + M^2 N). The products run on a ``Gemm`` provider: host
    BLAS on zero-copy maps (CPU devices) or the tiled ``cgemm`` kernel (elsewhere).
``GriddedDFT``
    the chirped pupil spread onto a coarse grid of the window's band first (ES kernel,
    deapodized), then the matrix DFT from there; with host products (CPU devices) that DFT runs
    as K-point FFTs over the pixel grid (``PixelGridDFT``: the window's nodes are pixels plus
    Gauss-Legendre offsets, so the factor folds exactly), 3-5x faster than the products.
``PaddedFFT``
    the chirped pupil zero-padded to NF (``chirp_pad``) and one FFT; NF is set so the output
    pitch is at most both p / oversample and the intensity's Nyquist spacing lambda d / 4R, and
    the intensity is read back bilinearly (measured 0.7-1.4 % from the matrix DFT at oversample 3).

``choose_transform`` picks one per wavelength by an estimated cost (the matrix-product and FFT
rates measured on the device it runs on, ``device_rates``, cached per device; the constants below,
from the 2-core development machine, only where none is given), among the transforms that meet the
settings' tolerance (the FFT path's bilinear read is 2.1 % off the matrix DFT: only the fast
preset admits it).

``Accumulator``: integrates |F|^2 over each pixel by a Gauss-Legendre rule of ``oversample``
nodes per side (``pixel_rule``; the matrix DFT computes the field at exactly those nodes, so a
read at magnification 1 is the rule itself; magnified reads interpolate bilinearly between nodes),
and adds the result, times one weight per channel (a weights buffer, any number of channels), to
the table. The rule and the bilinear reads are separable: ``intensity`` once per field, then per
read ``pixel_locate`` (where each node reads), ``pixel_rows`` (every row over the pixels' x
nodes) and ``accumulate_scaled`` (those rows over the y nodes, into the table): ~OS reads per
sample instead of 4 OS^2 per pixel (6 ms against 43 ms per read at 256² x 7², PoCL).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import pyopencl.array as cla

from .. import tuning
from ..device import mapped, max_work_group  # noqa: F401 - max_work_group was defined here
from ..errors import ConfigError
from ..fft import choose_backend, fast_len, next_smooth
from ..threads import cpu_workers, in_blocks
from ..typed_kernels import KernelFile


def kernels(dev):
    """propagate.cl's kernels on *dev*, with typed and named arguments (focalsweep/typed_kernels.py)."""
    return KernelFile(dev, "propagate.cl")


TUNE_MIN_ITEMS = 512 * 512  # pupil_synth is swept on the first pupil this large (accumulate: 128 x 128)
log = logging.getLogger("focalsweep.psf")

# flop rates of the two transforms, measured on the 2-core development machine inside a table run
# (numpy BLAS complex64 1024^2 x 1024 x 518 in about 45 ms: ~50 GFLOP/s; pocketfft 1024^2
# complex64 in 13.6 ms: ~7.7 GFLOP/s at 5 N log2 N)
RATE_GEMM, RATE_FFT = 50e9, 7.7e9


FFT_SAMPLES_PER_PIXEL = 3  # at least; the pixel rule's nodes are read from this grid bilinearly
# the FFT path's error against the matrix DFT at those samples, measured (novem-focal, 550 nm, 40 and
# 128 px windows, pupil 512, automatic pixel nodes): 2.1 % relative L2. "auto" takes the FFT only
# where the settings' tolerance admits that.
FFT_PATH_ERROR = 2.2e-2


def fft_size(settings, aperture_radius_mm: float, lam_nm: float, d_mm: float, pitch_um: float) -> int:
    """FFT length whose output pitch lambda d / (N delta) is at most p / 3 and the intensity's
    Nyquist spacing lambda d / (4 R) (sampling only at p / 2 gave 9.5 %). A finer grid for more
    pixel-rule nodes would cost the square of it; the FFT path's error against the matrix DFT is
    measured in tests/test_psf.py and bench/psf.py."""
    R = aperture_radius_mm
    delta = 2 * R / settings.pupil_n
    lamd = lam_nm * 1e-6 * d_mm
    q = min(pitch_um * 1e-3 / FFT_SAMPLES_PER_PIXEL, lamd / (4 * R))
    return fast_len(max(settings.pupil_n, int(math.ceil(lamd / (delta * q)))), "host")


def choose_transform(settings, aperture_radius_mm, lam_nm, d_mm, pitch_um, window_px, nodes: int,
                     rates: dict | None = None) -> tuple[str, dict]:
    """mft or fft for one wavelength, by estimated time (or as the settings say); ``rates``
    {"gemm", "fft"} in flop/s, measured on the device (``device_rates``), else the constants."""
    N, MF = settings.pupil_n, window_px * nodes
    NF = fft_size(settings, aperture_radius_mm, lam_nm, d_mm, pitch_um)
    r_gemm, r_fft = (rates or {}).get("gemm", RATE_GEMM), (rates or {}).get("fft", RATE_FFT)
    est = {"mft": 8.0 * (N * N * MF + MF * MF * N) / r_gemm,
           "fft": 5.0 * NF * NF * math.log2(NF * NF) / r_fft + 4.0 * NF * NF * 8 / 10e9}
    if settings.transform in ("mft", "fft"):
        return settings.transform, est
    if settings.transform != "auto":
        raise ConfigError(f"transform must be auto, mft or fft, got {settings.transform!r}.")
    if settings.tolerance < FFT_PATH_ERROR:  # accuracy first: the FFT path misses this tolerance
        return "mft", est
    return min(est, key=lambda k: est[k]), est


RATE_PROBE: dict[str, Any] = {"gemm": (512, 512, 256), "fft": 512}  # (M, K, N) complex product; N x N complex FFT


def device_rates(dev, gemm) -> dict:
    """The matrix-product and FFT rates (flop/s) of this device, measured once on a complex64
    (512 x 512) @ (512 x 256) product through ``gemm`` and a 512^2 FFT through the backend chosen
    for it, cached per device and product kind (``psf-rates.json``), so the transform choice
    follows the device it runs on rather than the machine the constants came from."""
    import json

    from ..fft import time_backend
    from ..paths import cache_dir, write_text_atomic
    from ..timing import timed

    path = cache_dir() / "psf-rates.json"
    key = f"{dev.info.key}|{gemm.kind}|{dev.precision}"
    try:
        cache = json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError):
        cache = {}
    if key in cache:
        return cache[key]
    M, K, N = RATE_PROBE["gemm"]
    rng = np.random.default_rng(0)
    A = cla.to_device(dev.queue, (rng.standard_normal((M, K)) + 1j * rng.standard_normal((M, K))).astype(dev.complex_dtype))
    B = cla.to_device(dev.queue, (rng.standard_normal((K, N)) + 1j * rng.standard_normal((K, N))).astype(dev.complex_dtype))
    C = cla.empty(dev.queue, (M, N), dev.complex_dtype)

    def product():
        gemm(A, B, C)
        dev.queue.finish()

    _, t_gemm = timed(product, 3, warmup=True)
    n = RATE_PROBE["fft"]
    backend = choose_backend(dev, (n, n), dev.complex_dtype, pad=False).backend
    t_fft = time_backend(backend, (n, n), dev.complex_dtype) * 1e-3
    rates = {"gemm": 8.0 * M * N * K / t_gemm, "fft": 5.0 * n * n * math.log2(n * n) / t_fft, "fft_backend": backend.name}
    cache[key] = rates
    try:
        write_text_atomic(path, json.dumps(cache, indent=1))
    except OSError as exc:
        log.warning("could not cache the PSF transform rates in %s (%s)", path, exc)
    log.info("PSF transform rates on %s: matrix products %.1f GFLOP/s (%s), FFT %.1f GFLOP/s (%s)", dev.info.label,
             rates["gemm"] / 1e9, gemm.kind, rates["fft"] / 1e9, backend.name)
    return rates


def pixel_rule(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The Gauss-Legendre rule of a pixel: n nodes in [-1, 1] (x p / 2 from the pixel centre) and
    weights scaled to sum n (so a pixel's sum times (p / n)^2 is its integral)."""
    g, w = np.polynomial.legendre.leggauss(int(n))
    return g, w * (n / 2.0)


def chirp(xi: np.ndarray, psi_res: float, lam_nm: float, dtype) -> np.ndarray:
    """exp(i pi psi_res xi^2 / lambda), the phase reduced mod 2 pi in float64 first."""
    lam = lam_nm * 1e-6
    return np.exp(1j * np.mod(math.pi * psi_res * xi**2 / lam, 2 * math.pi)).astype(dtype)


BUILTIN_SCHEMES = ("rings", "ring-sectors", "sectors")


def synth_layout(optic) -> dict | None:
    """What ``pupil_synth`` needs of an optic: its paraxial power P, an ideal lens's focal length fi,
    and for a DOE of rings and sectors the region table and every ring and level edge as r^2
    (mm^2, float64; turned into integer thresholds per sub-sample grid by ``synth_tables``). None
    where the phase is only known to Python (a registered fusion scheme, another optic): those
    pupils are averaged from host phases."""
    from .optic import DOEOptic, IdealLens

    if isinstance(optic, IdealLens):
        return {"P": 1.0 / optic.focal_length_mm, "fi": optic.focal_length_mm, "n_rings": 0, "n_sectors": 1, "twist": 0.0}
    if not isinstance(optic, DOEOptic) or optic.design.fusion.scheme not in BUILTIN_SCHEMES:
        return None
    des = optic.design
    fu = des.fusion
    R = des.aperture_radius_mm
    rings = fu.n_rings if fu.scheme != "sectors" else 1
    edges2 = (fu.edges()[:-1] * R) ** 2 if fu.scheme != "sectors" else np.zeros(0)
    amap = fu.focus_of_region()
    L, p = int(des.levels), int(des.phase_order)
    level_edges2 = []  # per focus: r^2 where psi L / p crosses 1, 2, ... (psi = (sqrt(r^2 + f^2) - f) / lambda_i)
    for fc in des.foci:
        f, lam = fc.focal_length_mm, fc.design_wavelength_nm * 1e-6
        jmax = int(math.floor((math.hypot(R, f) - f) / lam * L / p)) + 1
        s_ = np.arange(1, jmax + 1) * (p * lam / L)
        level_edges2.append(s_ * (2 * f + s_))
    regions = [(amap[g], des.foci[amap[g]].focal_length_mm, L / (p * des.foci[amap[g]].design_wavelength_nm * 1e-6),
                des.max_height_um(des.foci[amap[g]])) for g in range(fu.n_regions)]
    return {"P": 0.0, "fi": 0.0, "n_rings": rings, "n_sectors": fu.n_sectors if fu.scheme != "rings" else 1,
            "twist": math.radians(fu.sector_twist_deg) if fu.scheme == "ring-sectors" else 0.0,
            "edges2": edges2, "level_edges2": level_edges2, "regions": regions, "L": L}


def synth_tables(layout: dict, R: float, ns: int) -> dict:
    """The integer m2 = (r / h)^2 thresholds of one sub-sample grid (ns per side, h = R / ns):
    an edge at r^2 = e is reached by the sub-samples with m2 >= ceil(e / h^2)."""
    h2 = (R / ns) ** 2
    if ns > 32768:
        raise ConfigError(f"pupil_n x subsamples = {ns} exceeds 32768 per side (the device's integer radii).")
    out = {"rim": ns * ns, "ring_thr": np.ones(1, np.int32), "zone": np.zeros(4), "thr": np.zeros(1, np.int32)}
    if not layout["n_rings"]:
        return out
    if len(layout["edges2"]):
        out["ring_thr"] = np.ceil(np.asarray(layout["edges2"]) / h2).astype(np.int32)
    offs, thr = [], []
    o = 0
    for e in layout["level_edges2"]:
        offs.append((o, len(e)))
        thr.append(np.ceil(e / h2).astype(np.int64))
        o += len(e)
    out["thr"] = np.minimum(np.concatenate(thr), 2**31 - 1).astype(np.int32)
    out["zone"] = np.array([[offs[fi][0], offs[fi][1], f, scale] for fi, f, scale, _ in layout["regions"]]).ravel()
    return out


def ideal_moments(eq: np.ndarray, settings, h: float) -> np.ndarray:
    """(N, 4) complex: per sample column i, sum_b eq[i S + b] ax_b^q for q = 0..3, ax_b = (mx_b^2 -
    mxc^2) h^2 in float64 (pupil_ideal's separable sum; the rows share the table)."""
    N, S = settings.pupil_n, settings.subsamples
    ns = N * S
    mx = (2 * np.arange(ns) + 1 - ns).reshape(N, S).astype(np.float64)
    mxc = (S * (2 * np.arange(N) + 1) - ns).astype(np.float64)
    ax = (mx**2 - mxc[:, None] ** 2) * (h * h)  # mm^2, as the remainder's slope is per mm^2
    return np.stack([(eq.reshape(N, S) * ax**q).sum(axis=1) for q in range(4)], axis=1)


_RIM: dict = {}  # (N, S) -> the samples the rim crosses


def rim_samples(N: int, S: int) -> np.ndarray:
    """Pixel indices j N + i (int32) of the samples with sub-samples on both sides of the rim (m2 =
    mx^2 + my^2 <= (N S)^2 for some, not all): pupil_ideal leaves them to pupil_synth (which takes
    them as (i, j) pairs). Geometry only: kept per (N, S)."""
    if (N, S) not in _RIM:
        ns = N * S
        a = np.abs(S * (2 * np.arange(N, dtype=np.int64) + 1) - ns)
        hi2, lo2 = (a + S - 1) ** 2, np.maximum(a - (S - 1), 0) ** 2
        rows, B = [], max(1, 2**20 // N)
        for j0 in range(0, N, B):  # blocks of rows: "all inside" fails and "all outside" fails
            jj, ii = np.nonzero((hi2[None, :] + hi2[j0:j0 + B, None] > ns * ns) & (lo2[None, :] + lo2[j0:j0 + B, None] <= ns * ns))
            rows.append((jj + j0) * N + ii)
        while len(_RIM) >= 8:
            _RIM.pop(next(iter(_RIM)))
        _RIM[(N, S)] = np.concatenate(rows).astype(np.int32)
    return _RIM[(N, S)]


class Pupils:
    """Area-averaged 2D pupil fields of one optic, one per (wavelength, d_ref): synthesized on the
    device sub-sample by sub-sample for the built-in optics (``pupil_synth``), else averaged from
    sub-sample phases computed on the host (``pupil_average``)."""

    def __init__(self, optic, settings, dev):
        self.optic, self.settings, self.dev = optic, settings, dev
        self._geometry: dict = {}  # host path: d_ref -> sub-sample geometry
        self._tables: dict = {}  # device path: sub-samples per side -> uploaded integer thresholds
        self.layout = synth_layout(optic)
        if self.layout is None:
            log.info("2D pupils of %s from host phases (a fusion scheme the device kernel does not know)",
                     getattr(optic, "name", type(optic).__name__))

    def _subsamples(self, d_ref):
        """lambda-independent float64 geometry at the sub-samples (once per d_ref)."""
        if d_ref not in self._geometry:
            s = self.settings
            R = self.optic.aperture_radius_mm
            ns = s.pupil_n * s.subsamples
            ds_ = 2 * R / ns
            xs = (np.arange(ns) + 0.5) * ds_ - R
            X, Y = np.meshgrid(xs, xs)
            r2 = X * X + Y * Y
            sphere = r2 / (np.sqrt(r2 + d_ref * d_ref) + d_ref)  # OPD of the sensor-side sphere, mm
            base = self.optic.lens_base(X, Y) if hasattr(self.optic, "lens_base") else None
            self._geometry[d_ref] = (X, Y, sphere, ds_, base)
        return self._geometry[d_ref]

    def pupil(self, wavelength_nm: float, d_ref: float):
        """Device array (N, N) of the area-averaged pupil field at the reference sensor distance."""
        if self.layout is not None:
            return self._synth(wavelength_nm, d_ref)
        dev, s = self.dev, self.settings
        X, Y, sphere, ds_, base = self._subsamples(d_ref)
        k = 2 * math.pi / (wavelength_nm * 1e-6)
        lens = self.optic.phase_from_base(base, wavelength_nm) if base is not None else self.optic.phase_rad(X, Y, wavelength_nm)
        phase = np.mod(lens + k * sphere, 2 * math.pi).astype(dev.real_dtype)  # reduced in float64, sent at the precision
        ph = cla.to_device(dev.queue, phase)
        t = cla.empty(dev.queue, (s.pupil_n, s.pupil_n), dev.complex_dtype)
        R = self.optic.aperture_radius_mm
        kernels(dev).get("pupil_average")((s.pupil_n, s.pupil_n), None, ph, t, s.pupil_n, s.subsamples, ds_, R, R * R)
        return t

    def _synth(self, wavelength_nm: float, d_ref: float):
        dev, s, L = self.dev, self.settings, self.layout
        assert L is not None  # the device path runs only for the layouts its kernel knows
        rdt, cdt = dev.real_dtype, dev.complex_dtype
        R = self.optic.aperture_radius_mm
        ns = s.pupil_n * s.subsamples
        h = R / ns
        lam = wavelength_nm * 1e-6
        xs = (2 * np.arange(ns) + 1 - ns) * h
        eq = np.exp(1j * np.mod(math.pi * xs * xs * (1.0 / d_ref - L["P"]) / lam, 2 * math.pi))  # float64, then sent
        par = np.array([h, 2 * math.pi / lam, d_ref, L["fi"]])
        levels = int(L.get("L", 1))
        if L["n_rings"]:  # every level's phase per region at this wavelength
            a = float(self.optic.phase_from_base(1.0, wavelength_nm))  # rad per um of glass
            hf = np.array([r[3] for r in L["regions"]])
            elev = np.exp(1j * np.mod(a * hf[:, None] * np.arange(levels)[None, :] / levels, 2 * math.pi)).ravel()
        else:
            elev = np.ones(1)
        if ns not in self._tables:  # the grid's integer thresholds, uploaded once
            tb = synth_tables(L, R, ns)
            self._tables[ns] = [cla.to_device(dev.queue, np.asarray(v, dtype)) for v, dtype in (
                (np.array([tb["rim"], levels]), np.int32), (tb["ring_thr"], np.int32), (tb["zone"], rdt), (tb["thr"], np.int32),
                (np.array([L["twist"]]), np.float64 if dev.info.fp64 else np.float32))]
        ipar, ring_thr, zone, thr, twist = self._tables[ns]
        t = cla.empty(dev.queue, (s.pupil_n, s.pupil_n), cdt)
        gshape = (s.pupil_n, s.pupil_n)
        eq_d, par_d = cla.to_device(dev.queue, eq.astype(cdt)), cla.to_device(dev.queue, par.astype(rdt))
        ideal = not L["n_rings"]
        listed = ipar  # pupil_synth's sample list: none (a placeholder) for a DOE's whole grid
        if ideal:  # every sample inside the rim in O(1) from per-axis moments, then the rim's samples
            X = ideal_moments(eq, s, h)  # (N, 4) complex -> planar (8, N): real parts, then imaginary
            mom = cla.to_device(dev.queue, np.ascontiguousarray(np.concatenate([X.real.T, X.imag.T]), rdt))
            # eight samples per work-item as vectors (float32; double8 breaks PoCL 3.0's build, see spread_cols)
            vec = 8 if s.pupil_n % 8 == 0 and rdt == np.float32 else 1
            ki = kernels(dev).get("pupil_ideal", PS_S=s.subsamples, PI_VEC=vec)
            a = np.abs(s.subsamples * (2 * np.arange(s.pupil_n, dtype=np.int64) + 1) - ns)
            near2 = cla.to_device(dev.queue, (np.maximum(a - (s.subsamples - 1), 0) ** 2).astype(np.int32))
            vshape = (s.pupil_n // vec, s.pupil_n)

            def launch_ideal(local):
                ki(vshape, local, t, mom, near2, par_d, ns * ns, s.pupil_n)

            launch_ideal(tuning.local_2d(dev, "pupil_ideal", ki.kernel, vshape, launch_ideal, min_items=TUNE_MIN_ITEMS // 8))
            rim = rim_samples(s.pupil_n, s.subsamples)
            if not len(rim):
                return t
            listed = cla.to_device(dev.queue, np.stack([rim % s.pupil_n, rim // s.pupil_n], axis=1).astype(np.int32))
        k = kernels(dev).get("pupil_synth", PS_S=s.subsamples, PS_IDEAL=int(ideal), PS_LIST=int(ideal))
        args = (t, eq_d, listed, par_d, ipar, ring_thr, zone, cla.to_device(dev.queue, elev.astype(cdt)), thr, twist, s.pupil_n,
                L["n_rings"], L["n_sectors"])
        if ideal:
            k((len(rim),), None, *args)
            return t

        def launch(local):
            k(gshape, local, *args)

        launch(tuning.local_2d(dev, "pupil_synth", k.kernel, gshape, launch, min_items=TUNE_MIN_ITEMS))
        return t


def gemm_tile(dev) -> int:
    """The cgemm tile side: the largest of 16, 8, 4 whose square fits the work-group limit (the
    kernel's own limit at that tile, and the local memory of two complex tiles)."""
    for t in (16, 8, 4):
        k = dev.kernel("propagate.cl", "cgemm", {"TILE": t})
        fits_mem = 2 * t * t * dev.complex_dtype.itemsize <= int(dev.cl_device.local_mem_size)
        if t * t <= max_work_group(dev, k) and fits_mem:
            return t
    raise ConfigError(f"{dev.info.label} allows fewer than 16 work-items per group: the cgemm kernel cannot run there; "
                      "use gemm='host'.")


class Gemm:
    """C = A @ B on device arrays: host BLAS on zero-copy maps, or the tiled cgemm kernel."""

    def __init__(self, dev, kind: str):
        if kind == "auto":
            kind = "host" if dev.info.is_cpu and not getattr(dev, "resident", False) else "opencl"
        if kind not in ("host", "opencl"):
            raise ConfigError(f"gemm must be auto, host or opencl, got {kind!r}.")
        self.dev, self.kind = dev, kind
        self.tile = gemm_tile(dev) if kind == "opencl" else 0
        from .. import BLAS_THREAD_TIMEOUT

        log.info("PSF matrix products: %s (%s device%s)", kind, dev.info.device_type,
                 f", {self.tile}x{self.tile} work-groups" if self.tile else f"; OpenBLAS thread timeout: {BLAS_THREAD_TIMEOUT}")

    def __call__(self, A, B, C):
        dev = self.dev
        if self.kind == "host":
            q = dev.queue
            with mapped(q, A, write=False) as a, mapped(q, B, write=False) as b, mapped(q, C, write=True, read=False) as c:
                np.matmul(a, b, out=c)
            return
        M, K = A.shape
        N = B.shape[1]
        T = self.tile
        gs = (-(-N // T) * T, -(-M // T) * T)
        kernels(dev).get("cgemm", TILE=T)(gs, (T, T), A, B, C, M, N, K)


class MatrixDFT:
    """The pupil onto MF fine samples per side at xf (mm), through two matrix products."""

    name = "mft"
    wrap = False

    def __init__(self, dev, xi: np.ndarray, xf: np.ndarray, pad_px: int, gemm: Gemm):
        self.dev, self.xi, self.xf, self.pad_px, self.gemm = dev, xi, xf, int(pad_px), gemm
        N, MF = len(xi), len(xf)
        cdt = dev.complex_dtype
        self.F = cla.empty(dev.queue, (MF, MF), cdt)
        self._factor_key: Any = None
        if gemm.kind != "host":  # the device-side factors and intermediate (host BLAS needs none)
            self.Dm, self.Bx, self.Tm = (cla.empty(dev.queue, (N, MF), cdt) for _ in range(3))
            self.ByT = cla.empty(dev.queue, (MF, N), cdt)
            self.cv = cla.empty(dev.queue, (N,), cdt)

    def _factor(self, lam_nm: float, d_mm: float) -> np.ndarray:
        """exp(-2 pi i xi x / (lambda d)) in float64 reduced mod 2 pi, kept for the last (lambda, d)."""
        key = (lam_nm, d_mm)
        if self._factor_key != key:
            lam = lam_nm * 1e-6
            ph = np.mod(-2 * math.pi * self.xi[:, None] * self.xf[None, :] / (lam * d_mm), 2 * math.pi)
            self._Dh = np.exp(1j * ph).astype(self.dev.complex_dtype)
            if self.gemm.kind != "host":
                self.Dm.set(self._Dh)
            self._factor_key = key
        return self._Dh

    def field(self, t, c_host: np.ndarray, lam_nm: float, d_mm: float):
        """(F, its side, its padding in pixels, the scale of a read: 1 = the window's own nodes)."""
        Dh = self._factor(lam_nm, d_mm)
        dev, N, MF = self.dev, len(self.xi), len(self.xf)
        if self.gemm.kind == "host":
            # CPU device: the factors and both products in host memory (BLAS), the pupil and the
            # result through zero-copy maps; the y factor is the x factor transposed
            bx = Dh * c_host[:, None]
            with mapped(dev.queue, t, write=False) as th, mapped(dev.queue, self.F, write=True, read=False) as fh:
                np.matmul(bx.T, th @ bx, out=fh)
        else:
            self.cv.set(c_host)
            kernels(dev).get("chirp_factors")((MF, N), None, self.Dm, self.cv, self.Bx, self.ByT, N, MF)
            self.gemm(t, self.Bx, self.Tm)
            self.gemm(self.ByT, self.Tm, self.F)
        return self.F, MF, self.pad_px, 1.0


def es_kernel(w: int, sigma: float):
    """The "exponential of semicircle" gridding kernel phi(z) = exp(beta (sqrt(1 - (2 z / w)^2) - 1)),
    |z| <= w / 2 coarse samples (Barnett et al., FINUFFT), with beta for the upsampling sigma; and
    its Fourier transform Phi(nu) = int phi(z) exp(-2 pi i nu z) dz by Gauss-Legendre in z = w/2 sin t
    (smooth there)."""
    beta = 0.97 * math.pi * w * (1 - 0.5 / sigma)

    def phi(z):
        u = np.clip(1 - (2 * np.asarray(z) / w) ** 2, 0, None)
        return np.where(np.abs(z) <= w / 2, np.exp(beta * (np.sqrt(u) - 1)), 0.0)

    g, gw = np.polynomial.legendre.leggauss(64)
    th = g * math.pi / 2
    z, dz = w / 2 * np.sin(th), w / 2 * np.cos(th) * (math.pi / 2) * gw

    def Phi(nu):
        nu = np.asarray(nu, dtype=np.float64)
        return (np.exp(beta * (np.cos(th) - 1)) * dz * np.cos(2 * math.pi * nu[..., None] * z)).sum(-1)

    return phi, Phi


def gridding_width(tolerance: float, sigma: float) -> int:
    """Kernel width (coarse samples) for a relative field error ``tolerance`` at upsampling sigma:
    the ES kernel's error is about exp(-pi w sqrt(1 - 1/sigma)) (FINUFFT); measured in
    tests/test_psf.py and bench/psf.py."""
    return int(min(16, max(4, math.ceil(math.log(1 / tolerance) / (math.pi * math.sqrt(1 - 1 / sigma))) + 1)))


class PixelGridDFT:
    """The coarse grid's DFT onto the window's pixel nodes as FFTs over the pixel grid, exactly.

    The factor is exp(-2 pi i n u) with n = m - m0 the coarse index and u = (j + g / 2) / K at pixel
    j and Gauss-Legendre node g (in pixels) when the coarse period holds K pixels. Split n = r + q K
    (0 <= r < K): exp(-2 pi i n u) = exp(-2 pi i r j / K) exp(-i pi r g / K) exp(-i pi q g), since
    exp(-2 pi i q j) = 1. So one side of the product is: fold the Q blocks of K coarse samples with
    weights exp(-i pi q g) (a Q x nodes matrix), twiddle by exp(-i pi r g / K), a K-point FFT per
    node, read at j mod K (the pixels are consecutive: two runs). Cost ~ B K nodes (Q + log K) per
    side for B rows against B Mc MF for the matrix product (Mc = 832 coarse samples onto MF = 1834
    nodes, 2 cores: 38 ms against 225-340 ms for the two complex64 products); the same numbers to
    float32 rounding (tests/test_psf.py)."""

    def __init__(self, j: np.ndarray, g: np.ndarray, K: int, cdt):
        j = np.asarray(j)
        self.g, self.K, self.cdt = np.asarray(g, np.float64), int(K), np.dtype(cdt)
        if len(j) > self.K:
            raise ConfigError(f"{len(j)} pixels do not fit one period of {self.K}")
        if not np.array_equal(j, np.arange(j[0], j[0] + len(j))):
            raise ConfigError("the pixel grid's pixels must be consecutive")
        # j mod K as (output start, FFT start, length) runs: up to the wrap to 0, then the rest
        P = len(j)
        jm = np.mod(j, self.K)
        wrap = int(np.argmax(jm == 0)) if (jm[1:] == 0).any() else P
        self.runs = [(0, int(jm[0]), wrap), (wrap, 0, P - wrap)]
        self.P = P
        r = np.arange(self.K)
        self.twiddle = np.exp(-1j * math.pi * np.outer(r, self.g) / self.K).astype(self.cdt)  # (K, nodes)
        self.workers = cpu_workers()

    def side(self, A: np.ndarray, n0: int, out: np.ndarray | None = None, scale: np.ndarray | None = None) -> np.ndarray:
        """A (B, L) times the factor along its last axis (L coarse samples, n = index - n0), times
        *scale* per output column if given: (B, pixels x nodes), pixel-major (the order of xf),
        into *out* if given. The rows go in blocks to one thread per core (numpy's element-wise
        steps run on one core each: 832 coarse samples onto 1834 nodes 85 -> 38 ms on 2 cores)."""
        B = A.shape[0]
        res = np.empty((B, self.P * len(self.g)), self.cdt) if out is None else out
        if self.workers == 1 or B < 64:
            self._rows(A, n0, res, scale)
            return res
        in_blocks(lambda a, b: self._rows(A[a:b], n0, res[a:b], scale), B, self.workers, "pixel-dft")
        return res

    def _rows(self, A: np.ndarray, n0: int, res: np.ndarray, scale: np.ndarray | None) -> None:
        import scipy.fft

        B, L = A.shape
        K, nodes = self.K, len(self.g)
        q0 = -(-n0 // K)
        start = q0 * K - n0  # where index 0 sits on the zero-padded axis of whole blocks
        Q = -(-(start + L) // K)
        Z = np.zeros((B, Q * K), self.cdt)
        Z[:, start:start + L] = A
        c = np.exp(-1j * math.pi * np.outer(np.arange(Q) - q0, self.g)).astype(self.cdt)  # (Q, nodes)
        Y = np.matmul(Z.reshape(B, Q, K).transpose(0, 2, 1), c)  # (B, K, nodes)
        Y *= self.twiddle
        Y = scipy.fft.fft(Y, axis=1, workers=1, overwrite_x=True)
        r3 = res.reshape(B, self.P, nodes)
        for o, f, n in self.runs:
            if n:
                r3[:, o:o + n] = Y[:, f:f + n]
        if scale is not None:
            res *= scale

    def product(self, U: np.ndarray, n0: int, inv_phi: np.ndarray, out: np.ndarray) -> None:
        """out = D^T U D / (Phi Phi^T) for the square coarse grid U (both axes centred at n0)."""
        G = self.side(U.T, n0, scale=inv_phi)  # U^T D / Phi: (L, MF)
        self.side(G.T, n0, out=out, scale=inv_phi)  # G^T D = D^T U D, / Phi


_GRID_FACTORS: dict = {}  # (coarse size, width, sigma, dtype, window grid) -> coarse DFT factor / Phi


class GriddedDFT:
    """The matrix DFT on a coarse grid: the chirped pupil decimated to the band the window sees.

    The window reads the chirped pupil's transform only at |f| <= f_max = max|x| / (lambda d). The
    pupil is spread onto a grid of pitch delta' = 1 / (2 sigma f_max) (``spread_cols`` then
    ``spread_rows``, an ES kernel of w coarse samples), transformed there and divided by the
    kernel's transform Phi(f delta') (deapodization): the aliases the coarse grid folds in are
    damped by the kernel to about exp(-pi w sqrt(1 - 1/sigma)) of the field. In coarse units the
    factor exp(-2 pi i xi' x / (lambda d)) = exp(-2 pi i (m - m0) x / (2 sigma x_max)) and Phi do
    not depend on lambda d: one factor per window grid; only the spreading weights follow lambda
    d. The grid is sized for the walk's smallest
    lambda d; with host products each field trims it to the aperture at its own lambda d (the
    factor's centred rows: Mc falls as 1 / (lambda d)). Cost ~ w N (N + Mc) for the spreading and
    Mc^2 MF + MF^2 Mc for the products, against N^2 MF + MF^2 N direct."""

    name = "mft"
    wrap = False

    def __init__(self, dev, xi: np.ndarray, xf: np.ndarray, pad_px: int, gemm: Gemm, lamd_min_mm2: float,
                 tolerance: float, sigma: float = 1.25, pixel_grid: tuple | None = None):
        self.dev, self.xi, self.xf, self.pad_px, self.gemm = dev, xi, xf, int(pad_px), gemm
        self.sigma, self.w = float(sigma), gridding_width(tolerance, sigma)
        self.xmax = float(np.abs(xf).max())
        N, MF = len(xi), len(xf)
        # xf = (j + g / 2) p (pixels j, Gauss-Legendre nodes g, pitch p): with host products the two
        # matrix products become FFTs over the pixel grid (PixelGridDFT), exactly, once sigma is
        # raised so that one period of the coarse factor spans a whole (5-smooth) number K of pixels
        self.pixel_dft: PixelGridDFT | None = None
        if pixel_grid is not None and gemm.kind == "host":
            j, g, p = pixel_grid
            K = next_smooth(int(math.ceil(2 * self.sigma * self.xmax / p)))
            self.sigma = K * p / (2 * self.xmax)  # >= the given sigma: the aliases only damp more
            self.pixel_dft = PixelGridDFT(np.asarray(j), np.asarray(g, np.float64), K, dev.complex_dtype)
        self.delta = float(xi[1] - xi[0])
        self.Mc = self.coarse_size(N, self.delta, self.xmax, lamd_min_mm2, self.w, self.sigma)
        self.m0 = self.Mc // 2
        self.phi, Phi = es_kernel(self.w, self.sigma)
        cdt = dev.complex_dtype
        key = (self.Mc, self.w, self.sigma, cdt.str, hash(xf.tobytes()))
        u = xf / (2 * self.sigma * self.xmax)  # f delta' in cycles per coarse sample
        self.inv_phi = (1.0 / Phi(u)).astype(dev.real_dtype)
        self.Dh: Any = None  # the coarse factor / Phi for the matrix products (the FFTs need none)
        if self.pixel_dft is None:
            if key not in _GRID_FACTORS:  # one factor per window grid, kept across engines (a table's entries)
                D = np.exp(-2j * math.pi * np.mod(np.outer(np.arange(self.Mc) - self.m0, u), 1.0)) / Phi(u)[None, :]
                while len(_GRID_FACTORS) >= 4:
                    _GRID_FACTORS.pop(next(iter(_GRID_FACTORS)))
                _GRID_FACTORS[key] = D.astype(cdt)
            self.Dh = _GRID_FACTORS[key]
        self.F = cla.empty(dev.queue, (MF, MF), cdt)
        self.u1 = cla.empty(dev.queue, (self.Mc, N), cdt)
        self.u2 = cla.empty(dev.queue, (self.Mc, self.Mc), cdt)
        if gemm.kind != "host":
            self.Bx = cla.to_device(dev.queue, self.Dh)
            self.ByT = cla.to_device(dev.queue, np.ascontiguousarray(self.Dh.T))
            self.Tm = cla.empty(dev.queue, (self.Mc, MF), cdt)
        self._taps_key: float | None = None
        self._taps: Any = None

    @staticmethod
    def coarse_size(N: int, delta_mm: float, xmax_mm: float, lamd_min_mm2: float, w: int, sigma: float) -> int:
        """Coarse samples per side: the aperture plus the kernel's half-width, at the smallest pitch
        (the smallest lambda d of the walk)."""
        return int(2 * math.ceil(0.5 * N * delta_mm * 2 * sigma * xmax_mm / lamd_min_mm2 + w / 2 + 1))

    @staticmethod
    def worth_it(N: int, MF: int, lamd_min_mm2: float, xmax_mm: float, delta_mm: float, tolerance: float,
                 sigma: float = 1.25) -> bool:
        """Whether gridding saves work against the direct product (by the flop counts above)."""
        w = gridding_width(tolerance, sigma)
        Mc = GriddedDFT.coarse_size(N, delta_mm, xmax_mm, lamd_min_mm2, w, sigma)
        direct = N * N * MF + MF * MF * N
        gridded = Mc * Mc * MF + MF * MF * Mc + w * N * (N + Mc)
        return gridded < 0.8 * direct

    def _weights(self, lamd: float):
        """Coarse samples per side at this lambda d (the host products trim the grid to the aperture
        there: fewer at longer lambda d; the device products keep the walk's largest), spreading
        weights (host, float64) and starts (host and device); cached for the last lambda d."""
        if self._taps_key != lamd:
            dp = lamd / (2 * self.sigma * self.xmax)  # coarse pitch, mm
            N = len(self.xi)
            Mc = self.Mc
            if self.gemm.kind == "host":
                Mc = min(self.Mc, self.coarse_size(N, self.delta, self.xmax, lamd, self.w, self.sigma))
            T = int(math.ceil(self.w * dp / self.delta)) + 2
            T = min(T, N)
            xc = (np.arange(Mc) - Mc // 2) * dp
            # fine samples j with |xc - xi_j| < w dp / 2: from ceil((xc - w dp/2 - xi_0) / delta)
            s0 = np.ceil((xc - 0.5 * self.w * dp - self.xi[0]) / self.delta).astype(np.int64)
            s0 = np.clip(s0, 0, N - T)
            j = s0[:, None] + np.arange(T)[None, :]
            W = self.phi((xc[:, None] - self.xi[j]) / dp)
            self._taps = (Mc, W, j, cla.to_device(self.dev.queue, s0.astype(np.int32)), T)
            self._taps_key = lamd
        return self._taps

    def field(self, t, c_host: np.ndarray, lam_nm: float, d_mm: float):
        dev, N, MF = self.dev, len(self.xi), len(self.xf)
        Mc, W, j, s0, T = self._weights(lam_nm * 1e-6 * d_mm)
        # the weights times the node's chirp at their fine samples (both axes: the pupil is square);
        # a new buffer from the host array (Oclgrind's uninitialized-value check does not count a
        # write into an existing buffer, Array.set, as initialization)
        A = cla.to_device(dev.queue, (W * np.asarray(c_host, np.complex128)[j]).astype(dev.complex_dtype))
        kn = kernels(dev)
        # four x per work-item as one float8 (2x on PoCL, measured); not in float64: PoCL 3.0 builds
        # a program of no kernels from double8 loads on a CPU without AVX-512
        vec = 4 if N % 4 == 0 and dev.real_dtype == np.float32 else 1
        u1 = cla.Array(dev.queue, (Mc, N), dev.complex_dtype, data=self.u1.base_data)  # the first Mc rows' worth
        u2 = cla.Array(dev.queue, (Mc, Mc), dev.complex_dtype, data=self.u2.base_data)
        kn.get("spread_cols", SPREAD_VEC=vec)((N // vec, Mc), None, t, A, s0, u1, N, T)  # (Mc coarse y, N fine x)
        kn.get("spread_rows")((Mc, Mc), None, u1, A, s0, u2, N, Mc, T)  # (Mc y, Mc x)
        if self.pixel_dft is not None:
            with mapped(dev.queue, u2, write=False) as uh, mapped(dev.queue, self.F, write=True, read=False) as fh:
                self.pixel_dft.product(uh, Mc // 2, self.inv_phi, fh)
        elif self.gemm.kind == "host":
            off = (self.Mc - Mc) // 2  # the factor's rows of this grid: the centred block (both sizes even)
            Dh = self.Dh[off:off + Mc]
            with mapped(dev.queue, u2, write=False) as uh, mapped(dev.queue, self.F, write=True, read=False) as fh:
                np.matmul(Dh.T, uh @ Dh, out=fh)
        else:
            self.gemm(self.u2, self.Bx, self.Tm)
            self.gemm(self.ByT, self.Tm, self.F)
        return self.F, MF, self.pad_px, 1.0


class PaddedFFT:
    """The chirped pupil zero-padded to NF and one FFT (large windows); read back periodically."""

    name = "fft"
    wrap = True

    def __init__(self, dev, settings, aperture_radius_mm: float, pitch_um: float):
        self.dev, self.settings, self.R, self.pitch_um = dev, settings, aperture_radius_mm, pitch_um
        self.cv = cla.empty(dev.queue, (settings.pupil_n,), dev.complex_dtype)
        self._bufs: dict = {}

    def field(self, t, c_host: np.ndarray, lam_nm: float, d_mm: float):
        dev, s = self.dev, self.settings
        N = s.pupil_n
        NF = fft_size(s, self.R, lam_nm, d_mm, self.pitch_um)
        if NF not in self._bufs:
            self._bufs[NF] = (cla.empty(dev.queue, (NF, NF), dev.complex_dtype),
                              choose_backend(dev, (NF, NF), dev.complex_dtype, pad=False).backend)
        buf, fft = self._bufs[NF]
        self.cv.set(c_host)
        kernels(dev).get("chirp_pad")((NF, NF), None, t, self.cv, buf, N, NF)
        fft.fft2(buf, out=buf)
        # FFT sample k sits at x = k lambda d / (NF delta) (wrapped): FFT samples per pixel
        delta = 2 * self.R / N
        per_pixel = (self.pitch_um * 1e-3) / (lam_nm * 1e-6 * d_mm / (NF * delta))
        return buf, NF, 0, per_pixel


class Accumulator:
    """out[ch, k] += w[ch] * pixel integrals of |F|^2 read at magnification s, every channel in
    one launch; the weights of all the reads of one wavelength go to the device at once. A field
    is loaded once (its intensity, :meth:`load`), then read by each of its reads (:meth:`add`:
    ``pixel_rows`` integrates every row over the window's pixels, ``accumulate_scaled`` those
    rows over the pixels' other side into the table)."""

    def __init__(self, dev, out, M: int, OS: int, depths: int):
        self.dev, self.out, self.M, self.OS, self.D = dev, out, M, OS, depths
        kn = kernels(dev)
        self.k_locate = {wrap: kn.get("pixel_locate", WRAP=int(wrap), ACC_OS=OS) for wrap in (False, True)}
        self.k_rows = {wrap: kn.get("pixel_rows", WRAP=int(wrap), ACC_OS=OS) for wrap in (False, True)}
        self.li = cla.empty(dev.queue, (M * OS,), np.int32)  # where each pixel node reads (pixel_locate)
        self.lt = cla.empty(dev.queue, (M * OS,), dev.real_dtype)
        self.k_cols = {wrap: kn.get("accumulate_scaled", WRAP=int(wrap), ACC_OS=OS) for wrap in (False, True)}
        self.k_intensity = kn.get("intensity")
        self.I: Any = None  # the loaded field's intensity (load)
        self.R: Any = None  # its rows integrated over the window's pixels (add)
        self.Fn = 0
        g, om = pixel_rule(OS)
        self.nodes = cla.to_device(dev.queue, np.concatenate([g, om]).astype(dev.real_dtype))
        self.w: Any = None
        self.local: tuple | None = None  # (work-group,) of pixel_rows once chosen (focalsweep.tuning)

    def set_weights(self, w: np.ndarray) -> None:
        """w: (reads, channels) for the reads of one wavelength, in walk order."""
        w = np.ascontiguousarray(w, dtype=self.dev.real_dtype)
        if self.w is None or self.w.shape != w.shape:
            self.w = cla.to_device(self.dev.queue, w)
        else:
            self.w.set(w)

    def load(self, F, Fn: int) -> None:
        """|F|^2 of a node's field (Fn x Fn) into the intensity buffer its reads (:meth:`add`) use:
        once per field, not once per bilinear read of a sample."""
        n = Fn * Fn
        if self.I is None or self.I.size < n:
            self.I = cla.empty(self.dev.queue, (n,), self.dev.real_dtype)
        if self.R is None or self.R.size < Fn * self.M:
            self.R = cla.empty(self.dev.queue, (Fn * self.M,), self.dev.real_dtype)
        self.k_intensity((n,), None, F, self.I)
        self.Fn = Fn

    def add(self, pad_px: int, s: float, wrap: bool, k: int, read_index: int) -> None:
        """One read of the loaded field into entry k (see the class)."""
        M, C, Fn = self.M, self.out.shape[0], self.Fn
        rows, cols = self.k_rows[wrap], self.k_cols[wrap]
        self.k_locate[wrap]((M * self.OS,), None, li=self.li, lt=self.lt, M=M, PAD=pad_px, s=s, node=self.nodes)
        rargs = dict(I=self.I, R=self.R, li=self.li, lt=self.lt, M=M, MF=Fn, node=self.nodes)
        if self.local is None:  # the work-group along the pixels, once per accumulator
            self.local = (tuning.local_2d(self.dev, "pixel_rows", rows.kernel, (M, Fn),
                                          lambda local: rows((M, Fn), local, **rargs), min_items=TUNE_MIN_ITEMS // 16),)
        rows((M, Fn), self.local[0], **rargs)
        cols((M, M), None, R=self.R, out=self.out, li=self.li, lt=self.lt, M=M, MF=Fn, base=k * M * M,
             cstride=self.D * M * M, C=C, w=self.w, woff=read_index * C, node=self.nodes)
