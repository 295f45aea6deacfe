"""PSF accuracy settings and their presets (every knob has a measured error-versus-time row in
bench/results/psf-*.md)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

from ..errors import ConfigError


@dataclass(frozen=True)
class PSFSettings:
    pupil_n: int = 1024  # 2D pupil samples per side
    subsamples: int = 4  # sub-samples per pupil sample side (2D) / per annulus (radial)
    radial_annuli: int = 2000
    wavelength_samples: int = 3  # propagated wavelengths per narrowband channel (bins of its spectrum)
    # bins per broadband (Bayer-like, 400-700 nm) channel; None: wavelength_samples. The channels share
    # them (one propagation per bin serves r, g and b); docs/accuracy.md has the error-versus-time rows
    broadband_samples: int | None = 9
    fold_spectrum: bool = True  # shared path: integrate each bin's fine spectrum through its chromatic focal shift
    # a folded diffractive lens: give each order its own wavelength's efficiency, by the order model
    # (psf/spectral.py; spectra wider than 100 nm only: Bayer-like, never narrowband); docs/accuracy.md and
    # bench/results/broadband-*.md measure what it and broadband_samples are worth
    fold_efficiency: bool = True
    sweep_factor: float = 2.0  # sweep samples = factor x (sweep in 1/d) / (lambda / a^2), >= 3
    sweep_samples: int | None = None  # explicit count overrides the factor
    # the shared grid's psi nodes no closer than psi_step x lambda / a^2 (the intensity's Nyquist
    # spacing in psi: psf/quadrature.py node_spacing); 0: the sweep samples alone set them. The fast
    # preset's 1.5 aliases a little of the band: 4.6e-4 / 2.0e-3 (novem / tri, narrowband, 96 px)
    # from a 48-sample sweep against 1.8e-4 / 9.2e-4 at 1.0, for a third fewer propagations
    psi_step: float = 0.8
    oversample: int = 0  # pixel-integration nodes per pixel side (Gauss-Legendre); 0 = the fewest that meet `tolerance`
    precision: str = "float32"
    method: str = "auto"  # auto | radial | 2d
    gemm: str = "auto"  # auto | host | opencl
    # share propagations between (depth, sensor position) pairs with equal 1/u + 1/d: True where that
    # saves over a fifth of them (or the spectrum is folded), "always", or False
    share: bool | str = True
    grid: bool = True  # 2D matrix DFT: decimate the chirped pupil to the band the window sees first, where that saves work
    transform: str = "auto"  # shared 2D path: mft (matrix DFT onto the window) | fft (zero-padded FFT) | auto (by cost)
    tolerance: float = 3e-3  # what each error model of psf/sampling.py may predict (relative), per pixel
    allow_coarse: bool = False  # True: a setting whose predicted error exceeds `tolerance` warns instead of failing

    def __post_init__(self):
        for name, (lo, hi) in BOUNDS.items():
            v = getattr(self, name)
            if v is None and name in ("broadband_samples", "sweep_samples"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi \
                    or (name not in FLOAT_SETTINGS and int(v) != v):
                kind = "a number" if name in FLOAT_SETTINGS else "a whole number"
                raise ConfigError(f"PSF setting {name}={v!r}: give {kind} in {lo:g}-{hi:g} "
                                  f"(--{name.replace('_', '-')} where the CLI has it); beyond that the table would not fit "
                                  "in memory or time, or means nothing.")

    def as_dict(self) -> dict:
        return asdict(self)

    def samples_for(self, spectrum: str) -> int:
        """The bins per channel of a ``"narrowband"`` or ``"broadband"`` spectrum."""
        if spectrum == "broadband" and self.broadband_samples:
            return int(self.broadband_samples)
        return int(self.wavelength_samples)


# what each count may be: past these a table exhausts memory or time (a 1e8-sample sweep is a 51 GB array)
BOUNDS = {"pupil_n": (8, 16384), "subsamples": (1, 64), "radial_annuli": (8, 200000), "wavelength_samples": (1, 401),
          "broadband_samples": (1, 401), "sweep_samples": (1, 512), "oversample": (0, 64), "sweep_factor": (1e-3, 64.0),
          "tolerance": (1e-9, 1.0), "psi_step": (0.0, 4.0)}
FLOAT_SETTINGS = ("sweep_factor", "tolerance", "psi_step")

PRESETS = {
    "fast": PSFSettings(pupil_n=512, subsamples=2, radial_annuli=1000, wavelength_samples=1, broadband_samples=3, sweep_factor=1.0,
                        psi_step=1.5, tolerance=3e-2),
    "default": PSFSettings(),
    "high": PSFSettings(pupil_n=2048, subsamples=6, radial_annuli=4000, wavelength_samples=5, broadband_samples=13, sweep_factor=4.0,
                        psi_step=0.4, tolerance=3e-4),
}


def preset(name: str, **overrides) -> PSFSettings:
    if name not in PRESETS:
        raise ConfigError(f"unknown accuracy preset {name!r}; use {', '.join(PRESETS)}.")
    given = {k: v for k, v in overrides.items() if v is not None}
    if "wavelength_samples" in given and "broadband_samples" not in overrides:
        given["broadband_samples"] = None  # an explicit count is every spectrum's
    try:
        return replace(PRESETS[name], **given)
    except TypeError as exc:
        raise ConfigError(f"unknown PSF setting: {exc}") from None
