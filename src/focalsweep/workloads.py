"""Fixed workloads shared by ``focalsweep bench``, the scripts in bench/ and the tests, so their
numbers describe the same work."""

from __future__ import annotations

import numpy as np

SOLVE_RADII = (3, 4, 5)  # disk PSF radii per channel (px): stand-ins for the channel PSFs
SOLVE_NOISE = 0.005


def disk(r: int, size: int | None = None) -> np.ndarray:
    """A normalized disk of radius ``r`` px, on a (2 r + 1)² grid or, with ``size``, centred on a
    ``size``² grid (odd, >= 2 r + 1)."""
    n = r if size is None else size // 2
    y, x = np.mgrid[-n : n + 1, -n : n + 1]
    p = (x**2 + y**2 <= r * r).astype(float)
    return p / p.sum()


def solve_workload(shape, radii=SOLVE_RADII, sigma: float = SOLVE_NOISE, seed: int = 0):
    """scikit-image's astronaut resized to ``shape`` (H, W) RGB, blurred per channel by disks of
    ``radii`` as a 'valid' linear convolution of a larger scene (so the capture is not periodic),
    plus Gaussian noise ``sigma``. Returns (capture H x W x 3, truth H x W x 3, [psf per channel])."""
    import scipy.signal as ss
    from skimage import data, transform

    H, W = shape
    m = max(radii)
    psfs = [disk(r, 2 * m + 1) for r in radii]
    scene = transform.resize(data.astronaut().astype(np.float64) / 255, (H + 2 * m, W + 2 * m, 3), anti_aliasing=True)
    cap = np.stack([ss.fftconvolve(scene[..., c], psfs[c], mode="valid") for c in range(3)], -1)
    cap = cap + sigma * np.random.default_rng(seed).standard_normal(cap.shape)
    return cap, scene[m:-m, m:-m], psfs


CHOICE_SHAPE, CHOICE_ITERATIONS = (320, 384), 20  # the default device's measurement (device_choice.py)


def time_choice_solve(cl_device) -> float:
    """Seconds of the device-choice solve on one OpenCL device (the better of two runs after the
    kernel builds): a 384 x 320 RGB TV + cross-channel solve, 20 + 20 iterations."""
    import time

    from .runtime.device import Device
    from .solve import deconvolve

    dev = Device(cl_device)
    cap, _, psfs = solve_workload(CHOICE_SHAPE)
    deconvolve(cap[:64, :64], [p for p in psfs], channel_axis=-1, device=dev, reference="all", iterations_tv=2,
               iterations_cross=2)  # kernel builds and FFT choice
    best = float("inf")
    for _ in range(2):
        t0 = time.perf_counter()
        deconvolve(cap, psfs, channel_axis=-1, device=dev, reference="all", iterations_tv=CHOICE_ITERATIONS,
                   iterations_cross=CHOICE_ITERATIONS)
        best = min(best, time.perf_counter() - t0)
    return best


def measure_default():
    """Measure the default device where several real devices are present and none is recorded
    (device_choice.py); returns the record, or None where there is nothing to measure."""
    from .runtime.device import candidates_for_default
    from .runtime.device_choice import fastest

    cands = candidates_for_default()
    if len(cands) < 2:
        return None
    return fastest(cands, measure=time_choice_solve)[1]


def tune_kernels(dev, *, small: bool = False) -> dict:
    """Sweep the tuned kernels of focalsweep.runtime.tuning on *dev* where no choice is cached, on
    representative sizes (a 600 x 512 RGB solve, one iteration per phase; one novem-focal pupil at
    1024^2 x 4^2 sub-samples, the default preset's; *small*: 240 x 248 and 512^2 x 1, the
    smallest that are swept), and return every choice with its timings."""
    from dataclasses import replace

    from .optics.designs import novem_focal
    from .psf.optic import DOEOptic
    from .psf.pupil import Pupils
    from .psf.settings import preset
    from .runtime import tuning
    from .solve import deconvolve

    cap, _, psfs = solve_workload((240, 248) if small else (600, 512))
    deconvolve(cap, psfs, channel_axis=-1, device=dev, iterations_tv=1, iterations_cross=1)
    st = replace(preset("fast"), pupil_n=512, subsamples=1) if small else preset("default")
    Pupils(DOEOptic(novem_focal()), st, dev).pupil(550.0, 51.0)
    dev.queue.finish()
    return tuning.records(dev)
