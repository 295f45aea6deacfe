"""Which FFT backend a device runs at a shape: ``choose_backend`` times every usable backend
(fft.py) on the device once, at the sizes each pads to, and keeps the fastest, per machine, in
focalsweep's cache (``fft-choice.json``); an override (``--fft``, ``FOCALSWEEP_FFT``) is taken as
given and said. ``FFTChoice`` is the record the CLI reports."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import config
from ..errors import FFTError
from ..paths import read_cache, store_cache
from ..timing import timed
from .device import Device
from .fft import FFTBackend, _array_mod, _complex_of, available_backends, fast_shape, get_backend

log = logging.getLogger("focalsweep.fft")
CACHE_FILE = "fft-choice.json"


@dataclass
class FFTChoice:
    backend: FFTBackend
    source: str  # "measured", "cache" or "override"
    times_ms: dict[str, float] = field(default_factory=dict)
    shape: tuple[int, ...] = ()
    dtype: str = ""
    padded: bool = True
    skipped: dict[str, str] = field(default_factory=dict)  # backend -> why it was not timed

    @property
    def name(self) -> str:
        return self.backend.name

    def transform_shape(self, shape=None) -> tuple[int, ...]:
        """The shape to transform: padded to the backend's fast sizes when ``padded``."""
        shape = tuple(shape or self.shape)
        if not self.padded:
            return shape
        return shape[:-2] + fast_shape(shape[-2:], self.name)

    def describe(self) -> str:
        what = "x".join(map(str, self.shape)) + f" {self.dtype}" + (" padded to fast sizes" if self.padded else "")
        if self.times_ms:
            t = ", ".join(f"{k} {v:.2f} ms" for k, v in sorted(self.times_ms.items(), key=lambda kv: kv[1]))
            what += f": {t}"
        if self.skipped:
            what += "; " + ", ".join(f"{k} not timed ({v})" for k, v in sorted(self.skipped.items()))
        return f"{self.name} ({self.source}; {what})"


def time_backend(backend: FFTBackend, shape, dtype, *, repeats: int = 5, budget_s: float = 1.0) -> float:
    """Median milliseconds of one forward transform (warm-up and compile excluded)."""
    cla = _array_mod()
    dtype = np.dtype(dtype)
    shape = tuple(shape)
    rng = np.random.default_rng(0)
    if dtype.kind == "c":
        host = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(dtype)
        x = cla.to_device(backend.queue, host)
        out = cla.empty_like(x)
        run = lambda: backend.fft2(x, out)  # noqa: E731
    else:
        x = cla.to_device(backend.queue, rng.standard_normal(shape).astype(dtype))
        out = backend._empty(backend._half_shape(shape), _complex_of(dtype))
        run = lambda: backend.rfft2(x, out)  # noqa: E731

    def once():
        run()
        backend.queue.finish()

    return timed(once, repeats, warmup=True, budget_s=budget_s)[1] * 1e3


def _load_cache() -> dict:
    return read_cache(CACHE_FILE)


def choose_backend(
    device: Device,
    shape: tuple[int, ...],
    dtype: Any = None,
    *,
    override: str | None = None,
    use_cache: bool = True,
    pad: bool = True,
) -> FFTChoice:
    """Pick the fastest usable backend for (device, shape, dtype); measured once, cached.

    With ``pad`` (the default) each backend is timed at its own fast size >= shape, since
    callers pad to it (see :meth:`FFTChoice.transform_shape`); ``pad=False`` times the exact
    shape. ``override`` (or ``FOCALSWEEP_FFT``) forces a backend: an error if it cannot run
    here, never a silent fallback.
    """
    dtype = np.dtype(dtype) if dtype is not None else device.complex_dtype
    shape = tuple(int(s) for s in shape)
    override = override or config().fft
    if override:
        choice = FFTChoice(get_backend(device, override), "override", shape=shape, dtype=dtype.name, padded=pad)
        log.info("FFT backend: %s", choice.describe())
        return choice
    usable = [n for n, why in available_backends(device).items() if why is None]
    key = "|".join(
        [device.info.key, "x".join(map(str, shape)), dtype.name, "pad" if pad else "exact", ",".join(usable)]
    )
    if use_cache:
        entry = _load_cache().get(key)
        if entry and entry.get("backend") in usable:
            choice = FFTChoice(
                get_backend(device, entry["backend"]), "cache",
                {k: float(v) for k, v in entry.get("times_ms", {}).items()}, shape, dtype.name, pad,
            )
            log.info("FFT backend: %s", choice.describe())
            return choice
    times: dict[str, float] = {}
    skipped = {}
    if device.info.is_cpu and "host" in usable and "reikna" in usable:
        # measured on PoCL and Intel's CPU runtime: reikna 45-180x slower than the host FFT at
        # every solver shape, and timing it cost 2.9 s at a 1024^2 power-of-two padding
        skipped["reikna"] = "a CPU device, where the host FFT shares its memory"
        usable = [n for n in usable if n != "reikna"]
    for name in usable:
        tshape = shape[:-2] + fast_shape((shape[-2], shape[-1]), name) if pad else shape
        try:
            times[name] = time_backend(get_backend(device, name), tshape, dtype)
        except Exception as exc:  # a backend that fails is reported, not hidden
            log.warning("FFT backend %s failed on %s: %s", name, device.info.label, exc)
    if not times:
        raise FFTError(f"no FFT backend ran on {device.info.label!r}; see the warnings above.")
    best = min(times, key=lambda k: times[k])
    store_cache(CACHE_FILE, key, {"backend": best, "times_ms": times, "device": device.info.label})
    choice = FFTChoice(get_backend(device, best), "measured", times, shape, dtype.name, pad, skipped)
    log.info("FFT backend: %s", choice.describe())
    return choice
