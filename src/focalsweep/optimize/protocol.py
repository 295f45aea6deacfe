"""The Table 1 protocol as a function: simulated captures of images through a lens, reconstructed.

Each image is placed at each depth; its capture is rendered with the light that reaches the sensor
(scene.kernels.render_tables: the accurate core table inside a halo or wide window, every
diffraction order's light where it lands), 0.5 % Gaussian noise is added (seeded), a flat-field
gain applied, and the capture is reconstructed as `focalsweep reconstruct` does with a table that
carries its halo (scene.halo_solve: the near kernels in the model, the far light subtracted) by TV
alone and by TV + cross-channel (every channel a reference for lenses with several
design wavelengths, green for the single-wavelength ones, as bench/table1.py). The PSNR of each
reconstruction against the image is returned. bench/table1.py, bench/merit.py and
``focalsweep optimize``'s report all score lenses with it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

TABLE1_IMAGES = ("astronaut", "chelsea", "coffee", "rocket")
# scikit-image's other bundled colour images: a second set no search or calibration here uses
HELD_OUT_IMAGES = ("immunohistochemistry", "retina", "hubble_deep_field")
TABLE1_DEPTHS = (1.5, 3.0, 9.0)


def reference_for(design) -> str:
    """The cross-channel reference a user would pick: ``"all"`` for a lens with several design
    wavelengths (each channel has its own sharp zones), ``"g"`` for a single-wavelength lens."""
    waves = {f.design_wavelength_nm for f in getattr(design, "foci", ())}
    return "all" if len(waves) > 1 else "g"


def load_images(names: Sequence[str], rows: int) -> list[tuple[str, np.ndarray]]:
    from ..scene.scene import load_image

    return [(n, load_image(f"skimage:{n}", ".", rows)) for n in names]


def protocol_psnr(design, images, *, sensor_range_mm, depths_m=TABLE1_DEPTHS, accuracy: str = "default", device=None,
                  sigma: float | None = None, seed: int = 2018, core=None, solver: dict | None = None, tv: bool = True,
                  progress: Callable[[str], None] | None = None) -> dict:
    """Mean PSNR of TV and of TV + cross-channel reconstructions of *images* through *design*.

    Parameters
    ----------
    design : LensDesign
        The lens.
    images : list of (name, ndarray)
        RGB images in [0, 1] (:func:`load_images`).
    sensor_range_mm : (float, float)
        The sweep.
    depths_m : sequence of float
        Where each image is placed.
    accuracy : str
        PSF preset of the core table and the render.
    device : Device
        OpenCL device (the 2D path and the solver).
    sigma : float, optional
        Noise standard deviation (default the demo's 0.005).
    seed : int
        Noise seed (the same captures for every lens given the same images).
    core : PSFTable, optional
        The core table, if already computed (at *depths_m*, 96 px).
    solver : dict, optional
        Solver parameters overriding the defaults (the lens's tuned cross-channel settings where its
        table carries them, psf/solver_defaults.py, else the solver's general ones: as
        ``focalsweep reconstruct``).
    tv : bool
        Also reconstruct by TV alone (False: only TV + cross-channel, half the solves; ``tv_db`` is then None).
    progress : callable, optional
        Told each capture as it starts.

    Returns
    -------
    dict
        ``tv_db`` and ``cross_db`` (means), ``per_capture`` (name, depth, tv, cross), ``reference``.
    """
    from skimage.metrics import peak_signal_noise_ratio

    from ..psf.builder import TableBuilder
    from ..psf.optic import DOEOptic
    from ..psf.settings import preset
    from ..psf.spectrum import channel_spectra
    from ..scene.halo_solve import halo_data
    from ..scene.kernels import PITCH_UM, SIGMA, WINDOW_PX, render_kernels, render_tables
    from ..scene.render import flat_fielded_capture
    from ..solve import deconvolve

    sigma = SIGMA if sigma is None else sigma
    depths = list(depths_m)
    st = preset(accuracy)
    optic = DOEOptic(design)
    if core is None:
        core = TableBuilder(optic, spectra=channel_spectra("rgb", "narrowband", st.wavelength_samples),
                            sensor_range_mm=tuple(sensor_range_mm), pitch_um=PITCH_UM, window_px=WINDOW_PX, settings=st,
                            device=device).table(depths)
    wide = render_tables(optic, depths, tuple(sensor_range_mm), st, device)[0]
    from ..psf.solver_defaults import solver_settings

    solver = {**solver_settings(core.attr("solver_defaults")), **(solver or {})}
    ref = solver.pop("reference", reference_for(design))
    rng = np.random.default_rng(seed)
    rows = []
    for name, img in images:
        for k, depth in enumerate(depths):
            if progress:
                progress(f"{design.name}: {name} at {depth:g} m")
            kern = render_kernels(core, wide, k)
            cap = flat_fielded_capture(img, kern, sigma, rng)
            data, psf = halo_data(cap, kern)  # as `focalsweep reconstruct` with a table that carries its halo
            kw = dict(channel_axis=-1, device=device, **(solver or {}))
            tv_db = float(peak_signal_noise_ratio(img, deconvolve(data, psf, reference="none", **kw),
                                                  data_range=1)) if tv else None
            cross = deconvolve(data, psf, reference=ref, **kw)
            rows.append((name, depth, tv_db, float(peak_signal_noise_ratio(img, cross, data_range=1))))
    return {"tv_db": float(np.mean([r[2] for r in rows])) if tv else None, "cross_db": float(np.mean([r[3] for r in rows])),
            "per_capture": rows, "reference": ref, "core": core}
