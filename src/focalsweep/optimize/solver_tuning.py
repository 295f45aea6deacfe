"""Choosing a lens's cross-channel reference and weight by data (psf/solver_defaults.py).

Dead-leaves images (optimize/verify.py; never Table 1's or any reported image) are placed at each
depth, rendered through the lens with the light that reaches the sensor (scene.kernels: the core
table inside its halo), given Gaussian noise and the flat-field gain, and deconvolved as
`focalsweep reconstruct` does with the table `focalsweep psf` writes (halo-aware: scene.halo_solve),
by TV alone and by TV + cross-channel at every (reference, gamma) of a grid. The best mean PSNR
wins if it beats the solver's general settings (every channel a reference, gamma 0.75) by
MARGIN_DB (on a plateau, the smallest weight within PLATEAU_DB of the best); else the general
settings stand (a difference of a few hundredths of a dB between settings is the images' noise,
not the lens). The whole grid is returned for the report.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

GAMMAS = (0.25, 0.75, 1.5, 3.0, 6.0, 12.0, 24.0, 48.0)
GENERAL = ("all", 0.75)  # the solver's general settings (SolverParams)
MARGIN_DB = 0.1  # a lens's own settings must beat the general ones by this much to be recorded
PLATEAU_DB = 0.02  # on a plateau the smallest weight within this much of the best is taken
REFERENCES = ("g", "all")


def tune_cross(design, *, sensor_range_mm, depths_m=(1.5, 3.0, 9.0), images: int = 3, rows: int = 256,
               gammas: Sequence[float] = GAMMAS, references: Sequence[str] = REFERENCES, accuracy: str = "default",
               sigma: float = 0.005, seed: int = 7, device=None, max_doublings: int = 4,
               progress: Callable[[str], None] | None = None) -> dict:
    """PSNR of every (reference, gamma) on dead-leaves captures through *design*, and the best.

    Returns a dict: ``grid`` {(reference, gamma): mean PSNR dB}, ``tv_db`` (TV alone), ``best``
    {reference, gamma, psnr_db, gain_db over TV, general: whether the general settings stand},
    ``images``, ``rows``, ``depths_m``, ``sigma``. The grid always holds the general settings.
    """
    from skimage.metrics import peak_signal_noise_ratio

    from ..psf.builder import TableBuilder
    from ..psf.optic import DOEOptic
    from ..psf.settings import preset
    from ..psf.spectrum import channel_spectra
    from ..scene.halo_solve import halo_data
    from ..scene.kernels import PITCH_UM, WINDOW_PX, render_kernels, render_tables
    from ..scene.render import flat_fielded_capture
    from ..solve import deconvolve
    from .verify import dead_leaves

    depths = list(depths_m)
    st = preset(accuracy)
    optic = DOEOptic(design)
    core = TableBuilder(optic, spectra=channel_spectra("rgb", "narrowband", st.wavelength_samples),
                        sensor_range_mm=tuple(sensor_range_mm), pitch_um=PITCH_UM, window_px=WINDOW_PX, settings=st,
                        device=device).table(depths)
    wide = render_tables(optic, depths, tuple(sensor_range_mm), st, device)[0]
    rng = np.random.default_rng(seed)
    imgs = [dead_leaves(rows, seed=1000 + seed + i) for i in range(images)]
    caps = []
    for img in imgs:
        for k in range(len(depths)):
            kern = render_kernels(core, wide, k)
            caps.append((img, *halo_data(flat_fielded_capture(img, kern, sigma, rng), kern)))  # (image, y, near PSFs)

    def score(r, g) -> list[float]:
        if progress:
            progress(f"{design.name}: reference {r}, gamma {g:g} on {len(caps)} captures")
        return [float(peak_signal_noise_ratio(img, deconvolve(y, near, channel_axis=-1, device=device,
                                                                reference=r, gamma=g or 0.75), data_range=1))
                for img, y, near in caps]

    keys = [("none", 0.0), *[(r, float(g)) for r in references for g in gammas]]
    scores = {key: score(*key) for key in dict.fromkeys([*keys, GENERAL])}
    grid = {key: float(np.mean(v)) for key, v in scores.items() if key != ("none", 0.0)}
    # a best weight at the top of its reference's grid is bracketed: doubled until the PSNR falls
    for _ in range(max_doublings):
        (r, g), _best = max(grid.items(), key=lambda kv: kv[1])
        if g != max(gg for rr, gg in grid if rr == r):
            break
        scores[(r, 2 * g)] = score(r, 2 * g)
        grid[(r, 2 * g)] = float(np.mean(scores[(r, 2 * g)]))
    tv = float(np.mean(scores.pop(("none", 0.0))))
    (r, g), best = max(grid.items(), key=lambda kv: kv[1])
    g = min(gg for rr, gg in grid if rr == r and grid[(rr, gg)] >= best - PLATEAU_DB)  # a plateau: its smallest weight
    best = grid[(r, g)]
    general = best < grid[GENERAL] + MARGIN_DB
    if general:
        (r, g), best = GENERAL, grid[GENERAL]
    return {"grid": grid, "tv_db": tv,
            "best": {"reference": r, "gamma": g, "psnr_db": best, "gain_db": best - tv, "general": general},
            "images": len(imgs), "rows": rows, "depths_m": depths, "sigma": sigma, "accuracy": accuracy}
