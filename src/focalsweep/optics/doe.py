"""Multi-focal diffractive lens designs: zones, fusion schemes, quantization, height maps.

A design fuses several Fresnel lenses (:class:`Focus`: a focal length and a design wavelength)
on one element. A fusion scheme (optics/fusion.py) assigns every point of the aperture to one
*region*; each region carries one focus. Built-in schemes (more can be registered with
:func:`~focalsweep.optics.fusion.register_scheme`):

``rings``
    ``n_rings`` concentric rings; by default of equal area (edges R*sqrt(k/N)), the paper's
    tri-focal layout (49.5 / 50 / 50.5 mm at 550 nm).
``ring-sectors``
    every ring split into ``n_sectors`` angular sectors; the sector pattern of ring k is rotated
    by k * ``sector_twist_deg``. The novem-focal design uses it: 3 equal-area rings (the tri-focal
    focal lengths) times 3 sectors of 120 degrees carrying the 640 / 550 / 460 nm designs, twisted
    by 60 degrees from ring to ring so that no sector boundary runs straight across the lens. The
    paper describes the novem-focal lens as an axially asymmetric mixture of three tri-focal
    designs at those wavelengths and leaves the best fusion open; this is one concrete choice.
``sectors``
    angular sectors only.

Phase of focus i (non-paraxial, in waves): psi_i(r) = (sqrt(r^2 + f_i^2) - f_i) / lambda_i. The
kinoform wraps the lens phase -2 pi psi into [0, 2 pi p) (p = ``phase_order``; the paper's 4 pi
design has p = 2), quantizes it to ``levels`` equal steps (floor, so level edges coincide with
zone edges) and turns it into glass height h = phi * lambda_i / (2 pi (n(lambda_i) - 1)).
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import ConfigError, FabricationError
from ..validate import number, text
from .fusion import _SCHEMES, Fusion
from .materials import material as _material


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Focus:
    """One focus of a multi-focal lens: a Fresnel lens's focal length at its design wavelength.

    Parameters
    ----------
    focal_length_mm : float
        The focal length at the design wavelength, mm.
    design_wavelength_nm : float
        The wavelength whose phase the zones wrap, nm (200-3000).

    Examples
    --------
    >>> import focalsweep as fs
    >>> fs.Focus(50.0, 550.0)
    Focus(focal_length_mm=50.0, design_wavelength_nm=550.0)
    """

    focal_length_mm: float
    design_wavelength_nm: float

    def __post_init__(self):
        number("[[foci]]", "focal_length_mm", self.focal_length_mm)
        number("[[foci]]", "design_wavelength_nm", self.design_wavelength_nm)
        if not (self.focal_length_mm > 0 and math.isfinite(self.focal_length_mm)):
            raise ConfigError(f"focal_length_mm must be positive, got {self.focal_length_mm}.")
        if not (200 <= self.design_wavelength_nm <= 3000):
            raise ConfigError(
                f"design_wavelength_nm must be in 200-3000 nm, got {self.design_wavelength_nm}."
            )


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LensDesign:
    """A multi-focal diffractive lens, as a value (TOML in, TOML out, content hash).

    Parameters
    ----------
    name : str
        The design's name (also the stem of the files ``focalsweep design`` writes).
    foci : tuple of Focus
        Focal length (mm) and design wavelength (nm) of each focus.
    fusion : Fusion
        How the foci share the aperture: ``"rings"`` (equal-area rings), ``"ring-sectors"``
        (rings of sectors, the novem-focal lens) or a registered scheme.
    aperture_diameter_mm : float
        Clear aperture (8 mm: the paper's f/6.25 at 50 mm).
    phase_order : int
        Phase wrapping in units of 2 pi (2: the paper's 4 pi profile).
    levels : int
        Height levels of the quantized profile (16 for the paper's 4-step x 4 lithography).
    material : str
        Substrate (``"fused_silica"``: Sellmeier dispersion, optics/materials.py).
    min_feature_um : float
        The finest feature the fabrication can make; designs finer than it are refused.

    Attributes
    ----------
    content_hash : str
        16 hex digits of the design's TOML: tables and captures record it.

    Examples
    --------
    Three equal-area rings at 550 nm, built by hand: the same physics as :func:`tri_focal`, so the
    same content hash (the name does not count).

    >>> import focalsweep as fs
    >>> from focalsweep.optics.doe import Focus, Fusion
    >>> lens = fs.LensDesign(name="mine", foci=tuple(Focus(f, 550.0) for f in (49.5, 50.0, 50.5)),
    ...                      fusion=Fusion("rings", n_rings=3))
    >>> lens.content_hash == fs.tri_focal().content_hash
    True
    >>> lens.aperture_radius_mm, lens.phase_order, lens.levels
    (4.0, 2, 16)

    The outermost ring's zones are the finest (about 14 um), well above the 0.5 um feature limit:

    >>> round(lens.check_fabrication()["finest_zone_um"], 1)
    13.9
    """

    name: str
    foci: tuple[Focus, ...]
    fusion: Fusion = field(default_factory=Fusion)
    aperture_diameter_mm: float = 8.0
    phase_order: int = 2
    levels: int = 16
    material: str = "fused_silica"
    min_feature_um: float = 0.5

    def __post_init__(self):
        w = "design"
        text(w, "name", self.name)
        if not self.name.strip():
            raise ConfigError("design: name must not be empty.")
        if not self.foci:
            raise ConfigError("a design needs at least one focus ([[foci]] in the TOML).")
        if not isinstance(self.fusion, Fusion) or not all(isinstance(f, Focus) for f in self.foci):
            raise ConfigError("design: fusion must be a Fusion and foci Focus values (or write them as TOML tables).")
        number(w, "aperture_diameter_mm", self.aperture_diameter_mm, lo=0, lo_open=True, hi=1000)
        number(w, "phase_order", self.phase_order, lo=1, hi=64, integer=True)
        number(w, "levels", self.levels, lo=2, hi=4096, integer=True)
        number(w, "min_feature_um", self.min_feature_um, lo=0, lo_open=True, hi=1e4)
        text(w, "material", self.material)
        if int(self.phase_order) != self.phase_order or self.phase_order < 1:
            raise ConfigError(f"phase_order must be an integer >= 1, got {self.phase_order}.")
        if int(self.levels) != self.levels or self.levels < 2:
            raise ConfigError(f"levels must be an integer >= 2, got {self.levels}.")
        if self.fusion.scheme not in _SCHEMES:
            raise ConfigError(
                f"unknown fusion scheme {self.fusion.scheme!r}; known: {', '.join(sorted(_SCHEMES))}."
            )
        if self.fusion.n_rings < 1 or self.fusion.n_sectors < 1:
            raise ConfigError("fusion.n_rings and fusion.n_sectors must be >= 1.")
        if self.fusion.scheme == "rings" and self.fusion.n_sectors != 1:
            raise ConfigError("the 'rings' scheme has no sectors; use 'ring-sectors' or n_sectors = 1.")
        if self.fusion.scheme == "sectors" and self.fusion.n_rings != 1:
            raise ConfigError("the 'sectors' scheme has no rings; use 'ring-sectors' or n_rings = 1.")
        if self.fusion.ring_edges:
            e = np.asarray(self.fusion.ring_edges)
            if len(e) != self.fusion.n_rings or np.any(np.diff(e) <= 0) or e[0] <= 0 or abs(e[-1] - 1) > 1e-12:
                raise ConfigError(
                    "fusion.ring_edges must list n_rings increasing normalized radii ending at 1.0."
                )
        amap = self.fusion.focus_of_region()
        if len(amap) != self.fusion.n_regions:
            raise ConfigError(
                f"fusion.assignment has {len(amap)} entries but the scheme has "
                f"{self.fusion.n_regions} regions (n_rings * n_sectors)."
            )
        if any(not (0 <= a < len(self.foci)) for a in amap):
            raise ConfigError(
                f"fusion.assignment refers to foci outside 0..{len(self.foci) - 1}: {list(amap)}."
            )
        _material(self.material)  # unknown material -> ConfigError

    # -- identity ---------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = asdict(self)
        d["foci"] = [asdict(f) for f in self.foci]
        d["fusion"]["ring_edges"] = list(self.fusion.ring_edges)
        d["fusion"]["assignment"] = list(self.fusion.focus_of_region())
        return d

    @property
    def content_hash(self) -> str:
        """SHA-256 (16 hex digits) of every physical parameter; the name does not count."""
        d = self.to_dict()
        d.pop("name")
        d.pop("min_feature_um")
        text = json.dumps(d, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @property
    def aperture_radius_mm(self) -> float:
        return self.aperture_diameter_mm / 2

    # -- phase and height -------------------------------------------------------------------
    def index(self, wavelength_nm):
        return _material(self.material).index(wavelength_nm)

    def max_height_um(self, focus: Focus) -> float:
        """Height of a full 2 pi p phase step for *focus* (the etch depth before quantization)."""
        lam = focus.design_wavelength_nm
        return self.phase_order * lam / (self.index(lam) - 1.0) / 1000.0

    def zone_radii_mm(self, focus: Focus) -> np.ndarray:
        """Radii where the wrapped phase jumps (psi = m p waves), inside the aperture."""
        f = focus.focal_length_mm
        step = self.phase_order * focus.design_wavelength_nm * 1e-6
        r_max = self.aperture_radius_mm
        m_max = int((math.hypot(r_max, f) - f) / step)
        m = np.arange(1, m_max + 1)
        return np.sqrt((f + m * step) ** 2 - f**2)

    def region_of(self, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
        """Region index of every point (meaningful inside the aperture)."""
        rho = np.hypot(x_mm, y_mm) / self.aperture_radius_mm
        theta = np.arctan2(y_mm, x_mm)
        return _SCHEMES[self.fusion.scheme](self.fusion, rho, theta)

    def _focus_arrays(self):
        amap = np.asarray(self.fusion.focus_of_region())
        f = np.array([fc.focal_length_mm for fc in self.foci])[amap]
        lam_mm = np.array([fc.design_wavelength_nm for fc in self.foci])[amap] * 1e-6
        h_full = np.array([self.max_height_um(fc) for fc in self.foci])[amap]
        return f, lam_mm, h_full

    def level_of(self, x_mm, y_mm):
        """(region, quantized level 0..L-1, inside-aperture) at each point."""
        x_mm = np.asarray(x_mm, dtype=np.float64)
        y_mm = np.asarray(y_mm, dtype=np.float64)
        region = self.region_of(x_mm, y_mm)
        f, lam_mm, _ = self._focus_arrays()
        fr, lr = f[region], lam_mm[region]
        r2 = x_mm**2 + y_mm**2
        # psi in waves; sqrt(r^2+f^2)-f written stably as r^2 / (sqrt(r^2+f^2)+f)
        psi = r2 / (np.sqrt(r2 + fr**2) + fr) / lr
        frac = np.mod(-psi / self.phase_order, 1.0)  # wrapped phase / (2 pi p) in [0, 1)
        level = np.minimum((frac * self.levels).astype(np.int64), self.levels - 1)
        inside = r2 <= self.aperture_radius_mm**2
        return region, level, inside

    def height_um(self, x_mm, y_mm) -> np.ndarray:
        """Point-sampled quantized glass height (0 outside the aperture)."""
        region, level, inside = self.level_of(x_mm, y_mm)
        _, _, h_full = self._focus_arrays()
        h = h_full[region] * level / self.levels
        return np.where(inside, h, 0.0)

    # -- fabrication --------------------------------------------------------------------------
    def fabrication_report(self) -> dict:
        """Finest zone and level widths per focus, the etch depth, and what they imply."""
        rows = []
        edges = self.fusion.edges() * self.aperture_radius_mm
        amap = self.fusion.focus_of_region()
        for i, fc in enumerate(self.foci):
            regions = [k for k, a in enumerate(amap) if a == i]
            if not regions:
                continue
            r_out = max(edges[k // self.fusion.n_sectors] for k in regions)
            f = fc.focal_length_mm
            lam_mm = fc.design_wavelength_nm * 1e-6
            zone_um = self.phase_order * lam_mm * math.hypot(r_out, f) / r_out * 1e3
            rows.append(
                {
                    "focus": i,
                    "focal_length_mm": f,
                    "design_wavelength_nm": fc.design_wavelength_nm,
                    "outer_radius_mm": float(r_out),
                    "finest_zone_um": float(zone_um),
                    "finest_level_um": float(zone_um / self.levels),
                    "max_height_um": float(self.max_height_um(fc)),
                }
            )
        finest_zone = min(r["finest_zone_um"] for r in rows)
        finest_level = min(r["finest_level_um"] for r in rows)
        return {
            "foci": rows,
            "finest_zone_um": finest_zone,
            "finest_level_um": finest_level,
            "max_etch_depth_um": max(r["max_height_um"] for r in rows) * (self.levels - 1) / self.levels,
            "min_feature_um": self.min_feature_um,
        }

    def check_fabrication(self) -> dict:
        """Raise if zones are below twice the minimum feature; warn if levels are below it."""
        rep = self.fabrication_report()
        mf = self.min_feature_um
        if rep["finest_zone_um"] < 2 * mf:
            raise FabricationError(
                f"design {self.name!r}: the finest zone is {rep['finest_zone_um']:.3f} um, below "
                f"twice the minimum feature {mf} um, so even a binary profile cannot be made; "
                "use a longer focal length, a smaller aperture or a larger phase_order."
            )
        if rep["finest_level_um"] < mf:
            warnings.warn(
                f"design {self.name!r}: the finest level is {rep['finest_level_um']:.3f} um, below "
                f"the minimum feature {mf} um; outer levels will merge (use fewer levels).",
                stacklevel=2,
            )
        return rep

    # -- rendering ----------------------------------------------------------------------------
    def render_height_map(
        self, n: int, pitch_um: float | None = None, *, supersample: int = 8, chunk_rows: int = 256
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """Area-averaged height map (um) and aperture coverage on an n x n grid.

        Pixels whose four corners agree on (region, level, inside) are uniform and take the
        exact level height; every other pixel (a step, a ring or sector edge, the rim) is
        averaged over ``supersample``^2 sub-samples. If the pitch is coarser than the finest
        level, every pixel is supersampled. Returns (height_um, coverage, pitch_um).
        """
        if n < 1:
            raise ConfigError(f"grid size must be >= 1, got {n}.")
        if pitch_um is None:
            pitch_um = self.aperture_diameter_mm * 1e3 / n
        if pitch_um <= 0:
            raise ConfigError(f"pitch_um must be positive, got {pitch_um}.")
        p = pitch_um * 1e-3
        all_mixed = p * 1e3 > self.fabrication_report()["finest_level_um"]
        ss = int(supersample)
        height = np.empty((n, n), dtype=np.float64)
        cover = np.empty((n, n), dtype=np.float64)
        _, _, h_full = self._focus_arrays()
        corners = (np.arange(n + 1) - n / 2) * p
        centres = (np.arange(n) - (n - 1) / 2) * p
        sub = (np.arange(ss) - (ss - 1) / 2) / ss * p
        for r0 in range(0, n, chunk_rows):
            r1 = min(n, r0 + chunk_rows)
            yc, xc = np.meshgrid(corners[r0 : r1 + 1], corners, indexing="ij")
            reg, lev, ins = self.level_of(xc, yc)
            key = (reg * self.levels + lev) * 2 + ins
            same = (key[:-1, :-1] == key[1:, :-1]) & (key[:-1, :-1] == key[:-1, 1:]) & (
                key[:-1, :-1] == key[1:, 1:]
            )
            if all_mixed:
                same[:] = False
            y, x = np.meshgrid(centres[r0:r1], centres, indexing="ij")
            hc = self.height_um(x, y)
            inc = (x**2 + y**2) <= self.aperture_radius_mm**2
            h_blk = hc.astype(np.float64)
            c_blk = inc.astype(np.float64)
            iy, ix = np.nonzero(~same)
            if iy.size:
                sy = y[iy, ix][:, None, None] + sub[None, :, None]
                sx = x[iy, ix][:, None, None] + sub[None, None, :]
                hs = self.height_um(np.broadcast_to(sx, (iy.size, ss, ss)), np.broadcast_to(sy, (iy.size, ss, ss)))
                cs = (sx**2 + sy**2) <= self.aperture_radius_mm**2
                h_blk[iy, ix] = hs.mean(axis=(1, 2))
                c_blk[iy, ix] = cs.mean(axis=(1, 2))
            height[r0:r1] = h_blk
            cover[r0:r1] = c_blk
        return height, cover, float(pitch_um)


# the files and the paper's lenses: optics/designs.py (TOML in and out, tri_focal, novem_focal,
# resolve_design), which imports this module
