"""The pipeline's steps as functions a notebook calls (``import focalsweep as fs``); the command
line is a thin layer over them. Array conventions: images channel-last (``H x W x C``, float in
[0, 1]) with ``channel_axis`` as in scikit-image; PSF tables channel-first
(``psf[channel, depth, y, x]``, each entry's pixels the share of the light entering the aperture).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .errors import ConfigError


def _optic(design):
    from .optics.doe import LensDesign
    from .psf.optic import DOEOptic, IdealLens, resolve_optic

    if isinstance(design, LensDesign):
        return DOEOptic(design)
    if isinstance(design, (DOEOptic, IdealLens)):
        return design
    if isinstance(design, str):
        return resolve_optic(design)
    raise ConfigError(f"design must be a LensDesign, a built-in name (tri-focal, novem-focal, fresnel, ideal) or a "
                      f"design TOML path, got {type(design).__name__}.")


def _depths(depths_m) -> list[float]:
    from .psf.ranges import parse_depths

    if isinstance(depths_m, str):
        return parse_depths(depths_m)
    vals = [float(d) for d in np.atleast_1d(np.asarray(depths_m, dtype=np.float64))]
    return vals


def _sensor_range(sensor_range_mm) -> tuple[float, float]:
    from .psf.ranges import parse_sweep

    if isinstance(sensor_range_mm, str):
        return parse_sweep(sensor_range_mm)
    r = np.atleast_1d(np.asarray(sensor_range_mm, dtype=np.float64))
    if r.size not in (1, 2):
        raise ConfigError(f"sensor_range_mm is one distance or (START, END) in mm, got {sensor_range_mm!r}.")
    return float(r[0]), float(r[-1])


def table_builder(design, sensor_range_mm, *, sensor: str = "gs3", channels: str = "rgb", spectrum: str = "narrowband",
                  accuracy: str = "default", window_px: int = 64, device=None, cache: bool = True, **settings):
    """The builder of a swept-PSF table (the device, the engine and the entry cache, ready).

    Parameters
    ----------
    design : LensDesign, str or optic
        A design, a built-in name (``"tri-focal"``, ``"novem-focal"``, ``"fresnel"``, ``"ideal"``: a
        50 mm f/6.25 thin lens) or a design TOML path.
    sensor_range_mm : (float, float), float or str
        Sensor distances behind the lens during the sweep, START, END in mm (one distance: a static
        sensor); a :class:`~focalsweep.optics.thinlens.SweepPlan`'s ``sensor_range_mm``.
    sensor : str
        ``"gs3"`` (6.45 um pixels, the paper's camera) or ``"synthetic"`` (5 um).
    channels : str
        ``"rgb"`` or ``"mono"`` (green).
    spectrum : str
        ``"narrowband"`` (10 nm FWHM per channel) or ``"broadband"`` (Bayer-like).
    accuracy : str
        PSF preset: ``"fast"``, ``"default"`` or ``"high"`` (bench/results/psf-*.md: error vs time).
    window_px : int
        PSF window side in sensor pixels.
    device : Device, str or None
        An OpenCL device or a pattern for :func:`select_device`; used only where the design needs
        the 2D path (not rotationally symmetric, or ``method="2d"``). None: the default device.
    cache : bool
        Read and store finished entries in the content-addressed cache (an interrupted table resumes).
    **settings
        :class:`~focalsweep.psf.settings.PSFSettings` fields overriding the preset (``pupil_n``,
        ``wavelength_samples``, ``sweep_samples``, ``oversample``, ``method``, ``transform``,
        ``share``, ``fold_spectrum``, ``precision``...).

    Returns
    -------
    TableBuilder
        ``.table(depths_m, progress=...)`` computes the table; ``.engine.method`` says which path
        runs, ``.device`` on which device (None: the radial path, on the host).
    """
    from .device import Device, select_device
    from .optics.sensor import SENSORS
    from .psf.builder import TableBuilder
    from .psf.settings import preset
    from .psf.spectrum import channel_spectra

    sensor, channels, spectrum, accuracy = str(sensor), str(channels), str(spectrum), str(accuracy)  # enums as plain str
    if sensor not in SENSORS:
        raise ConfigError(f"unknown sensor {sensor!r}; use {', '.join(SENSORS)}.")
    chans = {"rgb": "rgb", "mono": "g"}.get(channels)
    if chans is None:
        raise ConfigError(f"channels must be rgb or mono, got {channels!r}.")
    optic = _optic(design)
    st = preset(accuracy, **settings)
    spectra = channel_spectra(chans, spectrum, st.wavelength_samples)
    needs_device = not optic.rotationally_symmetric or st.method == "2d"
    dev = None
    if needs_device:
        dev = device if isinstance(device, Device) else select_device(device, precision=st.precision)
    b = TableBuilder(optic, spectra=spectra, sensor_range_mm=_sensor_range(sensor_range_mm),
                     pitch_um=SENSORS[sensor].pixel_pitch_um, window_px=window_px, settings=st, device=dev, cache=cache)
    b.sensor, b.device = sensor, dev  # the sensor's name and the device the 2D path uses (None: the host radial path)
    return b


def psf_table(design, depths_m, sensor_range_mm, *, window_px: int | str = 64, max_window_px: int = 512,
              energy_target: float = 0.995, progress: Callable | None = None, batch: Callable | None = None,
              info: dict | None = None, **kw):
    """A table of swept, pixel-integrated PSFs (Eq. 3) per channel and depth.

    Parameters
    ----------
    design, sensor_range_mm, **kw
        As :func:`table_builder` (``sensor``, ``channels``, ``spectrum``, ``accuracy``, ``device``,
        ``cache`` and PSF settings).
    depths_m : sequence of float or str
        Object distances in m (``inf`` allowed), or ``"NEAR:FAR:COUNT"`` (even in 1/u).
    window_px : int or "auto"
        Window side in pixels; ``"auto"``: the smallest that holds ``energy_target`` of the light
        reaching any window, computed at ``max_window_px`` and cropped.
    progress : callable, optional
        ``progress(done, total, info)`` as entries finish.
    batch : callable, optional
        Computes the shared batch elsewhere (:func:`focalsweep.cluster.psf_batch_on`).
    info : dict, optional
        Filled with ``builder`` (the TableBuilder), ``window`` (with ``"auto"``: pixels and the share held).

    Returns
    -------
    PSFTable
        ``psf[channel, depth, y, x]`` (float64; centre pixel at index ``w // 2``), ``depth_m``,
        ``channels``, and the provenance in ``attrs`` (what :func:`write_table` stores).
    """
    auto = isinstance(window_px, str) and window_px.strip().lower() == "auto"
    if isinstance(window_px, str) and not auto:
        raise ConfigError(f"window_px must be a whole number of pixels or 'auto', got {window_px!r}.")
    b = table_builder(design, sensor_range_mm, window_px=max_window_px if auto else int(window_px), **kw)
    if info is not None:
        info["builder"] = b
    return build_table(b, depths_m, energy_target=energy_target if auto else None, progress=progress, batch=batch,
                       info=info)


def build_table(builder, depths_m, *, energy_target: float | None = None, progress: Callable | None = None,
                batch: Callable | None = None, info: dict | None = None):
    """The table of a :func:`table_builder` over *depths_m*, cropped to the smallest window that
    holds *energy_target* of the light reaching any window where one is given.

    Parameters
    ----------
    builder : TableBuilder
    depths_m : sequence of float or str
    energy_target : float, optional
        With it, the table (computed at the builder's window) is cropped (psf/window.py).
    progress, batch, info
        As :func:`psf_table`; ``info["window"]`` says the crop (px, held, target, computed_at_px).

    Returns
    -------
    PSFTable
    """
    table = builder.table(_depths(depths_m), progress=progress, batch=batch)
    if energy_target is not None:
        from .psf.window import crop, window_holding

        w, frac = window_holding(table, energy_target)
        table = crop(table, w)
        if info is not None:
            info["window"] = {"px": w, "held": frac, "target": energy_target, "computed_at_px": builder.window_px}
    table.attrs["sensor"] = builder.sensor
    return table


def simulate(scene, *, table=None, device=None, info: dict | None = None):
    """A simulated capture of a scene (Eq. 2), running only the stages the scene calls for.

    Parameters
    ----------
    scene : Scene, dict or path
        A :class:`~focalsweep.scene.scene.Scene`, the dict a scene TOML holds, or a scene TOML path.
    table : PSFTable, optional
        A table whose entries are reused where the scene's channels and depths match.
    device : Device or str, optional
        For the 2D PSF path and the stages that run on OpenCL.
    info : dict, optional
        Filled with ``plan`` (the stages run), ``propagated`` (PSF entries computed) and
        ``random_draws``.

    Returns
    -------
    image : ndarray
        ``H x W x C`` float64 in [0, saturation] (``H x W`` for a mono scene; a ``H x W`` mosaic when
        the scene's sensor has a CFA; uint16 counts when it asks for quantization).
    meta : dict
        What a capture's JSON sidecar holds (lens, sensor, sweep, noise, warnings).
    """
    from pathlib import Path

    from .device import Device, select_device
    from .scene.scene import Scene, load_scene, scene_from_dict
    from .scene.simulate import Simulator

    if isinstance(scene, dict):
        scene = scene_from_dict(scene)
    elif isinstance(scene, (str, Path)):
        scene = load_scene(scene)
    elif not isinstance(scene, Scene):
        raise ConfigError(f"scene must be a Scene, a dict or a scene TOML path, got {type(scene).__name__}.")
    sim = Simulator(scene, table=table)
    if device is not None:
        sim.device = device if isinstance(device, Device) else select_device(device)
    img, meta = sim.run()
    if info is not None:
        info.update(plan=sim.plan, propagated=sim.propagated, random_draws=sim.random_draws, simulator=sim)
    return img, meta

