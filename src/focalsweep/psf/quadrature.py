"""The integrals of Eq. 3 as a frozen list of nodes: wavelengths (each with a weight per channel)
times propagation nodes (each a value of psi = 1/u + 1/d, read by one or more (depth, sensor
position) pairs).

Two grids, one walk (psf/engine.py):

``shared_grid``
    the sweep integral of every depth on one global psi grid (spacing = the sweep in 1/d over the
    number of sweep samples, anchored at 1/d_end, so an entry does not depend on which other depths
    its table holds), hat-function weights times the constant-velocity time density d^2. A node is
    propagated once at d_ref (the sweep's middle) and read by every pair that uses it, at its
    magnification d / d_ref.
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


def sweep_positions(sweep_mm, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Sensor distances and weights: midpoints of n equal bins of the sweep (or one position)."""
    d1, d2 = (float(sweep_mm), float(sweep_mm)) if np.ndim(sweep_mm) == 0 else (float(sweep_mm[0]), float(sweep_mm[1]))
    if d2 < d1:
        raise ConfigError(f"sweep interval {d1}-{d2} mm is reversed; give start <= end.")
    if d1 <= 0:
        raise ConfigError(f"sensor distances must be positive, got {d1} mm.")
    if d2 == d1 or n <= 1:
        return np.array([0.5 * (d1 + d2)]), np.array([1.0])
    edges = np.linspace(d1, d2, n + 1)
    return 0.5 * (edges[1:] + edges[:-1]), np.full(n, 1.0 / n)


def default_sweep_samples(sweep_mm, aperture_radius_mm: float, wavelength_nm: float, factor: float) -> int:
    """From the depth of focus (about +-2 lambda / a^2 in 1/u + 1/d): factor samples per lambda/a^2."""
    if np.ndim(sweep_mm) == 0 or sweep_mm[0] == sweep_mm[1]:
        return 1
    dP = 1.0 / sweep_mm[0] - 1.0 / sweep_mm[1]
    lam = wavelength_nm * 1e-6
    return max(3, int(math.ceil(factor * dP * aperture_radius_mm**2 / lam)) + 1)


def sweep_nodes(u_mm: float, sweep_mm, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sweep integral of one depth on the global psi = 1/u + 1/d grid (see the module notes).

    Returns node indices j (psi_j = 1/d_end + j h, h = (1/d_start - 1/d_end) / n), their weights
    (hat functions times the constant-velocity time density d^2, summing to 1) and the sensor
    distance d_j = 1 / (psi_j - 1/u) at which each node is seen from this depth.
    """
    d1, d2 = float(sweep_mm[0]), float(sweep_mm[1])
    inv_u = 0.0 if not math.isfinite(u_mm) else 1.0 / u_mm
    h = (1.0 / d1 - 1.0 / d2) / n
    a, b = inv_u + 1.0 / d2, inv_u + 1.0 / d1
    K = 64 * n
    psi = a + (np.arange(K) + 0.5) * (b - a) / K
    rho = 1.0 / (psi - inv_u) ** 2
    pos = (psi - 1.0 / d2) / h
    j0 = np.floor(pos).astype(np.int64)
    f = pos - j0
    lo = int(j0.min())
    w = np.bincount(j0 - lo, rho * (1 - f), minlength=int(j0.max()) - lo + 2)
    w[1:] += np.bincount(j0 - lo, rho * f, minlength=len(w) - 1)[: len(w) - 1]
    j = np.arange(lo, lo + len(w))
    keep = w > 0
    j, w = j[keep], w[keep] / w[keep].sum()
    d = 1.0 / (1.0 / d2 + j * h - inv_u)
    return j, w, d


@dataclass(frozen=True)
class Read:
    """One (depth, sensor position) pair reading a node: depth index, sweep weight, sensor distance."""
    k: int
    w: float
    d_mm: float


@dataclass(frozen=True)
class Node:
    psi: float  # 1/u + 1/d, 1/mm
    d_dft_mm: float  # the sensor distance the transform onto the window is taken at
    reads: tuple[Read, ...]
    u_mm: float | None = None  # per-pair nodes: the object distance (the radial path's exact sphere)


@dataclass(frozen=True, eq=False)
class Quadrature:
    wavelengths_nm: tuple[float, ...]
    weights: np.ndarray  # (wavelengths, channels): spectral weight of each wavelength per channel
    nodes: tuple[Node, ...]
    d_ref_mm: float  # where the pupils' sensor-side sphere is taken
    channels: int
    depths: int
    shared: bool
    stats: dict = field(default_factory=dict)

    @property
    def reads(self) -> list[tuple[int, Read]]:
        """(node index, read) in walk order."""
        return [(n, r) for n, node in enumerate(self.nodes) for r in node.reads]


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


def _sweep_count(spectra, sweep_mm, settings, aperture_radius_mm) -> int:
    lam_c = float(np.mean([np.dot(sp.wavelengths_nm, sp.weights) for sp in spectra]))
    return settings.sweep_samples or default_sweep_samples(sweep_mm, aperture_radius_mm, lam_c, settings.sweep_factor)


def shared_grid(spectra, depths_m, sweep_mm, settings, aperture_radius_mm: float) -> Quadrature:
    sweep_mm = (float(sweep_mm[0]), float(sweep_mm[1]))
    n_d = _sweep_count(spectra, sweep_mm, settings, aperture_radius_mm)
    u = object_distances_mm(depths_m, sweep_mm[1])
    reads: dict[int, list[Read]] = {}
    for k, u_mm in enumerate(u):
        for j, w, d in zip(*sweep_nodes(u_mm, sweep_mm, n_d)):
            reads.setdefault(int(j), []).append(Read(k, float(w), float(d)))
    lams, W = wavelength_weights(spectra)
    h = (1.0 / sweep_mm[0] - 1.0 / sweep_mm[1]) / n_d
    d_ref = 0.5 * (sweep_mm[0] + sweep_mm[1])
    nodes = tuple(Node(1.0 / sweep_mm[1] + j * h, d_ref, tuple(reads[j])) for j in sorted(reads))
    stats = {"wavelengths": len(lams), "nodes": len(nodes), "propagations": len(lams) * len(nodes),
             "pairs_unshared": sum(len(sp.wavelengths_nm) for sp in spectra) * len(u) * n_d}
    return Quadrature(lams, W, nodes, d_ref, len(spectra), len(u), True, stats)


def per_pair_grid(spectra, depths_m, sweep_mm, settings, aperture_radius_mm: float) -> Quadrature:
    n_d = _sweep_count(spectra, sweep_mm, settings, aperture_radius_mm)
    ds, wd = sweep_positions(sweep_mm, n_d)
    u = object_distances_mm(depths_m, float(ds.max()))
    nodes = []
    for k, u_mm in enumerate(u):
        inv_u = 0.0 if not math.isfinite(u_mm) else 1.0 / u_mm
        for d, w in zip(ds, wd):
            nodes.append(Node(inv_u + 1.0 / float(d), float(d), (Read(k, float(w), float(d)),), u_mm))
    lams, W = wavelength_weights(spectra)
    stats = {"wavelengths": len(lams), "nodes": len(nodes), "propagations": len(lams) * len(nodes),
             "pairs_unshared": len(lams) * len(nodes)}
    return Quadrature(lams, W, tuple(nodes), float(np.mean(ds)), len(spectra), len(u), False, stats)
