"""Where every diffraction order's light lands: a closed-form, order-by-order model of a
multi-focal diffractive lens. It renders the veil of the far orders (light no propagated window
holds) and checks the propagated PSFs independently of the wave optics.

Each region r of a :class:`~focalsweep.optics.doe.LensDesign` is a Fresnel lens of focal length
f_r at design wavelength lambda_r, its phase wrapped every p waves (``phase_order``) and quantized
to L ``levels``. At a wavelength lambda its transmittance is a periodic function of u = -psi / p
(psi the lens phase in waves at lambda_r): G(u) = exp(i 2 pi alpha floor(L frac(u)) / L), with the
phase depth alpha = p (n(lambda) - 1) lambda_r / ((n(lambda_r) - 1) lambda). Its Fourier series
G = sum_m c_m exp(i 2 pi m u) has

    |c_m|^2 = sinc^2(m / L) |(1 / L) sum_k exp(i 2 pi (alpha - m) k / L)|^2,   sum_m |c_m|^2 = 1,

and order m is a thin lens of power m lambda / (p lambda_r f_r) (m = p at lambda_r is the design
focus; m = 0 the undiffracted light). A point at distance z in front of the lens and the sensor
at s behind it: the order's ray from pupil point rho lands at k rho,

    k = 1 - s (m lambda / (p lambda_r f_r) - 1 / z)

(paraxial geometry, no diffraction: right for the far orders, whose light spreads over discs
of millimetres): the region's aperture scaled by |k|, turned by pi where k < 0, its light
spread evenly. A sweep averages k over the sensor positions.

The model is computed on polar grids (the pupil's regions sampled once; each order a radial
rescaling, so all orders of a region are one matrix product) and read out on a square pixel
grid: :func:`order_light`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..sensor_range import SensorRange

N_THETA = 360  # angular bins (even: a turn by pi is a shift by half of them)
N_PUPIL = 256  # equal-area radial bins of the pupil
MIN_EFFICIENCY = 1e-7  # orders weaker than this (per region and wavelength) are left out


def phase_depth(design, focus, wavelength_nm):
    """alpha: the wrapped profile's phase depth at ``wavelength_nm``, in waves (p at the design
    wavelength of ``focus``); one per wavelength where ``wavelength_nm`` is an array."""
    lr = focus.design_wavelength_nm
    return design.phase_order * (design.index(wavelength_nm) - 1.0) * lr / ((design.index(lr) - 1.0) * wavelength_nm)


def order_efficiencies(alpha, levels: int, orders) -> np.ndarray:
    """|c_m|^2 of an L-level staircase of phase depth ``alpha`` waves, for each order m: one value
    per order, or (one row per phase depth) where ``alpha`` is an array."""
    a = np.asarray(alpha, dtype=np.float64)
    m = np.asarray(orders, dtype=np.float64)
    k = np.arange(levels)
    s = np.exp(2j * np.pi * (a[..., None, None] - m[:, None]) * k / levels).mean(axis=-1)
    return np.sinc(m / levels) ** 2 * np.abs(s) ** 2


_EFFICIENCIES: dict = {}  # (phase depths, levels, orders) -> order_efficiencies: a table's depths and channels repeat them


def _efficiencies(alpha, levels: int, orders) -> np.ndarray:
    """order_efficiencies, kept for the last few (phase depths, levels, orders) asked for (read only)."""
    a, m = np.ascontiguousarray(alpha, dtype=np.float64), np.ascontiguousarray(orders)
    key = (a.tobytes(), int(levels), m.tobytes(), m.dtype.str)
    if key not in _EFFICIENCIES:
        while len(_EFFICIENCIES) >= 64:
            _EFFICIENCIES.pop(next(iter(_EFFICIENCIES)))
        e = order_efficiencies(a, levels, m)
        e.setflags(write=False)
        _EFFICIENCIES[key] = e
    return _EFFICIENCIES[key]


def kept_orders(design, max_order: int | None = None) -> np.ndarray:
    """The orders the model follows: |m| <= 4 L + p by default (the rest, under 1 % of the light,
    land tens of centimetres off the axis: they miss every sensor)."""
    M = max_order if max_order is not None else 4 * design.levels + int(math.ceil(design.phase_order))
    return np.arange(-M, M + 1)


@dataclass(frozen=True)
class PolarLight:
    """Light of an on-axis point at the sensor, as fractions of the light entering the aperture:
    ``energy`` (Nr, N_THETA) per polar cell (radial ``edges_mm``, angular bins of 2 pi / N_THETA
    from the x axis) and ``total``, all the light of the orders followed (also beyond the last edge)."""

    edges_mm: np.ndarray
    energy: np.ndarray
    total: float

    def within(self, radius_mm: float) -> float:
        """The light inside a disc of ``radius_mm`` (linear in area inside the bin it cuts)."""
        e = self.edges_mm
        ring = self.energy.sum(axis=1)
        cum = np.concatenate([[0.0], np.cumsum(ring)])
        if radius_mm >= e[-1]:
            return float(cum[-1])
        i = int(np.searchsorted(e, radius_mm, side="right")) - 1
        t = (radius_mm**2 - e[i] ** 2) / (e[i + 1] ** 2 - e[i] ** 2)
        return float(cum[i] + t * ring[i])

    def within_square(self, half_mm: float, *, sub: int = 4) -> float:
        """The light inside the square |x|, |y| <= ``half_mm`` (each polar cell's light shared by
        the part of ``sub`` x ``sub`` points of it inside; cells wholly inside or outside exactly)."""
        e = self.edges_mm
        inside = e[1:] <= half_mm
        cut = (e[1:] > half_mm) & (e[:-1] < half_mm * math.sqrt(2))
        total = float(self.energy[inside].sum())
        if cut.any():
            lo, hi = e[:-1][cut], e[1:][cut]
            t = (np.arange(sub) + 0.5) / sub
            r = np.sqrt(lo[:, None] ** 2 + t[None, :] * (hi[:, None] ** 2 - lo[:, None] ** 2))  # equal-area points
            th = (np.arange(N_THETA)[:, None] + t[None, :]).ravel() * (2 * np.pi / N_THETA)
            x, y = r[:, :, None] * np.cos(th)[None, None, :], r[:, :, None] * np.sin(th)[None, None, :]
            ok = ((np.abs(x) <= half_mm) & (np.abs(y) <= half_mm)).reshape(len(lo), sub, N_THETA, sub)
            total += float((self.energy[cut] * ok.mean(axis=(1, 3))).sum())
        return total

    def on_grid(self, n: int, pitch_mm: float, *, sub: int = 3) -> np.ndarray:
        """(n, n) the light per square pixel of ``pitch_mm`` (n odd, the point at pixel n // 2).
        Where the polar cells are smaller than a pixel (near the centre) each cell's light goes
        to the pixel holding the cell's centre; beyond, each pixel's intensity is averaged over
        sub x sub points."""
        if n % 2 == 0:
            raise ConfigError(f"the grid must have an odd size (the point at its centre pixel), got {n}.")
        e = self.edges_mm
        dth = 2 * np.pi / N_THETA
        area = (e[1:] ** 2 - e[:-1] ** 2) / 2 * dth
        inner = e[1:] * dth < pitch_mm  # cells narrower than a pixel
        r0 = float(e[int(inner.sum())]) if inner.any() else 0.0
        out = np.zeros((n, n))
        ni = int(inner.sum())
        if ni:  # the inner cells, each at its centre
            rc = (e[:ni] + e[1:ni + 1]) / 2
            tc = (np.arange(N_THETA) + 0.5) * dth
            ix = np.rint(rc[:, None] * np.cos(tc)[None, :] / pitch_mm).astype(np.int64) + n // 2
            iy = np.rint(rc[:, None] * np.sin(tc)[None, :] / pitch_mm).astype(np.int64) + n // 2
            ok = (ix >= 0) & (ix < n) & (iy >= 0) & (iy < n)
            np.add.at(out, (iy[ok], ix[ok]), self.energy[:ni][ok])
        inten = self.energy / area[:, None]  # per mm^2
        off = (np.arange(sub) + 0.5) / sub - 0.5
        c = (np.arange(n) - n // 2) * pitch_mm
        acc = np.zeros((n, n))
        for dy in off:
            y = (c + dy * pitch_mm)[:, None]
            for dx in off:
                x = (c + dx * pitch_mm)[None, :]
                r = np.hypot(x, y)
                ir = np.searchsorted(e, r, side="right") - 1
                it = (np.mod(np.arctan2(y, x), 2 * np.pi) / dth).astype(np.int64) % N_THETA
                use = (r >= r0) & (ir < len(area))
                acc += np.where(use, inten[np.clip(ir, 0, len(area) - 1), it], 0.0)
        return out + acc / (sub * sub) * pitch_mm**2


@functools.lru_cache(maxsize=8)
def _pupil_cumulative(design) -> np.ndarray:
    """(regions, N_PUPIL + 1, N_THETA): the light of each region within radius edge i of the
    pupil, per angular bin (equal-area radial bins; each region's share of a cell from 3 x 3
    sub-samples)."""
    R = design.aperture_radius_mm
    s = (np.arange(3) + 0.5) / 3
    r2 = (np.arange(N_PUPIL)[:, None] + s[None, :]).ravel() / N_PUPIL * R * R
    th = (np.arange(N_THETA)[:, None] + s[None, :]).ravel() * (2 * np.pi / N_THETA)
    rho = np.sqrt(r2)[:, None]
    region = design.region_of(rho * np.cos(th)[None, :], rho * np.sin(th)[None, :])
    region = region.reshape(N_PUPIL, 3, N_THETA, 3)
    n_regions = design.fusion.n_regions
    cell = 1.0 / (N_PUPIL * N_THETA)
    occ = np.stack([(region == r).mean(axis=(1, 3)) for r in range(n_regions)]) * cell
    return np.concatenate([np.zeros((n_regions, 1, N_THETA)), np.cumsum(occ, axis=1)], axis=1)


def _sweep_positions(sensor_range_mm, samples: int) -> np.ndarray:
    s = SensorRange.of(sensor_range_mm)
    if s.static:
        return np.array([s.start_mm])
    return s.start_mm + (np.arange(samples) + 0.5) / samples * (s.end_mm - s.start_mm)


def order_light(design, wavelengths_nm, weights, depth_m: float, sensor_range_mm, *, radius_mm: float,
                bin_mm: float, sweep_samples: int = 5, orders=None, efficiency_nm=None,
                min_efficiency: float = MIN_EFFICIENCY) -> PolarLight:
    """The light of an on-axis point at ``depth_m`` (m; inf for a point at infinity) at the
    sensor (``sensor_range_mm``: its distance behind the lens, one value or a sweep's start and
    end), summed over the spectrum (``wavelengths_nm``, ``weights`` summing to 1), every region
    and every order: a :class:`PolarLight` out to ``radius_mm`` in radial bins of ``bin_mm``.
    ``efficiency_nm`` (one per wavelength, default the wavelengths): the wavelengths whose order
    efficiencies are used, e.g. a folded spectrum's bin wavelengths (the fold keeps them across a
    bin; psf/spectral.py compares). Orders weaker than ``min_efficiency`` (per region and
    wavelength) are left out, of ``total`` too."""
    return order_light_sets(design, wavelengths_nm, weights, depth_m, sensor_range_mm, radius_mm=radius_mm,
                            bin_mm=bin_mm, sweep_samples=sweep_samples, orders=orders,
                            efficiency_sets=[efficiency_nm], min_efficiency=min_efficiency)[0]


def _edge_bins(c: np.ndarray, weights, e2: np.ndarray) -> list[np.ndarray]:
    """Per weight set: (edges, N_PUPIL + 1) the light of the terms (one per c) inside each output
    radius edge, as weights on the pupil's cumulative bins. A term maps edge e to the fractional
    pupil bin x = min(e^2 c, N_PUPIL), shared linearly between bins floor(x) and floor(x) + 1.

    Summed in closed form per bin: the terms whose x falls in [b, b + 1) are those with
    c in [b / e^2, (b + 1) / e^2), so with the terms sorted by c and prefix sums of w and w c, each
    (edge, bin) cell costs two look-ups (W = sum w, C = sum w c there: (1 + b) W - e^2 C to bin b,
    e^2 C - b W to bin b + 1), whatever the number of terms; the terms beyond the pupil's edge
    (x clipped to N_PUPIL) go whole to the last bin. The same sums as binning every (term, edge)
    pair (tests/test_orders.py compares), for edges x (N_PUPIL + 1) look-ups instead of
    terms x edges."""
    N = N_PUPIL
    order = np.argsort(c, kind="stable")
    cs = c[order]
    pos = e2 > 0
    ep = e2[pos][:, None]
    b = np.arange(N)[None, :]
    # idx[e, b]: the terms with c < b / e^2 (b = 0..N)
    idx = np.searchsorted(cs, np.arange(N + 1)[None, :] / ep, side="left")
    out = []
    for w in weights:
        ws = np.asarray(w, dtype=np.float64)[order]
        pw = np.concatenate([[0.0], np.cumsum(ws)])
        pc = np.concatenate([[0.0], np.cumsum(ws * cs)])
        W = pw[idx[:, 1:]] - pw[idx[:, :-1]]
        C = pc[idx[:, 1:]] - pc[idx[:, :-1]]
        cells = np.zeros((int(pos.sum()), N + 1))
        cells[:, :N] += (1 + b) * W - ep * C
        cells[:, 1:] += ep * C - b * W
        cells[:, N] += pw[-1] - pw[idx[:, N]]
        S = np.zeros((len(e2), N + 1))
        S[pos] = cells
        S[~pos, 0] = pw[-1]  # the centre: every term at the pupil's centre
        out.append(S)
    return out


def order_light_sets(design, wavelengths_nm, weights, depth_m: float, sensor_range_mm, *, radius_mm: float,
                     bin_mm: float, sweep_samples: int = 5, orders=None, efficiency_sets=(None,),
                     min_efficiency: float = MIN_EFFICIENCY) -> list[PolarLight]:
    """:func:`order_light` for several sets of efficiency wavelengths at once (``efficiency_sets``:
    each None or one wavelength per wavelength), one :class:`PolarLight` per set: where each order
    lands depends on the wavelength alone, so the sets share it and differ only in the weights."""
    lam = np.atleast_1d(np.asarray(wavelengths_nm, dtype=np.float64))
    w = np.atleast_1d(np.asarray(weights, dtype=np.float64))
    if lam.shape != w.shape or not np.all(w >= 0) or not (abs(w.sum() - 1) < 1e-6):
        raise ConfigError("the spectrum needs one non-negative weight per wavelength, summing to 1.")
    sets = [lam if e is None else np.atleast_1d(np.asarray(e, dtype=np.float64)) for e in efficiency_sets]
    if any(e.shape != lam.shape for e in sets):
        raise ConfigError("efficiency_nm needs one wavelength per wavelength of the spectrum.")
    if not (radius_mm > 0 and bin_mm > 0):
        raise ConfigError(f"radius_mm and bin_mm must be > 0, got {radius_mm}, {bin_mm}.")
    inv_z = 0.0 if not math.isfinite(depth_m) else 1.0 / (depth_m * 1e3)
    s = _sweep_positions(sensor_range_mm, sweep_samples)
    m = kept_orders(design) if orders is None else np.asarray(orders)
    cum = _pupil_cumulative(design)
    R2 = design.aperture_radius_mm**2
    n_out = int(math.ceil(radius_mm / bin_mm))
    edges = np.arange(n_out + 1) * bin_mm
    amap = design.fusion.focus_of_region()
    half = N_THETA // 2
    outs = [np.zeros((n_out + 1, N_THETA)) for _ in sets]
    totals = [0.0 for _ in sets]
    e2 = edges**2
    for r in range(design.fusion.n_regions):
        fc = design.foci[amap[r]]
        # (wavelengths, orders) weights per set, the orders under min_efficiency left out of each
        wts = []
        for le in sets:
            eff = _efficiencies(phase_depth(design, fc, le), design.levels, m)
            wts.append(np.where(eff > min_efficiency, w[:, None] * eff, 0.0))
        keep = np.any(np.stack(wts) > 0, axis=0)  # (W, M)
        wi, mi = np.nonzero(keep)
        power = m[mi] * lam[wi] / (design.phase_order * fc.design_wavelength_nm * fc.focal_length_mm)
        k = (1.0 - s[None, :] * (power[:, None] - inv_z)).ravel()  # (terms = kept x sweep)
        tw = [np.repeat(wt[wi, mi] / len(s), len(s)) for wt in wts]
        for j, wt in enumerate(tw):
            totals[j] += float(wt.sum() * cum[r, -1].sum())
        c = N_PUPIL / R2 / np.maximum(k * k, 1e-18)  # x = edge^2 c: the pupil bin (fractional) an edge maps to
        conv, div = k >= 0, k < 0  # the diverging terms' light is turned by pi
        for j, (sc, sd) in enumerate(zip(_edge_bins(c[conv], [wt[conv] for wt in tw], e2),
                                         _edge_bins(c[div], [wt[div] for wt in tw], e2))):
            outs[j] += sc @ cum[r] + np.roll(sd @ cum[r], half, axis=1)
    return [PolarLight(edges, np.diff(o, axis=0), tot) for o, tot in zip(outs, totals)]


@functools.lru_cache(maxsize=1024)
def _missed(design, spectrum: tuple, depth_m: float, sensor_range_mm: tuple, half_mm: float) -> float:
    wl, w = spectrum
    pl = order_light(design, wl, w, depth_m, sensor_range_mm, radius_mm=half_mm * math.sqrt(2) * 1.01,
                     bin_mm=half_mm / 96)
    return max(0.0, 1.0 - pl.within_square(half_mm))


def missed_light(design, wavelengths_nm, weights, depth_m: float, sensor_range_mm, *, half_mm: float) -> float:
    """The share of the light entering the aperture that lands outside the square |x|, |y| <=
    ``half_mm`` around the image of an on-axis point (the sensor's diagonal: what no point of the
    field of view sends onto the sensor), by the order model: the light that misses the sensor.
    Independent of any propagation's sampling; cached per design, spectrum, depth and sweep."""
    if not half_mm > 0:
        raise ConfigError(f"the sensor's half-width must be > 0 mm, got {half_mm!r}.")
    sr = SensorRange.of(sensor_range_mm)
    sp = (tuple(float(x) for x in np.atleast_1d(wavelengths_nm)), tuple(float(x) for x in np.atleast_1d(weights)))
    return _missed(design, sp, float(depth_m), sr, float(half_mm))
