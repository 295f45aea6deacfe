"""Render kernels that hold the light: an accurate core window inside a wide one (the halo), and
every diffraction order's light where it lands on the sensor.

What the optics did and what a user deconvolves with are separate choices. A capture is rendered
with the light that reaches each pixel (render.two_scale_kernels): the core table's entries (at
the scene's accuracy) replace the centre of a wide table's, which holds the halo; both are
fractions of the light entering the aperture. The wide table of a radial optic takes the core's
settings (it is cheap); a 2D optic's takes the fast preset with a pupil of at least 1024
samples, whose zero-padded FFT path makes wide windows affordable (its 2.1 % error lands in the
halo only).

A radial optic's halo goes further, coarsely sampled (``halo_builder``): pixels of 5 x 5 sensor
pixels out to the sensor's diagonal, beyond which a point anywhere in the field of view sends no
light onto the sensor; render.CoarseHaloKernels convolves it on the image binned by 5. The
tri-focal lens's red and blue light reaches that far: its orders -1 and 3 land in discs of about
two aperture radii (8 mm), the weaker orders beyond (|c_m|^2 falls only as 1 / m^2).

The energy is the order model's (optics/orders.py, :func:`order_light_kernels`): a propagation's
sampling removes part of the off-design orders' light (the area average of steep zones; the fast
preset's 1000 annuli lose 5-10 points of the tri-focal lens's red and blue, converging to the
order model as the annuli shrink), so the light around the core is scaled to what the orders put
inside the propagated window, and beyond a 2D lens's 256 px window the orders' light lands on the
same coarse halo out to the diagonal. What a kernel lacks is then the light that misses the sensor.
"""

from __future__ import annotations

import functools

import numpy as np

from ..errors import ConfigError
from ..optics.orders import missed_light, order_light
from ..optics.sensor import DEFAULT_SENSOR, diagonal_at_pitch_mm
from ..psf.builder import TableBuilder
from ..psf.settings import PSFSettings, preset
from ..psf.spectrum import channel_spectra
from ..sensor_range import SensorRange
from .render import CoarseHaloKernels, coarse_halo_kernels, outside_window, two_scale_kernels

# The physical render every simulated capture of the package uses (the demo, bench/table1.py,
# bench/dof.py, the optimizer's protocol, the solver tuning): what a user deconvolves with
# (WINDOW_PX at the gs3 sensor's pitch) and what the optics did (render_tables).
PITCH_UM = 6.45
WINDOW_PX = 96  # the kernel a user deconvolves with
SENSOR = DEFAULT_SENSOR
SIGMA = 0.005  # the Gaussian sensor noise of these captures (of full scale), as Table 1's
# the render's halo: radial optics out to the sensor's diagonal at HALO_FACTOR x HALO_FACTOR pixels
# (halo_builder, at the fast preset: the halo's shape within 3 %); 2D optics a 256 px window (the
# widest a 1024-sample pupil holds alias-free) at the fast preset, whose FFT path it admits, and
# the order model's light beyond it on the radial optics' coarse halo (order_light_kernels)
RENDER_WINDOW_PX = {"2d": 256}
# fast=True: a coarser radial halo (13 x 13 px blocks) and a 160 px 2D window on a 640-sample pupil
FAST_RENDER = {"halo_factor": 13, "window_px_2d": 160, "pupil_n_2d": 640}


def radial_path(optic, settings: PSFSettings) -> bool:
    """Whether the engine takes the radial path for this optic and these settings."""
    return optic.rotationally_symmetric and settings.method != "2d"


def wide_settings(optic, settings: PSFSettings, *, pupil_n: int | None = None) -> PSFSettings:
    """The settings of a wide (halo) table for this optic, given the core's (``pupil_n``: the 2D
    pupil's samples, default at least 1024; the alias-free window scales with it, 256 px at 1024)."""
    if radial_path(optic, settings):
        return settings
    return preset("fast", pupil_n=pupil_n or max(1024, settings.pupil_n), precision=settings.precision)


def wide_builder(optic, *, channels: str, spectrum: str, sensor_range_mm, pitch_um: float, window_px: int,
                 settings: PSFSettings, device=None, pupil_n: int | None = None) -> TableBuilder:
    """A TableBuilder for the wide window of ``optic`` (``wide_settings``)."""
    st = wide_settings(optic, settings, pupil_n=pupil_n)
    return TableBuilder(optic, spectra=channel_spectra(channels, spectrum, st.samples_for(spectrum)), sensor_range_mm=sensor_range_mm,
                        pitch_um=pitch_um, window_px=window_px, settings=st, device=device)


HALO_FACTOR = 5  # a coarse halo pixel is 5 x 5 sensor pixels


def halo_builder(optic, *, channels: str, spectrum: str, sensor_range_mm, pitch_um: float, radius_mm: float,
                 settings: PSFSettings, device=None, factor: int = HALO_FACTOR) -> TableBuilder:
    """A TableBuilder of the coarse halo of a radial optic: pixels ``factor`` (odd) times the
    sensor pitch, a square window of half-width ``radius_mm``: the sensor's diagonal, so that it
    holds all the light a point anywhere in the field of view sends onto the sensor (what lands
    farther reaches the sensor from no such point; the table's energy_outside minus energy_lost).
    Only the radial path reaches such windows cheaply (a 2D pupil would alias there)."""
    if not radial_path(optic, settings):
        raise ConfigError(f"{optic.name} takes the 2D path, whose pupil aliases beyond a few hundred pixels: "
                          "render its halo with a wide window at the sensor pitch (halo_window_px) instead.")
    if not (radius_mm > 0):
        raise ConfigError(f"the halo radius must be > 0 mm (the sensor's diagonal), got {radius_mm!r}.")
    n = int(np.ceil(radius_mm / (factor * pitch_um * 1e-3)))
    return TableBuilder(optic, spectra=channel_spectra(channels, spectrum, settings.samples_for(spectrum)), sensor_range_mm=sensor_range_mm,
                        pitch_um=factor * pitch_um, window_px=2 * n + 1, settings=settings, device=device)


def render_kernels(core, wide, k: int):
    """The absolute render kernels of depth index k from a core and a wide table of one optic: a
    wide table at the core's pitch gives one array (render.two_scale_kernels), a coarser one (a
    whole odd multiple: halo_builder) gives render.CoarseHaloKernels. A lens whose tables record
    their design gets the light of every diffraction order where it lands (:func:`order_light_kernels`)."""
    kern = halo_kernels(core.psf[:, k], core.energy()[:, k], core.attr("pitch_um"),
                        wide.psf[:, k], wide.energy()[:, k], wide.attr("pitch_um"))
    design = table_design(wide)
    if design is None:
        return kern
    return order_light_kernels(kern, design, [(s["wavelengths_nm"], s["weights"]) for s in wide.attrs["spectra"]],
                               float(wide.depth_m[k]), wide.attr("sensor_range_mm"), pitch_um=core.attr("pitch_um"),
                               core_px=core.psf.shape[-1])


def table_design(table):
    """The lens design a table records (``design_toml``), or None (an ideal lens, a measured table)."""
    text = table.attr("design_toml")
    return None if not text else _design_of(text)


@functools.lru_cache(maxsize=16)
def _design_of(text: str):
    import tomllib

    from ..optics.designs import design_from_dict

    return design_from_dict(tomllib.loads(text), source="design_toml")


def halo_radius_mm(pitch_um: float, sensor: str = SENSOR) -> float:
    """The halo's half-width: the diagonal of ``sensor``'s pixel array at ``pitch_um`` (beyond it a
    point anywhere in the field of view sends no light onto the sensor)."""
    return diagonal_at_pitch_mm(pitch_um, sensor)


@functools.lru_cache(maxsize=256)
def _order_grid(design, spectrum, depth_m: float, sensor_range_mm: tuple, pitch_mm: float, n: int):
    """(the order model's light on an n x n grid of ``pitch_mm`` pixels, all its light)."""
    wl, w = spectrum
    pl = order_light(design, wl, w, depth_m, sensor_range_mm, radius_mm=pitch_mm * (n // 2 + 1) * 1.5,
                     bin_mm=pitch_mm / 2)
    return pl.on_grid(n, pitch_mm, sub=2), pl.total


def order_light_kernels(kern, design, spectra, depth_m: float, sensor_range_mm, *, pitch_um: float, core_px: int,
                        factor: int = HALO_FACTOR, sensor: str = SENSOR):
    """Render kernels with every diffraction order's light where it lands (optics/orders.py).

    ``kern``: the propagated kernels (the core inside a wide window at the sensor pitch, (C, W, W),
    or inside a coarse halo, CoarseHaloKernels), ``spectra`` one (wavelengths, weights) per channel.
    The propagation's sampling removes part of the light of the off-design orders (the area
    average of steep zones; 5-10 points of the tri-focal lens's red and blue at the fast preset,
    converging to the order model as the annuli shrink): its light around the ``core_px`` core is
    scaled to what the order model puts inside the window, and beyond the window (a 2D lens's
    256 px) the order model's light lands on a coarse halo (``factor`` x the pitch, out to the
    diagonal of ``sensor``: halo_radius_mm). What is left is the light that misses the sensor."""
    sr = SensorRange.of(sensor_range_mm)
    spectra = [(tuple(map(float, wl)), tuple(map(float, w))) for wl, w in spectra]
    if isinstance(kern, CoarseHaloKernels):
        f, H = kern.factor, kern.halo.shape[-1]
        halo = kern.halo.copy()
        for c, sp in enumerate(spectra):
            grid, _ = _order_grid(design, sp, depth_m, sr, f * pitch_um * 1e-3, H)
            halo[c] *= _scale(grid.sum(), kern.core[c].sum(), halo[c].sum())
        return CoarseHaloKernels(kern.core, halo, f)
    k = np.asarray(kern, dtype=np.float64).copy()
    W, M = k.shape[-1], int(core_px)
    n = halo_grid_px(pitch_um, factor, sensor)
    o = W // 2 - M // 2
    halos = []
    for c, sp in enumerate(spectra):
        grid, _ = _order_grid(design, sp, depth_m, sr, factor * pitch_um * 1e-3, n)
        beyond = outside_window(grid[None], factor, W)[0]
        core = k[c, o:o + M, o:o + M].copy()
        a = _scale(grid.sum() - beyond.sum(), core.sum(), k[c].sum() - core.sum())
        k[c] *= a
        k[c, o:o + M, o:o + M] = core
        halos.append(beyond)
    return CoarseHaloKernels(k, np.stack(halos), factor)


def halo_grid_px(pitch_um: float, factor: int = HALO_FACTOR, sensor: str = SENSOR) -> int:
    """The side of the coarse halo grid (odd) out to ``sensor``'s diagonal."""
    return 2 * int(np.ceil(halo_radius_mm(pitch_um, sensor) / (factor * pitch_um * 1e-3))) + 1


def sensor_share(design, spectrum, depth_m: float, sensor_range_mm, *, pitch_um: float, sensor: str = SENSOR,
                 factor: int = HALO_FACTOR) -> float:
    """The share of the light entering the aperture that the order model lands within the
    halo grid (out to ``sensor``'s diagonal): 1 minus the light that misses the sensor
    (optics.orders.missed_light, the figure a table's energy_lost records)."""
    half = (halo_grid_px(pitch_um, factor, sensor) // 2 + 0.5) * factor * pitch_um * 1e-3
    return 1.0 - missed_light(design, spectrum[0], spectrum[1], depth_m, sensor_range_mm, half_mm=half)


def _scale(window: float, core: float, around: float) -> float:
    """The factor that gives the light around the core the order model's share of the window."""
    return max(window - core, 0.0) / around if around > 0 else 1.0


def table_kernels(table, depth_m: float | None = None):
    """The render kernels of a table that carries its halo (``table.halo``; None without), at the
    nearest tabulated depth or, without a depth, averaged over the depths (as ``entry``), channels
    in r, g, b order (as ``load_psf``)."""
    from ..psf.table import CHANNEL_LETTERS
    from .render import mean_kernels, select_channels

    if table.halo is None:
        return None
    ks = range(table.psf.shape[1]) if depth_m is None else [table.nearest(depth_m)]
    k = mean_kernels([render_kernels(table, table.halo, i) for i in ks])
    ch = table.channels
    if len(ch) == 3 and sorted(ch) == sorted(CHANNEL_LETTERS) and ch != CHANNEL_LETTERS:
        k = select_channels(k, [ch.index(c) for c in CHANNEL_LETTERS])
    return k


def halo_kernels(core, core_outside, core_pitch_um, wide, wide_outside, wide_pitch_um):
    """Absolute render kernels from (C, M, M) core PSFs and (C, W, W) wide ones of one optic, each
    normalized with its energy outside: the same pitch gives one array (two_scale_kernels), a wide
    pitch a whole odd multiple of the core's gives CoarseHaloKernels."""
    ratio = 1.0 if core_pitch_um is None or wide_pitch_um is None else wide_pitch_um / core_pitch_um
    if abs(ratio - 1.0) < 1e-9:
        return two_scale_kernels(core, core_outside, wide, wide_outside)
    f = int(round(ratio))
    if abs(ratio - f) > 1e-6 or f % 2 == 0:
        raise ConfigError(f"a halo table at {wide_pitch_um} um does not tile the core's {core_pitch_um} um pixels "
                          "(an odd whole multiple is needed).")
    return coarse_halo_kernels(core, core_outside, wide, wide_outside, f)

def render_builder(optic, *, sensor_range_mm, settings: PSFSettings, device=None, channels: str = "rgb",
                   spectrum: str = "narrowband", pitch_um: float = PITCH_UM, sensor: str = SENSOR,
                   core_window_px: int = WINDOW_PX, fast: bool = False) -> TableBuilder | None:
    """The builder of the light around a core window that a capture is rendered with: for a radial
    optic the coarse halo out to the diagonal of ``sensor``'s pixel array at ``pitch_um``, for a 2D optic
    a RENDER_WINDOW_PX window at the sensor pitch (None when the core is already that wide).
    ``fast``: FAST_RENDER's coarser halo and window. Every simulated capture of the package goes
    through it (:func:`render_tables`, scene.simulate)."""
    if radial_path(optic, settings):
        return halo_builder(optic, channels=channels, spectrum=spectrum, sensor_range_mm=sensor_range_mm, pitch_um=pitch_um,
                            radius_mm=halo_radius_mm(pitch_um, sensor), settings=preset("fast", precision=settings.precision),
                            device=device, factor=FAST_RENDER["halo_factor"] if fast else HALO_FACTOR)
    window = FAST_RENDER["window_px_2d"] if fast else RENDER_WINDOW_PX["2d"]
    if window <= core_window_px:
        return None
    return wide_builder(optic, channels=channels, spectrum=spectrum, sensor_range_mm=sensor_range_mm, pitch_um=pitch_um,
                        window_px=window, settings=settings, device=device, pupil_n=FAST_RENDER["pupil_n_2d"] if fast else None)


def render_tables(optic, depths, sensor_range_mm, settings: PSFSettings, device, *, fast: bool = False):
    """The table the captures' halo is rendered with (the accurate core table replaces its centre,
    :func:`render_kernels`) and its builder, for RGB narrowband captures at PITCH_UM around a
    WINDOW_PX core (:func:`render_builder`)."""
    b = render_builder(optic, sensor_range_mm=sensor_range_mm, settings=settings, device=device, fast=fast)
    assert b is not None  # WINDOW_PX is narrower than every render window
    return b.table(depths), b


def render_description() -> str:
    """How :func:`render_tables` renders, in words (the captures' sidecars and the benches' reports)."""
    from ..optics.sensor import SENSORS

    return (f"the light reaching the sensor: the {WINDOW_PX} px core, radial lenses inside a halo of "
            f"{HALO_FACTOR} x {HALO_FACTOR} px out to the {SENSOR} sensor's diagonal ({SENSORS[SENSOR].diagonal_mm:.1f} mm), "
            f"2D lenses inside a {RENDER_WINDOW_PX['2d']} px window and that halo beyond it; every diffraction order's "
            "light where it lands (optics/orders.py); flat-field gain")
