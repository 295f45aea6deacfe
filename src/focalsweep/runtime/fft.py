"""One FFT interface over device arrays, several backends.

All transforms act on the last two axes of a C-contiguous ``pyopencl.array.Array``; leading
axes are a batch. Conventions follow numpy: the forward transform is unnormalized, the inverse
divides by ``ny * nx``; ``rfft2`` returns ``nx // 2 + 1`` columns and ``irfft2`` needs the
output width ``nx`` (an odd width cannot be inferred from the half spectrum).

Backends (measured in bench/fft.py, results in bench/results/fft-*.md):

``host``
    scipy.fft (pocketfft, every core) on zero-copy mapped buffers. Only for CPU devices,
    where mapping a buffer costs nothing; by far the fastest there.
``vkfft``
    VkFFT through pyvkfft's OpenCL backend, when pyvkfft is installed (``pip install
    focalsweep[vkfft]``; it compiles at install time).
``reikna``
    reikna's FFT: always available, the portable fallback. Fast sizes are powers of two.

:func:`choose_backend` measures the available backends once per (device, shape, dtype), caches
the result on disk, honours an override (``FOCALSWEEP_FFT`` or the ``--fft`` option) and logs
what it chose; nothing is silently substituted.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FFTError
from ..threads import cpu_workers
from .device import Device, _cl, mapped
from .fft_sizes import (  # noqa: F401  (re-exported: fft.next_smooth ... as before)
    BACKENDS,
    VKFFT_CPU_MAX_PRIME,
    fast_len,
    fast_shape,
    largest_prime,
    next_pow2,
    next_smooth,
)
from .typed_kernels import KernelFile

log = logging.getLogger("focalsweep.fft")



# --------------------------------------------------------------------------------------------
def _check(x, ndim_min: int = 2, kind: str = "complex"):
    cla = _array_mod()
    if not isinstance(x, cla.Array):
        raise FFTError(
            f"FFT input must be a pyopencl.array.Array, got {type(x).__name__}; "
            "upload numpy data with pyopencl.array.to_device(device.queue, a)."
        )
    if x.ndim < ndim_min:
        raise FFTError(f"FFT input needs at least 2 dimensions, got shape {x.shape}.")
    if not x.flags.c_contiguous:
        raise FFTError("FFT input must be C-contiguous; copy it first.")
    want_complex = kind == "complex"
    if (x.dtype.kind == "c") != want_complex:
        raise FFTError(f"expected a {kind} array, got dtype {x.dtype}.")


def _array_mod():
    _cl()
    import pyopencl.array as cla

    return cla


def _real_of(dtype) -> np.dtype:
    return np.dtype(np.float64 if np.dtype(dtype) in (np.complex128, np.float64) else np.float32)


def _complex_of(dtype) -> np.dtype:
    return np.dtype(np.complex128 if np.dtype(dtype) in (np.complex128, np.float64) else np.complex64)


class FFTBackend:
    """Interface of every backend."""

    name = "?"

    def __init__(self, device: Device):
        self.device = device
        self.queue = device.queue

    @staticmethod
    def unavailable_reason(device: Device) -> str | None:  # pragma: no cover - overridden
        return None

    # complex <-> complex
    def fft2(self, x, out=None, *, inverse: bool = False):
        raise NotImplementedError

    def rfft2(self, x, out=None):
        raise NotImplementedError

    def irfft2(self, X, nx: int, out=None, *, destroy_input: bool = False):
        """Inverse real transform to width *nx*; ``destroy_input`` lets it overwrite X."""
        raise NotImplementedError

    def fast_len(self, n: int) -> int:
        return fast_len(n, self.name)

    # helpers
    def _empty(self, shape, dtype):
        return _array_mod().empty(self.queue, tuple(shape), np.dtype(dtype))

    def _out(self, out, shape, dtype):
        if out is None:
            return self._empty(shape, dtype)
        if tuple(out.shape) != tuple(shape) or out.dtype != np.dtype(dtype):
            raise FFTError(
                f"output array must have shape {tuple(shape)} and dtype {np.dtype(dtype)}, "
                f"got {out.shape} {out.dtype}."
            )
        return out

    def _half_shape(self, shape):
        return tuple(shape[:-1]) + (shape[-1] // 2 + 1,)

    def _irfft_shape(self, X, nx):
        if not (X.shape[-1] == nx // 2 + 1):
            raise FFTError(
                f"a half spectrum with {X.shape[-1]} columns cannot give width {nx}; "
                f"expected {nx // 2 + 1} columns (nx // 2 + 1)."
            )
        return tuple(X.shape[:-1]) + (nx,)


# --------------------------------------------------------------------------------------------
_PF: list = []  # [binding or None], probed once per process


def pocketfft_with_out():
    """scipy's pocketfft binding (``scipy.fft._pocketfft.pypocketfft``), whose r2c / c2r take an
    output array, so a transform writes straight into a mapped device buffer instead of into a new
    array that is then copied (18.7 MB per transform at 3 x 1080 x 1440 float32: 0.5-1.5 ms of a
    10-15 ms transform, four per unknown-boundary iteration). It is scipy's private module, so it
    is probed once on small arrays against scipy.fft's public results; where it is missing or
    differs, None (the public functions and a copy; logged once)."""
    if not _PF:
        pf = None
        try:
            import scipy.fft
            from scipy.fft._pocketfft import pypocketfft as cand

            x = np.random.default_rng(0).standard_normal((2, 6, 10)).astype(np.float32)
            X = np.empty((2, 6, 6), np.complex64)
            cand.r2c(x, (-2, -1), True, 0, X, 1)
            y = np.empty_like(x)
            cand.c2r(X.copy(), (-1,), 10, False, 2, y, 1)
            if (np.allclose(X, scipy.fft.rfft2(x), atol=1e-5)
                    and np.allclose(y, scipy.fft.irfft(X, n=10, axis=-1), atol=1e-5)):
                pf = cand
        except Exception as exc:  # noqa: BLE001 - any failure means: use the public API
            log.info("host FFT: scipy's pocketfft binding cannot write into given arrays (%s); "
                     "transforms are copied into the mapped buffers", exc)
        else:
            if pf is None:
                log.info("host FFT: scipy's pocketfft binding gave other results than scipy.fft; "
                         "transforms are copied into the mapped buffers")
        _PF.append(pf)
    return _PF[0]


class HostFFT(FFTBackend):
    """scipy.fft on the host, through zero-copy mapped buffers (CPU devices only)."""

    name = "host"

    def __init__(self, device: Device):
        reason = self.unavailable_reason(device)
        if reason:
            raise FFTError(reason)
        super().__init__(device)
        import scipy.fft

        self._sfft = scipy.fft
        self.workers = cpu_workers()
        self._pf = pocketfft_with_out()

    @staticmethod
    def unavailable_reason(device: Device) -> str | None:
        if not device.info.is_cpu:
            return (
                f"the host FFT backend needs a CPU device sharing host memory; "
                f"{device.info.label!r} is a {device.info.device_type} device."
            )
        if getattr(device, "resident", False):
            return "device-resident mode (FOCALSWEEP_DEVICE_RESIDENT=1): the FFT runs on the device, as on a GPU"
        return None

    def _mapped(self, arr, write: bool, read: bool = True):
        return mapped(self.device, arr, write=write, read=read)

    def _inplace(self, f, h):
        # pocketfft transforms a contiguous array of the right dtype in place with
        # overwrite_x=True (measured: 10.4 ms vs 12.5 ms out of place at 1080x1440 on 2 cores)
        r = f(h, axes=(-2, -1), workers=self.workers, overwrite_x=True)
        if not np.shares_memory(r, h):
            h[...] = r

    def fft2(self, x, out=None, *, inverse: bool = False):
        _check(x)
        f = self._sfft.ifft2 if inverse else self._sfft.fft2
        if out is x:
            with self._mapped(x, write=True) as h:
                self._inplace(f, h)
            return x
        out_ = self._empty(x.shape, x.dtype) if out is None else self._out(out, x.shape, x.dtype)
        # copy, then transform in place: cheaper than allocating a fresh result and copying it
        with self._mapped(x, write=False) as hx, self._mapped(out_, write=True, read=False) as ho:
            np.copyto(ho, hx)
            self._inplace(f, ho)
        return out_

    def rfft2(self, x, out=None):
        _check(x, kind="real")
        out_ = self._out(out, self._half_shape(x.shape), _complex_of(x.dtype))
        with self._mapped(x, write=False) as hx, self._mapped(out_, write=True, read=False) as ho:
            if self._pf is not None:  # straight into the mapped output (see pocketfft_with_out)
                self._pf.r2c(hx, (-2, -1), True, 0, ho, self.workers)
            else:
                ho[...] = self._sfft.rfft2(hx, axes=(-2, -1), workers=self.workers)
        return out_

    def irfft2(self, X, nx: int, out=None, *, destroy_input: bool = False):
        _check(X)
        shape = self._irfft_shape(X, nx)
        out_ = self._out(out, shape, _real_of(X.dtype))
        # Inverse along the columns in place, then complex-to-real along the rows into the output:
        # measured 12-16 ms against 21-25 ms for scipy.fft.irfft2 (3 x 1080 x 1440, 2 workers),
        # which copies its input first. Without destroy_input the input is copied to scratch first.
        with self._mapped(X, write=destroy_input) as hX, self._mapped(out_, write=True, read=False) as ho:
            work = hX if destroy_input else hX.copy()
            a = self._sfft.ifft(work, axis=-2, workers=self.workers, overwrite_x=True)
            if self._pf is not None:
                self._pf.c2r(a, (-1,), nx, False, 2, ho, self.workers)
            else:
                ho[...] = self._sfft.irfft(a, n=nx, axis=-1, workers=self.workers, overwrite_x=True)
        return out_


# --------------------------------------------------------------------------------------------
class _ComplexToRealMixin(FFTBackend):
    """Real transforms built from complex ones with the helpers in kernels/fft.cl."""

    def _k(self, dtype, name):
        precision = "float64" if _real_of(dtype) == np.float64 else "float32"
        if precision != self.device.precision:
            raise FFTError(
                f"array precision {np.dtype(dtype)} differs from the device precision "
                f"{self.device.precision}; convert the array or create the Device with "
                f"precision={precision!r}."
            )
        return KernelFile(self.device, "fft.cl").get(name)

    def rfft2(self, x, out=None):
        _check(x, kind="real")
        cdt = _complex_of(x.dtype)
        z = self._empty(x.shape, cdt)
        self._k(x.dtype, "real_to_complex")((x.size,), None, x, z)
        self.fft2(z, z)
        half = self._half_shape(x.shape)
        out_ = self._out(out, half, cdt)
        rows = int(np.prod(x.shape[:-1]))
        self._k(x.dtype, "crop_half")((half[-1], rows), None, z, out_, x.shape[-1], half[-1])
        return out_

    def irfft2(self, X, nx: int, out=None, *, destroy_input: bool = False):
        _check(X)
        shape = self._irfft_shape(X, nx)
        ny = shape[-2]
        batch = int(np.prod(shape[:-2])) if len(shape) > 2 else 1
        z = self._empty(shape, X.dtype)
        self._k(X.dtype, "hermitian_expand")((nx, ny, batch), None, X, z, ny, nx, X.shape[-1])
        self.fft2(z, z, inverse=True)
        out_ = self._out(out, shape, _real_of(X.dtype))
        self._k(X.dtype, "take_real")((z.size,), None, z, out_)
        return out_


class ReiknaFFT(_ComplexToRealMixin, FFTBackend):
    """reikna's FFT (portable; powers of two are its fast sizes)."""

    name = "reikna"

    def __init__(self, device: Device):
        super().__init__(device)
        try:
            from reikna.cluda import ocl_api
        except Exception as exc:  # pragma: no cover - reikna is a hard dependency
            raise FFTError(f"reikna is not importable ({type(exc).__name__}: {exc}); reinstall focalsweep.") from exc
        self._thr = ocl_api().Thread(device.queue)
        self._plans: dict[Any, Any] = {}

    @staticmethod
    def unavailable_reason(device: Device) -> str | None:
        # located, not imported: importing reikna costs 0.3-0.4 s of every process's start-up, also
        # where a cached FFT choice never uses it (a broken install fails in __init__, as an FFTError)
        import importlib.util

        spec = importlib.util.find_spec("reikna")
        locations = list(spec.submodule_search_locations or []) if spec else []
        if not any((Path(loc) / "fft").is_dir() or (Path(loc) / "fft.py").is_file() for loc in locations):
            return "reikna (a dependency of focalsweep) is not installed; reinstall focalsweep."  # pragma: no cover
        return None

    def _plan(self, shape, dtype):
        key = (tuple(shape), np.dtype(dtype).str)
        plan = self._plans.get(key)
        if plan is None:
            from reikna.core import Type
            from reikna.fft import FFT

            nd = len(shape)
            plan = FFT(Type(np.dtype(dtype), shape=tuple(shape)), axes=(nd - 2, nd - 1)).compile(self._thr)
            self._plans[key] = plan
        return plan

    def fft2(self, x, out=None, *, inverse: bool = False):
        _check(x)
        plan = self._plan(x.shape, x.dtype)
        if out is x:
            tmp = self._empty(x.shape, x.dtype)
            plan(tmp, x, inverse=int(bool(inverse)))
            _cl().enqueue_copy(self.queue, x.data, tmp.data, byte_count=x.nbytes)
            return x
        out_ = self._out(out, x.shape, x.dtype)
        plan(out_, x, inverse=int(bool(inverse)))
        return out_


class VkFFT(FFTBackend):
    """VkFFT through pyvkfft's OpenCL backend (optional extra)."""

    name = "vkfft"

    def __init__(self, device: Device):
        reason = self.unavailable_reason(device)
        if reason:
            raise FFTError(reason)
        super().__init__(device)
        import pyvkfft.opencl as vko

        self._vko = vko
        self._apps: dict[Any, Any] = {}

    @staticmethod
    def unavailable_reason(device: Device) -> str | None:
        try:
            import pyvkfft.opencl  # noqa: F401
        except Exception as exc:
            return (
                f"pyvkfft is not installed or failed to load ({type(exc).__name__}: {exc}); "
                "install it with `pip install 'focalsweep[vkfft]'` (needs Debian's "
                "opencl-headers and ocl-icd-opencl-dev)."
            )
        return None

    def _app(self, shape, dtype, r2c: bool, inplace: bool):
        key = (tuple(shape), np.dtype(dtype).str, r2c, inplace)
        app = self._apps.get(key)
        if app is None:
            big = [n for n in shape[-2:] if largest_prime(int(n)) > VKFFT_CPU_MAX_PRIME]
            if big and self.device.info.is_cpu:
                raise FFTError(
                    f"VkFFT on a CPU OpenCL runtime gave wrong results about every other run for lengths with a prime "
                    f"factor above {VKFFT_CPU_MAX_PRIME} (measured: 31, on PoCL and Intel's runtime); {tuple(shape)} has "
                    f"{big}: pad to fft.fast_shape(shape, 'vkfft') (the solver and the PSF engine do) or use the host backend.")
            app = self._vko.VkFFTApp(
                tuple(shape), np.dtype(dtype), queue=self.queue, ndim=2, norm=1,
                r2c=r2c, inplace=inplace,
            )
            self._apps[key] = app
        return app

    def fft2(self, x, out=None, *, inverse: bool = False):
        _check(x)
        inplace = out is x
        out_ = x if inplace else self._out(out, x.shape, x.dtype)
        app = self._app(x.shape, x.dtype, r2c=False, inplace=inplace)
        if inverse:
            app.ifft(x, None if inplace else out_)
        else:
            app.fft(x, None if inplace else out_)
        return out_

    def rfft2(self, x, out=None):
        _check(x, kind="real")
        out_ = self._out(out, self._half_shape(x.shape), _complex_of(x.dtype))
        app = self._app(x.shape, x.dtype, r2c=True, inplace=False)
        app.fft(x, out_)
        return out_

    def irfft2(self, X, nx: int, out=None, *, destroy_input: bool = False):
        _check(X)
        shape = self._irfft_shape(X, nx)
        out_ = self._out(out, shape, _real_of(X.dtype))
        app = self._app(shape, _real_of(X.dtype), r2c=True, inplace=False)
        app.ifft(X if destroy_input else X.copy(), out_)  # VkFFT may overwrite a C2R input
        return out_


_CLASSES = {"host": HostFFT, "vkfft": VkFFT, "reikna": ReiknaFFT}


def available_backends(device: Device) -> dict[str, str | None]:
    """Backend name -> None if usable on *device*, else the reason it is not."""
    return {name: cls.unavailable_reason(device) for name, cls in _CLASSES.items()}


def get_backend(device: Device, name: str) -> FFTBackend:
    """The (per-device memoized) backend *name*; a clear error if it cannot run here."""
    if name not in _CLASSES:
        raise FFTError(f"unknown FFT backend {name!r}; choose one of {', '.join(BACKENDS)}.")
    memo = device.memo.setdefault("fft_backends", {})
    if name not in memo:
        reason = _CLASSES[name].unavailable_reason(device)
        if reason:
            raise FFTError(f"FFT backend '{getattr(name, 'value', name)}' cannot run on this device: {reason}")
        memo[name] = _CLASSES[name](device)
    return memo[name]
