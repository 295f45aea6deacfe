"""The OpenCL ADMM engine (owns kernels/solver.cl).

Scaled-form ADMM for  alpha/2 ||b - K i||^2 + beta ||D i||_1 + gamma sum_m ||D i - D i_m||_1
with slacks z = D i and w_m = D i - D i_m. With gamma = 0 and no references it is exactly the
Split Bregman iteration of Eq. 4 (alpha = mu, rho = lambda). Two boundary models:

``mirror``
    the periodic model on mirror-padded, edge-tapered data. One iteration is
    ``admm_shrink`` (gradient, both shrinkages, both dual updates and the right-hand field q in
    one pass over memory, all channels in one launch), ``admm_divergence`` (r = D^T q), rfft2(r),
    ``admm_fourier`` (I = (alpha conj(K) B + rho R) / (alpha |K|^2 + rho (1+M_c) |D|^2)), irfft2.
``unknown``
    unknown boundaries (Almeida & Figueiredo, IEEE TIP 2013): the data term only on the observed
    pixels, through a slack v = K i that is updated pointwise inside ``admm_shrink``. The pad is
    then free instead of pretending to be data; it costs one more FFT pair per iteration
    (rfft2 of v - d_v, irfft2 of K X), and on the synthetic boundary test it raises the border
    band's PSNR by 2-8 dB and the interior's by 0.2-1 dB.

All state stays on the device for the whole solve; the host only launches (and, with the host
FFT backend, maps the buffers in place: zero-copy on CPU devices). The relative change is
reduced on the device every ``check_every`` iterations, the only host round trip.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..runtime.device import Device, _cl
from ..runtime.fft import FFTBackend
from ..runtime.typed_kernels import KernelFile
from .device_arrays import on_device, reductions, uploaded
from .operators import laplacian_spectrum

log = logging.getLogger("focalsweep.solve")
TUNE_MIN_PIXELS = 256 * 256  # admm_shrink is swept on the first grid at least this large (smaller: too noisy)
_NO_VEC8: set[tuple[str, str]] = set()  # (device, precision) where the 8-wide shrink kernel does not build


def shrink_width(device: Device, W: int) -> int:
    """Pixels per work-item of admm_shrink: 8 (real8 vectors) for float32 rows of a multiple of 8,
    else 1. float64 always runs 1 wide: PoCL 3.0 from pip on an AVX-512 CPU (AMD EPYC, CI) builds the
    double8 variant with builtins compiled without avx512f ("double8 ... changes the ABI") and the
    kernel is then missing (INVALID_KERNEL_NAME) or, from a fresh cache, computes wrong values (an
    error of 1.05 against numpy): float64 is the verification precision, so it takes the plain body."""
    ok = device.precision == "float32" and (device.info.label, device.precision) not in _NO_VEC8
    return 8 if ok and W % 8 == 0 else 1

Callback = Callable[[int, dict, float], None]


class ADMMEngine:
    # the device buffers of buffer_shapes, allocated by name in __init__ (pyopencl arrays)
    img: Any
    ref: Any
    u: Any
    v: Any
    qf: Any
    r: Any
    R: Any
    ktb: Any
    den: Any
    kx: Any
    dv: Any
    wb: Any
    wm: Any
    s: Any
    S: Any
    otf: Any
    taper: Any

    @staticmethod
    def buffer_shapes(C: int, H: int, W: int, M: int, unknown: bool) -> dict[str, tuple[tuple, str]]:
        """Every device buffer of a solve on a (C, H, W) padded grid with M references per channel:
        name -> (shape, "real" | "complex"). The engine allocates exactly these (taper only with taper
        weights; kx, dv, wb, wm and S only with unknown boundaries, ktb only without). Two names share
        a buffer each (see step): r = D^T q is written into img (dead between admm_shrink and the
        inverse transform that writes the next estimate), the data slack's s into kx (admm_shrink
        reads K x at a pixel before it writes s there; the transform of S writes the next K x)."""
        wh = W // 2 + 1
        out = {"img": ((C, H, W), "real"), "ref": ((C, H, W), "real"), "u": ((C, 2, H, W), "real"),
               "v": ((C, max(M, 1), 2, H, W), "real"), "qf": ((C, 2, H, W), "real"),
               "R": ((C, H, wh), "complex"), "den": ((C, H, wh), "real"),
               "otf": ((C, H, wh), "complex"), "taper": ((H, W), "real")}
        if unknown:
            out.update(kx=((C, H, W), "real"), dv=((C, H, W), "real"), wb=((C, H, W), "real"), wm=((H, W), "real"),
                       S=((C, H, wh), "complex"))
        else:  # alpha conj(K) B: the unknown-boundary model takes the data through its slack instead
            out.update(ktb=((C, H, wh), "complex"))
        return out

    @classmethod
    def device_bytes(cls, C: int, H: int, W: int, M: int, unknown: bool, itemsize: int) -> int:
        """Device memory of those buffers (itemsize of the real type; complex is twice that)."""
        return sum(int(np.prod(shape)) * itemsize * (2 if kind == "complex" else 1)
                   for shape, kind in cls.buffer_shapes(C, H, W, M, unknown).values())

    def __init__(self, device: Device, fft: FFTBackend, b_pad: np.ndarray, refs: np.ndarray, *, iso: bool = True,
                 mask: np.ndarray | None = None, otf: np.ndarray | None = None, taper: np.ndarray | None = None):
        """An engine for (C, H, W) grids (the shape of *b_pad*, which is loaded as the first image).
        *mask*: (H, W), 1 on the observed pixels: the unknown-boundary model (else mirror). *otf*:
        (C, H, W // 2 + 1), also settable by :meth:`configure`. *taper*: (H, W) edge-taper
        weights (:func:`boundary.taper_weights`): then :meth:`load` takes mirror-padded data and
        tapers it on the device (needs *otf*); without, the data is used as given."""
        _cl()  # configures the PoCL cache before pyopencl is imported
        import pyopencl.array as cla

        self.device, self.fft, self.queue = device, fft, device.queue
        self.cla = cla
        C, H, W = b_pad.shape
        self.shape = (C, H, W)
        self.refs_host = np.asarray(refs, dtype=np.int32).reshape(C, -1)
        self.M = self.refs_host.shape[1]
        self.iso = bool(iso)
        self.vec = shrink_width(device, W)
        self.shrink_local: int | None = None  # work-group along a row (None: the runtime's)
        self.tuning: dict | None = None  # admm_shrink's measured choice, set before the first step
        rdt, cdt = device.real_dtype, device.complex_dtype
        q = self.queue
        unknown = mask is not None
        shapes = self.buffer_shapes(C, H, W, self.M, unknown)
        self.kernels = KernelFile(device, "solver.cl")  # typed calls (focalsweep/runtime/typed_kernels.py)
        self._k_zero = self.kernels.get("set_zero")
        self._k_copy = self.kernels.get("copy_real")
        for name, (shape, kind) in shapes.items():
            if name not in ("den", "wm", "taper", "otf"):  # constants: uploaded below, or see _constant
                setattr(self, name, self._zeroed(cla.empty(q, shape, rdt if kind == "real" else cdt)))
        self._const: dict = {}  # (kind, weights) -> device buffer, for the OTF in _otf_host
        self._otf_host: np.ndarray | None = None
        self.otf = cla.empty(q, shapes["otf"][0], cdt)
        if otf is not None:
            self._set_otf(otf)
        self.taper = None if taper is None else on_device(q, taper, rdt)
        self.refs = on_device(q, np.full((C, max(self.M, 1)), -1, np.int32), np.int32)
        self.unknown = unknown
        if self.unknown:
            # the observed pixels; admm_shrink's data slack takes (wb + r t) / (wm + r) with wb = m b,
            # wm = m and r = rho_v / alpha: the same as (alpha m b + rho_v t) / (alpha m + rho_v)
            self.wm = on_device(q, mask, rdt)
            self.s = self.kx  # see buffer_shapes
        else:  # small placeholders for the unused kernel arguments
            self.kx = self.dv = self.wb = self.wm = self.s = self._zeroed(cla.empty(q, 1, rdt))
        self.r = self.img  # see buffer_shapes
        self._alpha = self._ktb_scale = 1.0  # the weights configure set (the data term's alpha, ktb's)
        self._k_mask_data = self.kernels.get("mask_data")
        self._k_blend = self.kernels.get("taper_blend")
        self._k_otf = self.kernels.get("otf_apply")
        self._k_scale = self.kernels.get("scale_real")
        self.load(b_pad)
        self.rho_v = 0.0
        self._shrink_variants: dict = {}
        self._div_variants: dict = {}
        self._k_fourier = self.kernels.get("admm_fourier")
        self._k_fourier_unk = self.kernels.get("admm_fourier_unknown")
        self._prev: Any = None
        self._active_M = 0
        self._groups = [(0, C, 0)]
        self._refresh = False

    # ------------------------------------------------------------------------------------------
    def load(self, b_pad: np.ndarray) -> None:
        """A new image on the same grid, prepared on the device: the padded data is uploaded as the
        starting estimate (edge-tapered toward its own blur first when the engine has taper
        weights: then *b_pad* is the mirror-padded, untapered data); with unknown boundaries the
        data on the observed pixels (mask x data: the taper leaves them as they are) and K x of
        the estimate, with the mirror model conj(K) B. The Fourier-domain constants of
        :meth:`configure` stay on the device; the reference images do not (take them again with
        :meth:`snapshot_reference` or ``configure(ref_images=...)``). Call :meth:`configure` before
        the next :meth:`run`."""
        if tuple(np.shape(b_pad)) != self.shape:
            raise ValueError(f"this engine solves {self.shape} grids, got {np.shape(b_pad)}")
        self._loaded = np.asarray(b_pad)
        self.iterations_done = 0
        if self._otf_host is not None:  # every preparation needs the OTF: else the first configure's
            self._prepare()

    def _prepare(self) -> None:
        """The loaded image on the device (what :meth:`load` says), with the current OTF."""
        C, H, W = self.shape
        uploaded(self.img, self._loaded)
        plane = (H * W, C)
        if self.unknown:
            self._k_mask_data(plane, None, self.wm, self.img, self.wb)
        if self.taper is not None:
            # ref as scratch: the reference images are taken (snapshot_reference) after the image is
            # loaded. (A view of qf's first half, whose every element admm_shrink writes before it is
            # read, made Oclgrind report admm_divergence's output as uninitialized.)
            self._apply_otf(self.img, self.ref)
            self._k_blend(plane, None, self.img, self.ref, self.taper)
        if self.unknown:
            self._apply_otf(self.img, self.kx)  # K x of the starting estimate; later kept by the iteration
        else:
            self.fft.rfft2(self.img, self.ktb)
            self._k_otf((self.ktb.size,), None, self.otf, self.ktb, 1)
            self._ktb_scale = 1.0  # ktb = conj(K) B; configure scales it to alpha conj(K) B
        self.iterations_done = 0

    def _apply_otf(self, x, out) -> None:
        """out = K x (periodic convolution with the PSF), through R as scratch."""
        self.fft.rfft2(x, self.R)
        self._k_otf((self.R.size,), None, self.otf, self.R, 0)
        self.fft.irfft2(self.R, self.shape[-1], out, destroy_input=True)

    def _set_otf(self, otf: np.ndarray) -> None:
        self._const.clear()
        self._otf_host = otf
        uploaded(self.otf, otf)

    def _otf_parts(self):
        """(|K|^2 (C, H, W // 2 + 1), the Laplacian's spectrum (H, W // 2 + 1)) of the current OTF in
        the device's real precision (configure's denominators; not kept: 16 bytes per RGB pixel)."""
        _, H, W = self.shape
        rdt = self.device.real_dtype
        k = np.asarray(self._otf_host)
        k2 = np.empty(k.shape, rdt)
        np.add(np.square(k.real, dtype=rdt), np.square(k.imag, dtype=rdt), out=k2)
        return k2, laplacian_spectrum((H, W), rdt)

    def _constant(self, key, make):
        """A device buffer computed once per OTF (``make()`` on the host) and kept."""
        buf = self._const.get(key)
        if buf is None:
            host = make()
            dt = self.device.complex_dtype if np.iscomplexobj(host) else self.device.real_dtype
            buf = self._const[key] = on_device(self.queue, host, dt)
        return buf

    def configure(self, otf: np.ndarray, *, alpha: float, rho: float, use_refs: bool, refresh: bool = False,
                  ref_images=None, rho_v: float | None = None) -> None:
        """Set the weights. The Fourier-domain denominators are computed once per OTF in float64
        on the host and kept on the device, so a batch of images on one engine computes them once;
        a new OTF (another object than the last) is uploaded and the loaded image prepared again
        with it (its estimate starts over)."""
        C, H, W = self.shape
        refs = self.refs_host if use_refs else np.full_like(self.refs_host, -1)
        mc = (refs >= 0).sum(axis=1)
        if otf is not self._otf_host:
            self._set_otf(otf)
            self._prepare()
        mc_key = tuple(int(m) for m in mc)

        def den(weight):
            # in the device's precision (the first image's two weight sets took 81 ms at 1036 x 1384
            # in float64; float32 rounding of the sum is 6e-8 relative, the OTF itself is float32)
            k2, lap = self._otf_parts()
            k2 *= k2.dtype.type(weight)
            for c in range(C):
                k2[c] += lap * k2.dtype.type(rho * (1 + int(mc[c])))
            return k2

        self._alpha = float(alpha)
        if self.unknown:
            self.rho_v = float(alpha / 30 if rho_v is None else rho_v)
            self.den = self._constant(("den", self.rho_v, rho, mc_key), lambda: den(self.rho_v))
            self._zeroed(self.dv)
        else:
            if self._ktb_scale != alpha:
                self._k_scale((2 * self.ktb.size,), None, self.ktb.data, alpha / self._ktb_scale)  # complex as 2 reals
                self._ktb_scale = float(alpha)
            self.den = self._constant(("den", alpha, rho, mc_key), lambda: den(alpha))
        # refs rows are packed (valid entries first); channels with equal counts share a launch
        packed = np.full((C, max(self.M, 1)), -1, np.int32)
        counts = []
        for c in range(C):
            valid = [int(r) for r in refs[c] if r >= 0]
            packed[c, : len(valid)] = valid
            counts.append(len(valid))
        uploaded(self.refs, packed)
        self._groups = []  # (first channel, number of channels, reference count)
        for c, n in enumerate(counts):
            if self._groups and self._groups[-1][2] == n:
                first, k, _ = self._groups[-1]
                self._groups[-1] = (first, k + 1, n)
            else:
                self._groups.append((c, 1, n))
        self._active_M = max(counts) if counts else 0
        self._refresh = bool(refresh)
        if ref_images is not None:
            uploaded(self.ref, ref_images)
        self._zeroed(self.u)
        self._zeroed(self.v)

    def _copy(self, src, dst) -> None:
        """dst[:] = src (same size) by the copy_real kernel (see kernels/solver.cl)."""
        n = src.nbytes // self.device.real_dtype.itemsize
        self._k_copy((n,), None, src.data, dst.data)  # bare buffers: complex arrays are copied as reals, knowingly

    def _zeroed(self, arr):
        """arr set to 0 by the set_zero kernel (not a fill: see kernels/solver.cl); returns arr."""
        n = arr.nbytes // self.device.real_dtype.itemsize
        if n:
            self._k_zero((n,), None, arr.data)  # a bare buffer: complex arrays are zeroed as reals, knowingly
        return arr

    def snapshot_reference(self) -> None:
        """Use the current estimate as the fixed reference images (the Eq. 4 results)."""
        self._copy(self.img, self.ref)

    # ------------------------------------------------------------------------------------------
    def _shrink_kernel(self, nref: int, vec: int | None = None):
        """admm_shrink specialised at compile time (NREF, ISO, UNK, VEC), built once per variant."""
        vec = self.vec if vec is None else vec
        key = (nref, self.iso, self.unknown, vec)
        k = self._shrink_variants.get(key)
        if k is None:
            try:
                k = self._shrink_variants[key] = self.kernels.get("admm_shrink", NREF=nref, ISO=int(self.iso),
                                                                  UNK=int(self.unknown), VEC=vec)
            except _cl().LogicError as exc:
                if vec == 1:
                    raise
                # a device whose compiler drops the 8-wide variant (as PoCL did with double8: shrink_width)
                _NO_VEC8.add((self.device.info.label, self.device.precision))
                log.warning("admm_shrink with %s-wide %s vectors does not build on %s (%s); using one pixel per "
                            "work-item (the same results, slower)", vec, self.device.precision,
                            self.device.info.label, exc)
                self.vec = 1
                return self._shrink_kernel(nref, 1)
        return k

    def _divergence(self) -> None:
        """Enqueue admm_divergence (r = D^T q), as many pixels per work-item as admm_shrink may take
        (shrink_width; 1 where the 8-wide variant did not build)."""
        C, H, W = self.shape
        vec = shrink_width(self.device, W)
        k = self._div_variants.get(vec)
        if k is None:
            try:
                k = self._div_variants[vec] = self.kernels.get("admm_divergence", VEC=vec)
            except _cl().LogicError:
                if vec == 1:
                    raise
                _NO_VEC8.add((self.device.info.label, self.device.precision))  # shrink_width says 1 from now on
                return self._divergence()
        k((W // vec, H, C), None, self.qf, self.r, H, W)

    def _shrink(self, beta: float, gamma: float, rho: float, vec: int, local: int | None) -> None:
        """Enqueue admm_shrink over every channel group, *vec* pixels per work-item, work-groups of
        *local* along a row (None: the runtime's choice)."""
        C, H, W = self.shape
        ref = self.img if self._refresh else self.ref
        for first, count, nref in self._groups:
            k = self._shrink_kernel(nref, vec)
            vec = self.vec if vec > self.vec else vec  # the 8-wide variant did not build: 1 wide
            k((W // vec, H, count), (local, 1, 1) if local else None, img=self.img, ref=ref, u=self.u, v=self.v,
              q=self.qf, refs=self.refs, ms=max(self.M, 1), H=H, W=W, kb=beta / rho,
              kg=gamma / rho if gamma > 0 else 0.0, kx=self.kx, dv=self.dv, wb=self.wb, wm=self.wm, s=self.s,
              rho_v=self.rho_v / self._alpha, global_offset=(0, 0, first))

    def _tune_shrink(self, beta: float, gamma: float, rho: float) -> None:
        """admm_shrink's vector width and work-group along a row: the device's measured choice
        (focalsweep.runtime.tuning; swept on this engine's buffers the first time a device runs it, before
        the first iteration, whose state is then restored), applied where this grid allows it."""
        from ..runtime import tuning
        from ..runtime.device import max_work_group

        C, H, W = self.shape

        def candidates():
            out = {}
            for vec in (1, 8) if self.vec == 8 else (1,):
                limit = max_work_group(self.device, self._shrink_kernel(self._groups[0][2], vec).kernel)
                if vec > self.vec:  # the 8-wide variant did not build here (_shrink_kernel fell back)
                    continue
                for lx in [None, *tuning.local_extents(W // vec, limit)]:
                    out[f"vec{vec}/{lx or 'auto'}"] = (lambda vec=vec, lx=lx: self._shrink(beta, gamma, rho, vec, lx))
            return out

        rec = tuning.choose(self.device, "admm_shrink", candidates, finish=self.queue.finish,
                            default=f"vec{self.vec}/auto", sweep=H * W >= TUNE_MIN_PIXELS)
        self._zeroed(self.u)  # the sweep iterated on this engine's state: back to configure()'s
        self._zeroed(self.v)
        if self.unknown:
            self._zeroed(self.dv)
            self._apply_otf(self.img, self.kx)  # admm_shrink wrote s into kx's buffer: K x again
        vec_txt, lx_txt = rec["choice"].split("/")
        vec = min(int(vec_txt[3:]), self.vec)  # 8 only where the rows allow it (shrink_width)
        lx = None if lx_txt == "auto" else int(lx_txt)
        self.vec, self.shrink_local = vec, lx if lx and (W // vec) % lx == 0 else None
        self.tuning = {**rec, "applied": f"vec{self.vec}/{self.shrink_local or 'auto'}"}

    def step(self, beta: float, gamma: float, rho: float) -> None:
        C, H, W = self.shape
        if self.tuning is None:
            self._tune_shrink(beta, gamma, rho)
        self._shrink(beta, gamma, rho, self.vec, self.shrink_local)
        if self.unknown:  # s (in kx's buffer) -> S; r = D^T q into img's buffer next
            self.fft.rfft2(self.s, self.S)
        self._divergence()
        self.fft.rfft2(self.r, self.R)
        if self.unknown:
            self._k_fourier_unk((self.R.size,), None, self.otf, self.den, self.R, self.S, rho, self.rho_v)
            self.fft.irfft2(self.S, W, self.kx, destroy_input=True)
        else:
            self._k_fourier((self.R.size,), None, self.ktb, self.den, self.R, rho)
        self.fft.irfft2(self.R, W, self.img, destroy_input=True)
        self.iterations_done += 1

    def transforms_only(self) -> None:
        """The FFTs of one :meth:`step` alone, on the same buffers (for measuring the floor an
        iteration cannot go below; the buffers' contents are spent)."""
        W = self.shape[-1]
        self.fft.rfft2(self.r, self.R)
        if self.unknown:
            self.fft.rfft2(self.s, self.S)
            self.fft.irfft2(self.S, W, self.kx, destroy_input=True)
        self.fft.irfft2(self.R, W, self.img, destroy_input=True)
        self.queue.finish()

    def run(self, iterations: int, *, beta: float, gamma: float, rho: float, tol: float | None = None,
            check_every: int = 10, callback: Callback | None = None, phase: str = "", t0: float | None = None,
            progress: Callable[[int], None] | None = None) -> int:
        """Run up to *iterations*; stop early when the relative change drops below *tol*.

        The relative change (two reductions and a host round trip) is computed every
        *check_every* iterations only where *tol* or *callback* asks for it; *progress(k)* is
        told every iteration enqueued and costs nothing on the device."""
        t0 = time.perf_counter() if t0 is None else t0
        check_every = max(1, int(check_every))
        for k in range(1, iterations + 1):
            checking = (tol is not None or callback is not None) and (k % check_every == 0 or k == iterations)
            if checking:
                if self._prev is None:  # built on first use: a solve without tol or callback never needs them
                    self._prev = self.cla.empty_like(self.img)
                    self._k_diff, self._k_norm = reductions(self.device)
                self._copy(self.img, self._prev)
            self.step(beta, gamma, rho)
            if progress is not None:
                progress(k)
            if checking:
                diff = float(self._k_diff(self.img, self._prev).get())
                norm = float(self._k_norm(self.img).get())
                rel = float(np.sqrt(diff / norm)) if norm > 0 else float(np.sqrt(diff))
                if callback is not None:
                    callback(k, {"phase": phase, "rel_change": rel}, time.perf_counter() - t0)
                if tol is not None and rel < tol:
                    return k
        self.queue.finish()
        return iterations

    def result(self, dtype=np.float64) -> np.ndarray:
        """The current estimate on the padded grid, in *dtype* (None: the device's precision)."""
        out = self.img.get()
        self.img.finish()  # the read's event (and with it *out*) is not kept in img.events (see uploaded)
        return out if dtype is None else out.astype(dtype)
