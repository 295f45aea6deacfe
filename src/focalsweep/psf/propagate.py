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
``PaddedFFT``
    the chirped pupil zero-padded to NF (``chirp_pad``) and one FFT; NF is set so the output
    pitch is at most both p / oversample and the intensity's Nyquist spacing lambda d / 4R, and
    the intensity is read back bilinearly (measured 0.7-1.4 % from the matrix DFT at oversample 3).

``choose_transform`` picks one per wavelength by an estimated cost (the matrix-product and FFT
rates measured on the device it runs on, ``device_rates``, cached per device; the constants below,
from the 2-core development machine, only where none is given), among the transforms that meet the
settings' tolerance (the FFT path's bilinear read is 2.1 % off the matrix DFT: only the fast
preset admits it).

``Accumulator``: ``accumulate_scaled`` integrates |F|^2 over each pixel by a Gauss-Legendre rule
of ``oversample`` nodes per side (``pixel_rule``; the matrix DFT computes the field at exactly
those nodes, so a read at magnification 1 is the rule itself; magnified reads interpolate
bilinearly between nodes), and adds the result, times one weight per channel (a weights buffer,
any number of channels), to the table.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pyopencl.array as cla

from ..device import mapped
from ..errors import ConfigError
from ..fft import choose_backend, fast_len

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
    return min(est, key=est.get), est


RATE_PROBE = {"gemm": (512, 512, 256), "fft": 512}  # (M, K, N) complex product; N x N complex FFT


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


class Pupils:
    """Area-averaged 2D pupil fields of one optic, one per (wavelength, d_ref)."""

    def __init__(self, optic, settings, dev):
        self.optic, self.settings, self.dev = optic, settings, dev
        self._geometry: dict = {}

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
        dev, s = self.dev, self.settings
        X, Y, sphere, ds_, base = self._subsamples(d_ref)
        k = 2 * math.pi / (wavelength_nm * 1e-6)
        lens = self.optic.phase_from_base(base, wavelength_nm) if base is not None else self.optic.phase_rad(X, Y, wavelength_nm)
        phase = np.mod(lens + k * sphere, 2 * math.pi).astype(dev.real_dtype)  # reduced in float64, sent at the precision
        ph = cla.to_device(dev.queue, phase)
        t = cla.empty(dev.queue, (s.pupil_n, s.pupil_n), dev.complex_dtype)
        R = self.optic.aperture_radius_mm
        rdt = dev.real_dtype
        dev.kernel("propagate.cl", "pupil_average")(
            dev.queue, (s.pupil_n, s.pupil_n), None, ph.data, t.data, np.int32(s.pupil_n), np.int32(s.subsamples),
            rdt.type(ds_), rdt.type(R), rdt.type(R * R),
        )
        return t


def max_work_group(dev, kernel=None) -> int:
    """The work-group size a launch may use: the device's limit, the kernel's (when given) and the
    cap FOCALSWEEP_MAX_WORK_GROUP (a knob for testing smaller devices: 64, 128, 256)."""
    import os

    cl = __import__("pyopencl")
    limit = int(dev.cl_device.max_work_group_size)
    if kernel is not None:
        limit = min(limit, int(kernel.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE, dev.cl_device)))
    cap = os.environ.get("FOCALSWEEP_MAX_WORK_GROUP", "").strip()
    if cap:
        if not cap.isdigit() or int(cap) < 1:
            raise ConfigError(f"FOCALSWEEP_MAX_WORK_GROUP must be a whole number of work-items, got {cap!r}.")
        limit = min(limit, int(cap))
    return limit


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
        log.info("PSF matrix products: %s (%s device%s)", kind, dev.info.device_type,
                 f", {self.tile}x{self.tile} work-groups" if self.tile else "")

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
        dev.kernel("propagate.cl", "cgemm", {"TILE": T})(dev.queue, gs, (T, T), A.data, B.data, C.data,
                                                          np.int32(M), np.int32(N), np.int32(K))


class MatrixDFT:
    """The pupil onto MF fine samples per side at xf (mm), through two matrix products."""

    name = "mft"
    wrap = False

    def __init__(self, dev, xi: np.ndarray, xf: np.ndarray, pad_px: int, gemm: Gemm):
        self.dev, self.xi, self.xf, self.pad_px, self.gemm = dev, xi, xf, int(pad_px), gemm
        N, MF = len(xi), len(xf)
        cdt = dev.complex_dtype
        self.F = cla.empty(dev.queue, (MF, MF), cdt)
        self._factor_key = None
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
            dev.kernel("propagate.cl", "chirp_factors")(dev.queue, (MF, N), None, self.Dm.data, self.cv.data, self.Bx.data,
                                                        self.ByT.data, np.int32(N), np.int32(MF))
            self.gemm(t, self.Bx, self.Tm)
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
        dev.kernel("propagate.cl", "chirp_pad")(dev.queue, (NF, NF), None, t.data, self.cv.data, buf.data, np.int32(N),
                                                np.int32(NF))
        fft.fft2(buf, out=buf)
        # FFT sample k sits at x = k lambda d / (NF delta) (wrapped): FFT samples per pixel
        delta = 2 * self.R / N
        per_pixel = (self.pitch_um * 1e-3) / (lam_nm * 1e-6 * d_mm / (NF * delta))
        return buf, NF, 0, per_pixel


class Accumulator:
    """out[ch, k] += w[ch] * pixel integrals of |F|^2 read at magnification s, every channel in
    one launch; the weights of all the reads of one wavelength go to the device at once."""

    def __init__(self, dev, out, M: int, OS: int, depths: int):
        self.dev, self.out, self.M, self.OS, self.D = dev, out, M, OS, depths
        self.k_window = dev.kernel("propagate.cl", "accumulate_scaled")
        self.k_wrap = dev.kernel("propagate.cl", "accumulate_scaled", {"WRAP": 1})
        g, om = pixel_rule(OS)
        self.nodes = cla.to_device(dev.queue, np.concatenate([g, om]).astype(dev.real_dtype))
        self.w = None

    def set_weights(self, w: np.ndarray) -> None:
        """w: (reads, channels) for the reads of one wavelength, in walk order."""
        w = np.ascontiguousarray(w, dtype=self.dev.real_dtype)
        if self.w is None or self.w.shape != w.shape:
            self.w = cla.to_device(self.dev.queue, w)
        else:
            self.w.set(w)

    def add(self, F, Fn: int, pad_px: int, s: float, wrap: bool, k: int, read_index: int) -> None:
        M, OS, C = self.M, self.OS, self.out.shape[0]
        rdt = self.dev.real_dtype
        kern = self.k_wrap if wrap else self.k_window
        kern(self.dev.queue, (M, M), None, F.data, self.out.data, np.int32(M), np.int32(OS), np.int32(Fn), np.int32(pad_px),
             rdt.type(s), np.int32(k * M * M), np.int32(self.D * M * M), np.int32(C), self.w.data,
             np.int32(read_index * C), self.nodes.data)
