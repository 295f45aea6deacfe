"""The search's last step: the best candidates by merit are re-ranked by simulated captures.

The merit (merit.py) steers the search because it costs one table per candidate, but it compresses
and sometimes misorders lenses of one family (bench/results/merit.md). So the ``k`` best distinct
designs it found, and the start design, are scored by the Table 1 protocol (protocol.py: the
captures rendered with the light reaching the sensor, noise, TV + cross-channel) on synthetic
images, and the best of those is the search's result. The images are dead-leaves scenes (occluding
disks of power-law sizes, the classic model of natural-image statistics: Lee, Mumford and Huang
2001), made here from a seed, so the photographs the report evaluates on (Table 1's and the held-out
ones) are never seen by the search.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def dead_leaves(rows: int, cols: int | None = None, *, seed: int = 0, r_min: float = 1.5,
                r_max: float | None = None, correlation: float = 0.9) -> np.ndarray:
    """An RGB dead-leaves image in [0, 1]: disks dropped front to back until the plane is covered.

    Parameters
    ----------
    rows, cols : int
        Size (cols defaults to rows).
    seed : int
        Random seed (the same seed gives the same image).
    r_min, r_max : float
        Disk radii in pixels, drawn with density proportional to r^-3 (scale invariance); r_max
        defaults to rows / 4.
    correlation : float
        Correlation of the colour channels of a disk (photographs: about 0.9).

    Returns
    -------
    ndarray
        ``rows x cols x 3``, float64.
    """
    cols = rows if cols is None else cols
    r_max = rows / 4 if r_max is None else r_max
    rng = np.random.default_rng(seed)
    img = np.full((rows, cols, 3), np.nan)
    yy, xx = np.mgrid[0:rows, 0:cols]
    free = np.ones((rows, cols), dtype=bool)
    a, b = r_min ** -2, r_max ** -2
    for _ in range(200000):
        if not free.any():
            break
        r = (a - rng.random() * (a - b)) ** -0.5  # inverse CDF of p(r) ~ r^-3 on [r_min, r_max]
        cy, cx = rng.uniform(-r, rows + r), rng.uniform(-r, cols + r)
        y0, y1 = max(int(cy - r), 0), min(int(cy + r) + 2, rows)
        x0, x1 = max(int(cx - r), 0), min(int(cx + r) + 2, cols)
        if y0 >= y1 or x0 >= x1:
            continue
        inside = (yy[y0:y1, x0:x1] - cy) ** 2 + (xx[y0:y1, x0:x1] - cx) ** 2 <= r * r
        new = inside & free[y0:y1, x0:x1]
        if not new.any():
            continue
        grey = rng.uniform(0.05, 0.95)
        colour = np.clip(grey + np.sqrt(1 - correlation) * 0.3 * rng.standard_normal(3), 0, 1)
        img[y0:y1, x0:x1][new] = colour
        free[y0:y1, x0:x1] &= ~new
    img[np.isnan(img)] = 0.5
    return img


def training_images(n: int, rows: int) -> list[tuple[str, np.ndarray]]:
    """*n* dead-leaves images (seeds 0..n-1), ``rows`` square."""
    return [(f"dead-leaves-{k}", dead_leaves(rows, seed=k)) for k in range(n)]


def verify(designs: list, *, sensor_range_mm, depths_m, device, rows: int = 96, n_images: int = 2,
           accuracy: str = "fast", progress: Callable[[str], None] | None = None) -> list[float]:
    """The simulated TV + cross-channel PSNR of each design on the training images (same captures' noise
    for every design), in order.

    Parameters
    ----------
    designs : list of LensDesign
        The candidates.
    sensor_range_mm, depths_m
        The sweep and the depths (the search's).
    device : Device
        OpenCL device.
    rows, n_images : int
        Size and number of the dead-leaves images.
    accuracy : str
        PSF preset of the protocol's tables.
    progress : callable, optional
        Told each capture.

    Returns
    -------
    list of float
        Mean PSNR per design, dB.
    """
    from .protocol import protocol_psnr

    imgs = training_images(n_images, rows)
    return [protocol_psnr(d, imgs, sensor_range_mm=sensor_range_mm, depths_m=depths_m, accuracy=accuracy, device=device,
                          tv=False, progress=progress)["cross_db"] for d in designs]
