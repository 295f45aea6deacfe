"""How a multi-focal lens's foci share its aperture: :class:`Fusion` (regions of rings and
sectors, each carrying one focus) and the fusion schemes, by name (``rings``, ``ring-sectors``,
``sectors``; more with :func:`register_scheme`). optics/doe.py describes them."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..validate import number, text


@dataclass(frozen=True)
class Fusion:
    """How a lens's foci share its aperture: regions of rings and sectors, each carrying one focus.

    Parameters
    ----------
    scheme : str
        ``"rings"``, ``"ring-sectors"`` or ``"sectors"`` (or one added with :func:`register_scheme`).
    n_rings, n_sectors : int
        Rings (equal area unless ``ring_edges``) and sectors per ring.
    sector_twist_deg : float
        Rotation of each ring's sectors against the previous ring's, degrees.
    ring_edges : tuple of float
        Normalized outer ring edges, 0 < e_1 < ... < e_N = 1 (empty: equal areas).
    assignment : tuple of int
        Region (ring * n_sectors + sector) -> focus index (empty: region i carries focus i).

    Examples
    --------
    >>> import focalsweep as fs
    >>> fs.Fusion("ring-sectors", n_rings=3, n_sectors=3).n_regions
    9
    """

    scheme: str = "rings"
    n_rings: int = 1
    n_sectors: int = 1
    sector_twist_deg: float = 0.0
    # normalized outer ring edges (0 < e_1 < ... < e_N = 1); empty means equal area
    ring_edges: tuple[float, ...] = ()
    # region index (ring * n_sectors + sector) -> focus index; empty means region i -> focus i
    assignment: tuple[int, ...] = ()

    def __post_init__(self):
        w = "[fusion]"
        text(w, "scheme", self.scheme)
        number(w, "n_rings", self.n_rings, lo=1, hi=1000, integer=True)
        number(w, "n_sectors", self.n_sectors, lo=1, hi=1000, integer=True)
        number(w, "sector_twist_deg", self.sector_twist_deg)
        if not isinstance(self.ring_edges, (tuple, list)) or not isinstance(self.assignment, (tuple, list)):
            raise ConfigError(f"{w}: ring_edges and assignment must be lists of numbers.")
        # canonical form: tuples, and the default assignment spelled out (region i -> focus i)
        object.__setattr__(self, "ring_edges", tuple(float(number(w, "ring_edges", e)) for e in self.ring_edges))
        object.__setattr__(
            self, "assignment", tuple(number(w, "assignment", a, integer=True) for a in self.assignment)
            or tuple(range(self.n_regions))
        )

    @property
    def n_regions(self) -> int:
        return self.n_rings * self.n_sectors

    def edges(self) -> np.ndarray:
        """Normalized outer radii of the rings (equal area unless given)."""
        if self.ring_edges:
            return np.asarray(self.ring_edges, dtype=np.float64)
        k = np.arange(1, self.n_rings + 1)
        return np.sqrt(k / self.n_rings)

    def focus_of_region(self) -> tuple[int, ...]:
        return self.assignment


# Region functions: (fusion, r_normalized, theta) -> region index array (int).
SchemeFn = Callable[[Fusion, np.ndarray, np.ndarray], np.ndarray]
_SCHEMES: dict[str, SchemeFn] = {}


def register_scheme(name: str, fn: SchemeFn) -> None:
    """Add a fusion scheme: ``fn(fusion, rho, theta)`` returns the region index per point."""
    _SCHEMES[name] = fn


def _ring_index(fusion: Fusion, rho: np.ndarray) -> np.ndarray:
    edges = fusion.edges()
    return np.minimum(np.searchsorted(edges, rho, side="right"), fusion.n_rings - 1)


def _sector_index(n: int, theta: np.ndarray, offset: np.ndarray | float) -> np.ndarray:
    t = np.mod(theta - offset, 2 * np.pi)
    return np.minimum((t * (n / (2 * np.pi))).astype(np.int64), n - 1)


def _scheme_rings(fusion, rho, theta):
    return _ring_index(fusion, rho)


def _scheme_ring_sectors(fusion, rho, theta):
    ring = _ring_index(fusion, rho)
    sector = _sector_index(fusion.n_sectors, theta, np.deg2rad(fusion.sector_twist_deg) * ring)
    return ring * fusion.n_sectors + sector


def _scheme_sectors(fusion, rho, theta):
    return _sector_index(fusion.n_sectors, theta, 0.0)


register_scheme("rings", _scheme_rings)
register_scheme("ring-sectors", _scheme_ring_sectors)
register_scheme("sectors", _scheme_sectors)
