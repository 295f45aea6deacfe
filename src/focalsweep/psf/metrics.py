"""PSF metrics: depth invariance, MTF, OTF conditioning; the Fig. 2-like panel."""

from __future__ import annotations

import numpy as np

from ..errors import ArgumentTypeError


def _psf_array(psfs, ndim: int, what: str) -> np.ndarray:
    """*psfs* as a float array of *ndim* dimensions of finite, non-negative PSFs each holding light."""
    try:
        p = np.asarray(psfs, dtype=np.float64)
    except (TypeError, ValueError):
        raise ArgumentTypeError(f"{what}; got {type(psfs).__name__}.") from None
    if p.ndim != ndim or 0 in p.shape:
        raise ArgumentTypeError(f"{what}; got shape {p.shape}.")
    if not np.isfinite(p).all() or (p < 0).any() or not (p.sum(axis=(-2, -1)) > 0).all():
        raise ValueError(f"{what}: the PSFs must be finite, >= 0 and hold light (a zero PSF blurs nothing).")
    return p


def depth_variation(psfs: np.ndarray) -> float:
    """Mean relative L2 deviation of the PSFs of several depths (D, h, w) from their mean.
    0 for a perfectly depth-invariant PSF (the paper's Fig. 2 claim, as a number)."""
    p = _psf_array(psfs, 3, "depth_variation takes the PSFs of several depths, (D, h, w) (e.g. table.psf[channel])")
    p = p / p.sum(axis=(-2, -1), keepdims=True)
    m = p.mean(axis=0)
    return float(np.mean(np.linalg.norm((p - m).reshape(len(p), -1), axis=1)) / np.linalg.norm(m))


def otf(psf: np.ndarray) -> np.ndarray:
    p = np.asarray(psf, dtype=np.float64)
    return np.fft.fft2(np.fft.ifftshift(p / p.sum()))


def mtf_radial(psf: np.ndarray, bins: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Radially averaged MTF; frequencies in cycles per pixel (0 .. 0.5)."""
    psf = _psf_array(psf, 2, "mtf_radial takes one 2D PSF (e.g. table.psf[channel, depth])")
    if bins is not None and (isinstance(bins, bool) or not isinstance(bins, (int, np.integer)) or not 1 <= bins <= 4096):
        raise ValueError(f"bins must be a whole number in 1-4096 (or None: one per pixel of radius), got {bins!r}.")
    h, w = psf.shape
    m = np.abs(otf(psf))
    fy, fx = np.meshgrid(np.fft.fftfreq(h), np.fft.fftfreq(w), indexing="ij")
    fr = np.hypot(fx, fy)
    bins = bins or min(h, w) // 2
    edges = np.linspace(0, 0.5, bins + 1)
    idx = np.digitize(fr.ravel(), edges) - 1
    ok = (idx >= 0) & (idx < bins)
    s = np.bincount(idx[ok], m.ravel()[ok], bins)
    n = np.bincount(idx[ok], minlength=bins)
    return 0.5 * (edges[1:] + edges[:-1]), s / np.maximum(n, 1)


def mtf50(psf: np.ndarray) -> float:
    """Frequency (cycles/pixel) where the radial MTF first drops below 0.5."""
    f, m = mtf_radial(psf)
    below = np.nonzero(m < 0.5)[0]
    if not below.size:
        return 0.5
    i = below[0]
    if i == 0:
        return 0.0
    return float(f[i - 1] + (0.5 - m[i - 1]) * (f[i] - f[i - 1]) / (m[i] - m[i - 1]))


def min_otf(psf: np.ndarray, max_freq: float = 0.5) -> float:
    """Smallest |OTF| up to max_freq cycles/pixel: how well the PSF can be inverted."""
    h, w = psf.shape
    fy, fx = np.meshgrid(np.fft.fftfreq(h), np.fft.fftfreq(w), indexing="ij")
    sel = np.hypot(fx, fy) <= max_freq
    return float(np.abs(otf(psf))[sel].min())


def plot_cross_sections(panels, path, pitch_um: float) -> None:
    """:func:`cross_sections_figure` written to *path* as PNG."""
    from ..figures import save_png

    save_png(cross_sections_figure(panels, pitch_um), path)


def cross_sections_figure(panels, pitch_um: float):
    """Centre-row cross-sections of PSFs over depth, one subplot per panel (Fig. 2).

    Parameters
    ----------
    panels : list of (str, sequence of float, ndarray)
        (title, depths in m, PSFs ``(D, h, w)``) per subplot.
    pitch_um : float
        Pixel pitch, for the x axis in um.

    Returns
    -------
    matplotlib.figure.Figure

    Examples
    --------
    The Fresnel lens against the tri-focal one over the paper's depths: the tri-focal PSF varies
    less with depth.

    >>> import tempfile
    >>> from pathlib import Path
    >>> import focalsweep as fs
    >>> depths, sensor = [1.5, 3.0, 9.0], (50.75, 51.25)
    >>> panels = []
    >>> for name in ("fresnel", "tri-focal"):
    ...     t = fs.psf_table(name, depths, sensor, channels="mono", accuracy="fast", window_px=16, cache=False)
    ...     panels.append((name, t.depth_m, t.psf[0]))
    >>> fig = fs.plots.psf_cross_sections(panels, pitch_um=6.45)
    >>> [ax.get_title().splitlines() for ax in fig.axes]
    [['fresnel', 'depth variation 0.401'], ['tri-focal', 'depth variation 0.315']]
    >>> len(fig.axes[0].lines)  # a centre row per depth
    3
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     fig.savefig(Path(tmp) / "cross-sections.png")
    ...     (Path(tmp) / "cross-sections.png").stat().st_size > 0
    True
    """
    from ..figures import subplots

    if not isinstance(panels, (list, tuple)) or not panels or not all(isinstance(x, (list, tuple)) and len(x) == 3 for x in panels):
        raise ArgumentTypeError("psf_cross_sections takes a non-empty list of (title, depths, psfs (D, h, w)) panels.")
    if isinstance(pitch_um, bool) or not isinstance(pitch_um, (int, float)) or not np.isfinite(pitch_um) or pitch_um <= 0:
        raise ValueError(f"pitch_um must be a pixel pitch > 0 um, got {pitch_um!r}.")
    panels = [(t, list(np.atleast_1d(d)), _psf_array(p, 3, "each panel's psfs are (D, h, w)")) for t, d, p in panels]
    if any(len(d) != len(p) for _, d, p in panels):
        raise ValueError("each panel needs one depth per PSF.")
    fig, axes = subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), dpi=120, squeeze=False)
    for ax, (title, depths, psfs) in zip(axes[0], panels):
        h, w = psfs.shape[-2:]
        x = (np.arange(w) - w // 2) * pitch_um
        for d, p in zip(depths, psfs):
            ax.plot(x, p[h // 2] / p.sum(), lw=1, label=f"{d:.2f} m")
        ax.set_title(f"{title}\ndepth variation {depth_variation(psfs):.3f}", fontsize=8)
        ax.set_xlabel("x [µm]")
        ax.set_xlim(x[0] * 0.4, x[-1] * 0.4)
    axes[0][0].set_ylabel("PSF (centre row, sum-normalized)")
    axes[0][-1].legend(fontsize=6)
    fig.tight_layout()
    return fig
