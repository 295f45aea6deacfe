"""The transforms of a chirped pupil onto the sensor window (``MatrixDFT``, ``GriddedDFT`` with
``PixelGridDFT``, ``PaddedFFT``) and their matrix products (``Gemm``); which one runs is
psf/propagate.py's cost model (``choose_transform``), the kernels are kernels/propagate.cl."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pyopencl.array as cla

from ..errors import ConfigError
from ..runtime.device import mapped, max_work_group  # noqa: F401 - max_work_group was defined here
from ..runtime.fft_choice import choose_backend
from ..runtime.fft_sizes import next_smooth
from ..threads import cpu_workers, in_blocks
from .propagate import fft_size, gemm_tile, kernels, log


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
            with mapped(dev, A, write=False) as a, mapped(dev, B, write=False) as b, mapped(dev, C, write=True, read=False) as c:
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
            with mapped(dev, t, write=False) as th, mapped(dev, self.F, write=True, read=False) as fh:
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
            with mapped(dev, u2, write=False) as uh, mapped(dev, self.F, write=True, read=False) as fh:
                self.pixel_dft.product(uh, Mc // 2, self.inv_phi, fh)
        elif self.gemm.kind == "host":
            off = (self.Mc - Mc) // 2  # the factor's rows of this grid: the centred block (both sizes even)
            Dh = self.Dh[off:off + Mc]
            with mapped(dev, u2, write=False) as uh, mapped(dev, self.F, write=True, read=False) as fh:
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
