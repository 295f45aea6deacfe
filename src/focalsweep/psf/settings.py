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
    wavelength_samples: int = 3  # propagated wavelengths per channel (bins of its spectrum)
    fold_spectrum: bool = True  # shared path: integrate each bin's fine spectrum through its chromatic focal shift
    # a folded diffractive lens: give each order its own wavelength's efficiency, by the order model
    # (psf/spectral.py): the tri-focal lens's Bayer-like blue 15 % -> 1.8 % off a dense reference at 3
    # bins (2x the radial table's time), 2.1 % -> 0.9 % at the high preset's 5 (1.4x); docs/accuracy.md
    fold_efficiency: bool = False
    sweep_factor: float = 2.0  # sweep samples = factor x (sweep in 1/d) / (lambda / a^2), >= 3
    sweep_samples: int | None = None  # explicit count overrides the factor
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

    def as_dict(self) -> dict:
        return asdict(self)


PRESETS = {
    "fast": PSFSettings(pupil_n=512, subsamples=2, radial_annuli=1000, wavelength_samples=1, sweep_factor=1.0, tolerance=3e-2),
    "default": PSFSettings(),
    "high": PSFSettings(pupil_n=2048, subsamples=6, radial_annuli=4000, wavelength_samples=5, sweep_factor=4.0, tolerance=3e-4,
                        fold_efficiency=True),
}


def preset(name: str, **overrides) -> PSFSettings:
    if name not in PRESETS:
        raise ConfigError(f"unknown accuracy preset {name!r}; use {', '.join(PRESETS)}.")
    try:
        return replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})
    except TypeError as exc:
        raise ConfigError(f"unknown PSF setting: {exc}") from None
