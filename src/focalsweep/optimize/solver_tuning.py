"""Choosing a lens's cross-channel reference, weight and reference sharpness by data
(psf/solver_defaults.py).

Dead-leaves images (optimize/verify.py; never Table 1's or any reported image) are placed at each
depth, rendered through the lens with the light that reaches the sensor (scene.kernels: the core
table inside its halo), given Gaussian noise and the flat-field gain, and deconvolved as
`focalsweep reconstruct` does with the table `focalsweep psf` writes (halo-aware: scene.halo_solve),
by TV alone and by TV + cross-channel at every (reference, gamma, reference_sharpness) of a grid
(the sharpness: the Eq. 4 reference pass's data weight in units of mu, solve/params.py). The best
mean PSNR wins if it beats the solver's general settings (every channel a reference, gamma 0.75,
sharpness 1) by MARGIN_DB (on a plateau, the smallest sharpness and then the smallest weight within
PLATEAU_DB of the best); else
the general settings stand (a difference of a few hundredths of a dB between settings is the
images' noise, not the lens). A best weight or sharpness at the top of the grid is doubled until
the PSNR falls. The whole grid is returned for the report.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

GAMMAS = (0.25, 0.75, 1.5, 3.0, 6.0, 12.0, 24.0)
SHARPNESS = (1.0, 4.0, 16.0)
GENERAL = ("all", 0.75, 1.0)  # the solver's general settings (SolverParams)
MARGIN_DB = 0.1  # a lens's own settings must beat the general ones by this much to be recorded
PLATEAU_DB = 0.02  # on a plateau the smallest weight within this much of the best is taken
REFERENCES = ("g", "all")


def tune_cross(design, *, sensor_range_mm, depths_m=(1.5, 3.0, 9.0), images: int = 3, rows: int = 256,
               gammas: Sequence[float] = GAMMAS, references: Sequence[str] = REFERENCES,
               sharpness: Sequence[float] = SHARPNESS, accuracy: str = "default", sigma: float = 0.005, seed: int = 7,
               device=None, max_doublings: int = 4, progress: Callable[[str], None] | None = None) -> dict:
    """PSNR of every (reference, gamma, reference_sharpness) on dead-leaves captures through
    *design*, and the best.

    Returns a dict: ``grid`` {(reference, gamma, sharpness): mean PSNR dB}, ``tv_db`` (TV alone),
    ``best`` {reference, gamma, reference_sharpness, psnr_db, gain_db over TV, general: whether the
    general settings stand}, ``images``, ``rows``, ``depths_m``, ``sigma``. The grid always holds
    the general settings.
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

    scores: dict[tuple, list[float]] = {}

    def score(key) -> float:
        if key not in scores:
            r, g, sh = key
            if progress:
                progress(f"{design.name}: reference {r}, gamma {g:g}, sharpness {sh:g} on {len(caps)} captures")
            scores[key] = [float(peak_signal_noise_ratio(img, deconvolve(
                y, near, channel_axis=-1, device=device, reference=r, gamma=g or 0.75, reference_sharpness=sh),
                data_range=1)) for img, y, near in caps]
        return float(np.mean(scores[key]))

    tv = score(("none", 0.0, 1.0))
    grid = {key: score(key) for key in dict.fromkeys(
        [*[(r, float(g), float(sh)) for sh in sharpness for r in references for g in gammas], GENERAL])}
    # a best weight (or sharpness) at the top of its row is bracketed: doubled until the PSNR falls
    for _ in range(max_doublings):
        (r, g, sh), _best = max(grid.items(), key=lambda kv: kv[1])
        top_g = g == max(gg for rr, gg, ss in grid if (rr, ss) == (r, sh))
        top_s = sh == max(ss for rr, gg, ss in grid if (rr, gg) == (r, g))
        if not (top_g or top_s):
            break
        for key in ([(r, 2 * g, sh)] if top_g else []) + ([(r, g, 2 * sh)] if top_s else []):
            grid[key] = score(key)
    (r, g, sh), best = max(grid.items(), key=lambda kv: kv[1])
    # on a plateau the mildest setting: the smallest sharpness, then the smallest weight, within PLATEAU_DB
    sh = min(ss for rr, gg, ss in grid if (rr, gg) == (r, g) and grid[(rr, gg, ss)] >= best - PLATEAU_DB)
    g = min(gg for rr, gg, ss in grid if (rr, ss) == (r, sh) and grid[(rr, gg, ss)] >= best - PLATEAU_DB)
    best = grid[(r, g, sh)]
    general = best < grid[GENERAL] + MARGIN_DB
    if general:
        (r, g, sh), best = GENERAL, grid[GENERAL]
    return {"grid": grid, "tv_db": tv,
            "best": {"reference": r, "gamma": g, "reference_sharpness": sh, "psnr_db": best, "gain_db": best - tv,
                     "general": general},
            "images": len(imgs), "rows": rows, "depths_m": depths, "sigma": sigma, "accuracy": accuracy}
