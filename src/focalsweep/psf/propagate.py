"""Host side of kernels/propagate.cl (this module builds it: ``kernels``): the transforms' cost model,
the pixel rule and the binning of the fine intensity into pixels. The 2D pupil is psf/pupil.py, the
transforms onto the sensor window psf/transforms.py; the engine that walks the nodes is psf/engine.py.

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

from ..errors import ConfigError
from ..runtime import tuning
from ..runtime.device import mapped, max_work_group  # noqa: F401 - max_work_group was defined here
from ..runtime.fft_choice import choose_backend
from ..runtime.fft_sizes import fast_len
from ..runtime.typed_kernels import KernelFile


def kernels(dev):
    """propagate.cl's kernels on *dev*, with typed and named arguments (focalsweep/runtime/typed_kernels.py)."""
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

    from ..paths import cache_dir, write_text_atomic
    from ..runtime.fft_choice import time_backend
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
        self.local: tuple | None = None  # (work-group,) of pixel_rows once chosen (focalsweep.runtime.tuning)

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
