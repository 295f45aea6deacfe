"""The integrals of Eq. 3 as a frozen list of nodes: per propagated wavelength, propagation nodes
(each a value of psi = 1/u + 1/d), each read by one or more depths with a weight per channel.

Two grids, one walk (psf/engine.py):

``shared_grid``
    the sweep integral of every depth on one global psi grid (spacing = the sweep in 1/d over the
    number of sweep samples, but no finer than the intensity's band needs: ``node_spacing``;
    anchored at 1/d_end, so an entry does not depend on which other depths its table holds),
    weights of Keys' cubic interpolation between nodes times the constant-velocity time density d^2. A node is
    propagated once at d_ref (the sweep's middle) and read by every pair that uses it, at its
    magnification d / d_ref.

    Folded (``fold_spectrum``, spectra with fine samples, an optic with ``equivalent_psi``): the
    spectral integral runs over the fine samples too. A diffractive lens's wavelength acts on the
    pupil phase as a defocus (psi at lambda equals psi lambda_i / lambda at lambda_i), so each fine
    sample's sweep is mapped to the equivalent psi at the propagated wavelength of its bin and read
    there at its own scale lambda d. The nodes then cover the sweep widened by the bin's chromatic
    focal shift, and only the zone efficiencies' change across a bin is approximated. Equal bins of
    lines (the unfolded grid) put a line's whole focal shift in one place: 5 lines over a 10 nm FWHM
    channel were 2-7 % off a converged spectrum on the tri-focal lens.
``per_pair_grid``
    one node per (depth, sensor position) pair at the midpoints of equal sweep bins, propagated at
    the pair's own sensor distance (no magnification; on the radial path with the exact spheres of
    both u and d).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError
from ..sensor_range import SensorRange


def sweep_positions(sensor_range_mm, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Sensor distances and weights: midpoints of n equal bins of the sweep (or one position)."""
    d1, d2 = SensorRange.of(sensor_range_mm)
    if d2 == d1 or n <= 1:
        return np.array([0.5 * (d1 + d2)]), np.array([1.0])
    edges = np.linspace(d1, d2, n + 1)
    return 0.5 * (edges[1:] + edges[:-1]), np.full(n, 1.0 / n)


def default_sweep_samples(sensor_range_mm, aperture_radius_mm: float, wavelength_nm: float, factor: float) -> int:
    """From the depth of focus (about +-2 lambda / a^2 in 1/u + 1/d): factor samples per lambda/a^2."""
    r = SensorRange.of(sensor_range_mm)
    if r.static:
        return 1
    dP = r.psi_width
    lam = wavelength_nm * 1e-6
    return max(3, int(math.ceil(factor * dP * aperture_radius_mm**2 / lam)) + 1)


def node_spacing(sensor_range_mm, n: int, lam_nm: float, settings, aperture_radius_mm: float) -> float:
    """The shared grid's psi spacing at a propagated wavelength: the sweep in 1/d over its n samples,
    but no finer than ``settings.psi_step`` x lambda / a^2 (0: no bound).

    The intensity at a window point is band-limited in psi: |U|^2 is a sum of
    exp(i pi psi (|xi1|^2 - |xi2|^2) / lambda) over pupil pairs within the aperture, so its
    frequencies stay below a^2 / (2 lambda) and samples every lambda / a^2 hold it whole (Nyquist).
    Nodes finer than that repeat what their neighbours know; the weights (module notes) stay
    integrals of the sweep over its sub-samples (64 n unfolded, FOLD_SUBSAMPLES per node folded).
    Measured with the hat weights (novem-focal, 2D, broadband, 64 px): the error against a
    63-sample grid grew from 9e-6 to 1.8e-4 up to 1.1 x Nyquist, then 1e-2 at 1.9 x; the cubic taps
    (_cubic_taps) and docs/accuracy.md have the rest."""
    h = SensorRange.of(sensor_range_mm).psi_width / n
    return max(h, settings.psi_step * lam_nm * 1e-6 / aperture_radius_mm**2)


KEYS_A = -0.5  # Keys' cubic convolution: third-order accurate, interpolating (1 at its node, 0 at the others)


def _keys(x):
    x = np.abs(x)
    a = KEYS_A
    return np.where(x < 1, ((a + 2) * x - (a + 3)) * x * x + 1,
                    np.where(x < 2, ((a * x - 5 * a) * x + 8 * a) * x - 4 * a, 0.0))


def _cubic_taps(pos: np.ndarray):
    """The psi integral's interpolation between nodes: floor(pos) and the four (offset, weight) taps
    of Keys' cubic at the fractional positions ``pos`` (in node spacings): the weights integrate
    the intensity interpolated to third order between nodes, where the hat functions used until
    2026-12-25 interpolated it linearly. Measured against a 96-sample sweep (tri-focal, radial, 32 px,
    1.5 / 2 / 9 m): at the old default grid (13 samples) 1.6-3.0e-5 where the hats were 1.9-3.0e-4
    (narrowband) and 2e-6 where they were 3.3-4.7e-5 (broadband); at psi_step 0.8, 7.5-8.6e-5 and
    1-2e-5 (hats 6.8e-4-1.1e-3 and 1.1-1.2e-4); a single line over 12 sweep samples 0.14 % at 0.8
    (hats 0.49 %)."""
    j0 = np.floor(pos).astype(np.int64)
    f = pos - j0
    return j0, [(-1, _keys(1 + f)), (0, _keys(f)), (1, _keys(1 - f)), (2, _keys(2 - f))]


def sweep_nodes(u_mm: float, sensor_range_mm, n: int, h: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sweep integral of one depth on the global psi = 1/u + 1/d grid (see the module notes).

    Returns node indices j (psi_j = 1/d_end + j h, by default h = (1/d_start - 1/d_end) / n), their
    weights (the cubic taps times the constant-velocity time density d^2 at 64 n sub-samples,
    summing to 1; the nodes beyond the sweep's ends may weigh a little below 0) and the sensor
    distance d_j = 1 / (psi_j - 1/u) at which each node is seen from this depth.
    """
    d1, d2 = SensorRange.of(sensor_range_mm)
    inv_u = 0.0 if not math.isfinite(u_mm) else 1.0 / u_mm
    h = (1.0 / d1 - 1.0 / d2) / n if h is None else h
    a, b = inv_u + 1.0 / d2, inv_u + 1.0 / d1
    K = 64 * n
    psi = a + (np.arange(K) + 0.5) * (b - a) / K
    rho = 1.0 / (psi - inv_u) ** 2
    j0, taps = _cubic_taps((psi - 1.0 / d2) / h)
    lo = int(j0.min()) - 1
    n_j = int(j0.max()) - lo + 3
    w = np.zeros(n_j)
    for o, t in taps:
        w += np.bincount(j0 + o - lo, rho * t, minlength=n_j)
    j = np.arange(lo, lo + n_j)
    keep = w != 0
    j, w = j[keep], w[keep] / w[keep].sum()
    d = 1.0 / (1.0 / d2 + j * h - inv_u)
    return j, w, d


@dataclass(frozen=True, eq=False)
class Read:
    """One depth reading a node: its weight per channel (spectral x sweep; a depth's reads sum to 1
    per channel), the same over (lambda d)^2 (1/mm^4, the intensity's scale) and the sensor scale
    lambda d (mm^2: the window's x reads the field at x / (lambda d)).
    A folded read stands for many (wavelength, sensor position) pairs: their weights summed, their
    scale averaged by the taps' size. It varies by d / u times the bin's relative width (below 2e-4)
    and by d times the taps' span in psi (four node spacings: up to 0.6 % at psi_step 0.8, most of
    the weight within one spacing); measured on the full novem-focal table at 256 px, every entry is
    within 0.0065 % of the same table on a grid 3x finer."""
    k: int
    w: np.ndarray
    wi: np.ndarray
    scale_mm2: float


@dataclass(frozen=True)
class Node:
    psi: float  # 1/u + 1/d, 1/mm (at the node's wavelength)
    d_dft_mm: float  # the sensor distance the transform onto the window is taken at
    reads: tuple[Read, ...]
    u_mm: float | None = None  # per-pair nodes: the object distance (the radial path's exact sphere)


@dataclass(frozen=True, eq=False)
class Quadrature:
    wavelengths_nm: tuple[float, ...]  # the wavelengths propagated
    nodes: tuple[tuple[Node, ...], ...]  # per wavelength
    d_ref_mm: float  # where the pupils' sensor-side sphere is taken
    channels: int
    depths: int
    shared: bool
    stats: dict = field(default_factory=dict)  # counts, and "folded": the spectrum folded into the psi grid

    def reads(self, li: int) -> list[tuple[int, Read]]:
        """(node index, read) of wavelength li in walk order."""
        return [(n, r) for n, node in enumerate(self.nodes[li]) for r in node.reads]

    def all_reads(self):
        return [r for nodes in self.nodes for node in nodes for r in node.reads]

    @property
    def n_nodes(self) -> int:
        return sum(len(n) for n in self.nodes)


def _read(k: int, w: np.ndarray, lam_nm: float, d_mm: float) -> Read:
    lamd = lam_nm * 1e-6 * d_mm
    return Read(k, w, w / lamd**2, lamd)


def object_distances_mm(depths_m, sweep_end_mm: float) -> list[float]:
    out = []
    for dm in depths_m:
        u_mm = math.inf if not math.isfinite(dm) else dm * 1e3
        if math.isfinite(u_mm) and u_mm <= sweep_end_mm:
            raise ConfigError(f"object distance {dm} m is not in front of the lens beyond the sensor distance.")
        out.append(u_mm)
    return out


def wavelength_weights(spectra) -> tuple[tuple[float, ...], np.ndarray]:
    """The union of the channels' wavelengths and each one's weight per channel (broadband spectra
    share wavelengths across channels)."""
    lams = sorted({round(float(x), 9) for sp in spectra for x in sp.wavelengths_nm})
    W = np.zeros((len(lams), len(spectra)))
    for c, sp in enumerate(spectra):
        for x, w in zip(sp.wavelengths_nm, sp.weights):
            W[lams.index(round(float(x), 9)), c] += w
    return tuple(lams), W


def _sweep_count(spectra, sensor_range_mm, settings, aperture_radius_mm) -> int:
    lam_c = float(np.mean([np.dot(sp.wavelengths_nm, sp.weights) for sp in spectra]))
    return settings.sweep_samples or default_sweep_samples(sensor_range_mm, aperture_radius_mm, lam_c, settings.sweep_factor)


def folds(spectra, settings, optic) -> bool:
    """Whether the shared grid folds these spectra's fine samples into psi (psf/optic.py)."""
    return bool(settings.fold_spectrum) and all(sp.continuous for sp in spectra) \
        and hasattr(optic, "equivalent_psi")


def fine_weights(spectra, lams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The union of the channels' fine samples, each one's weight per channel, and the index of the
    propagated wavelength (of ``lams``) nearest to it: the bin it is folded into."""
    fl = np.unique(np.round(np.concatenate([np.asarray(sp.fine_nm) for sp in spectra]), 9))
    Wf = np.zeros((len(fl), len(spectra)))
    for c, sp in enumerate(spectra):
        Wf[np.searchsorted(fl, np.round(np.asarray(sp.fine_nm), 9)), c] += sp.fine_weights
    owner = np.abs(fl[:, None] - np.asarray(lams)[None, :]).argmin(axis=1)
    return fl, Wf, owner


# sweep sub-samples per node spacing in a fold: 32 moved the read weights by 3e-6 (L1) from 64 and
# cut the full novem-focal grid from 4.2 to 0.8 s (16: 1.5e-5, 0.4 s; each fine wavelength's own
# shift fills the sweep in between)
FOLD_SUBSAMPLES = 32


def _fold(optic, u_mm, sensor_range_mm, n_d, lam_i, fl, wf, psi0, h):
    """One depth's reads of one propagated wavelength: every fine sample (weights wf (F, C)) and
    sweep sub-sample mapped to its equivalent psi at lam_i and spread on the psi grid by the cubic
    taps (_cubic_taps). Returns node indices j and per node: weights (C,), weights / (lambda d)^2 and the
    mean lambda d (weighted by the channels' summed weights)."""
    d1, d2 = SensorRange.of(sensor_range_mm)
    inv_u = 0.0 if not math.isfinite(u_mm) else 1.0 / u_mm
    # FOLD_SUBSAMPLES sweep sub-samples per node spacing (the taps' midpoint rule), whatever spacing
    # node_spacing chose
    K = FOLD_SUBSAMPLES * max(3, min(n_d, int(math.ceil((1.0 / d1 - 1.0 / d2) / h))))
    psi = inv_u + 1.0 / d2 + (np.arange(K) + 0.5) * (1.0 / d1 - 1.0 / d2) / K
    d = 1.0 / (psi - inv_u)
    rho = d * d / (d * d).sum()  # constant sensor velocity: time density d^2 in psi
    psi_eq = optic.equivalent_psi(psi[None, :], fl[:, None], lam_i)  # (F, K)
    j0, taps = _cubic_taps((psi_eq - psi0) / h)
    lo = int(j0.min()) - 1
    n = int(j0.max()) - lo + 3
    F = len(fl)
    # one (node, fine sample) cell per element, summed by bincount; the channels' weights depend on
    # the fine sample only, so they come after, as one (n, F) @ (F, C) product per quantity
    key = np.concatenate([((j0 + o - lo) * F + np.arange(F)[:, None]).ravel() for o, _ in taps])
    base = np.concatenate([(t * rho[None, :]).ravel() for _, t in taps])
    lamd = np.tile((fl[:, None] * 1e-6 * d[None, :]).ravel(), len(taps))

    def cells(v):
        return np.bincount(key, v, minlength=n * F).reshape(n, F)

    A = cells(base) @ wf
    B = cells(base / lamd**2) @ wf
    size = np.abs(base)  # the scale's average: by the taps' size, over the channels' summed weights
    wsum = wf.sum(axis=1)
    T = cells(size) @ wsum
    keep = T > 0
    S = (cells(size * lamd) @ wsum)[keep] / T[keep]
    return np.arange(lo, lo + n)[keep], A[keep], B[keep], S


MAX_PAIRS = 1_000_000  # (wavelength, depth, sweep position) pairs a table may ask for (the full novem-focal: 21483)


def check_pairs(spectra, n_depths: int, n_d: int) -> None:
    """Refuse, before any work, a table whose settings together ask for more than MAX_PAIRS pairs
    (each within its own bound: 1024 depths x 512 sweep samples x 401 wavelengths)."""
    pairs = sum(len(sp.wavelengths_nm) for sp in spectra) * n_depths * n_d
    if pairs > MAX_PAIRS:
        raise ConfigError(f"this table asks for {pairs:,} (wavelength, depth, sweep position) pairs ({n_depths} depth(s) x "
                          f"{n_d} sweep samples x the channels' wavelengths); at most {MAX_PAIRS:,}: fewer depths, "
                          "--sweep-samples or --wavelength-samples (nothing was computed).")


def shared_grid(spectra, depths_m, sensor_range_mm, settings, optic) -> Quadrature:
    R = optic.aperture_radius_mm
    sensor_range_mm = SensorRange.of(sensor_range_mm)
    n_d = _sweep_count(spectra, sensor_range_mm, settings, R)
    check_pairs(spectra, len(depths_m), n_d)
    u = object_distances_mm(depths_m, sensor_range_mm[1])
    lams, W = wavelength_weights(spectra)
    psi0 = 1.0 / sensor_range_mm.end_mm
    d_ref = sensor_range_mm.mid_mm
    folded = folds(spectra, settings, optic)
    if folded:
        fl, Wf, owner = fine_weights(spectra, lams)
    per_lambda = []
    for li, lam in enumerate(lams):
        reads: dict[int, list[Read]] = {}
        h = node_spacing(sensor_range_mm, n_d, lam, settings, R)
        for k, u_mm in enumerate(u):
            if folded:
                sel = owner == li
                if not sel.any():
                    continue
                for j, a, b, sc in zip(*_fold(optic, u_mm, sensor_range_mm, n_d, lam, fl[sel], Wf[sel], psi0, h)):
                    reads.setdefault(int(j), []).append(Read(k, a, b, float(sc)))
            else:
                for j, w, d in zip(*sweep_nodes(u_mm, sensor_range_mm, n_d, h)):
                    reads.setdefault(int(j), []).append(_read(k, W[li] * w, lam, float(d)))
        per_lambda.append(tuple(Node(psi0 + j * h, d_ref, tuple(reads[j])) for j in sorted(reads)))
    n_nodes = sum(len(n) for n in per_lambda)
    stats = {"wavelengths": len(lams), "nodes": n_nodes, "propagations": n_nodes, "folded": folded,
             "pairs_unshared": sum(len(sp.wavelengths_nm) for sp in spectra) * len(u) * n_d}
    return Quadrature(lams, tuple(per_lambda), d_ref, len(spectra), len(u), True, stats)


def per_pair_grid(spectra, depths_m, sensor_range_mm, settings, aperture_radius_mm: float) -> Quadrature:
    """One node per (depth, sensor position) pair; the spectrum as lines at its samples."""
    n_d = _sweep_count(spectra, sensor_range_mm, settings, aperture_radius_mm)
    check_pairs(spectra, len(depths_m), n_d)
    ds, wd = sweep_positions(sensor_range_mm, n_d)
    u = object_distances_mm(depths_m, float(ds.max()))
    lams, W = wavelength_weights(spectra)
    per_lambda = []
    for li, lam in enumerate(lams):
        nodes = []
        for k, u_mm in enumerate(u):
            inv_u = 0.0 if not math.isfinite(u_mm) else 1.0 / u_mm
            for d, w in zip(ds, wd):
                nodes.append(Node(inv_u + 1.0 / float(d), float(d), (_read(k, W[li] * w, lam, float(d)),), u_mm))
        per_lambda.append(tuple(nodes))
    n_nodes = sum(len(n) for n in per_lambda)
    stats = {"wavelengths": len(lams), "nodes": n_nodes, "propagations": n_nodes, "folded": False,
             "pairs_unshared": n_nodes}
    return Quadrature(lams, tuple(per_lambda), float(np.mean(ds)), len(spectra), len(u), False, stats)
