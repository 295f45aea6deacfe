"""The 2D pupil of one wavelength (``Pupils``): the area-averaged field at the reference sensor
distance, synthesised on the device (``pupil_average``, kernels/propagate.cl through
psf/propagate.py) from sub-sample phases (lens + the exact sensor-side sphere) reduced mod 2 pi in
float64 on the host; the wavelength-independent sub-sample geometry is computed once per d_ref."""

from __future__ import annotations

import math

import numpy as np
import pyopencl.array as cla

from ..errors import ConfigError
from ..runtime import tuning
from ..runtime.device import mapped, max_work_group  # noqa: F401 - max_work_group was defined here
from .propagate import TUNE_MIN_ITEMS, kernels, log

BUILTIN_SCHEMES = ("rings", "ring-sectors", "sectors")


def synth_layout(optic) -> dict | None:
    """What ``pupil_synth`` needs of an optic: its paraxial power P, an ideal lens's focal length fi,
    and for a DOE of rings and sectors the region table and every ring and level edge as r^2
    (mm^2, float64; turned into integer thresholds per sub-sample grid by ``synth_tables``). None
    where the phase is only known to Python (a registered fusion scheme, another optic): those
    pupils are averaged from host phases."""
    from .optic import DOEOptic, IdealLens

    if isinstance(optic, IdealLens):
        return {"P": 1.0 / optic.focal_length_mm, "fi": optic.focal_length_mm, "n_rings": 0, "n_sectors": 1, "twist": 0.0}
    if not isinstance(optic, DOEOptic) or optic.design.fusion.scheme not in BUILTIN_SCHEMES:
        return None
    des = optic.design
    fu = des.fusion
    R = des.aperture_radius_mm
    rings = fu.n_rings if fu.scheme != "sectors" else 1
    edges2 = (fu.edges()[:-1] * R) ** 2 if fu.scheme != "sectors" else np.zeros(0)
    amap = fu.focus_of_region()
    L, p = int(des.levels), int(des.phase_order)
    level_edges2 = []  # per focus: r^2 where psi L / p crosses 1, 2, ... (psi = (sqrt(r^2 + f^2) - f) / lambda_i)
    for fc in des.foci:
        f, lam = fc.focal_length_mm, fc.design_wavelength_nm * 1e-6
        jmax = int(math.floor((math.hypot(R, f) - f) / lam * L / p)) + 1
        s_ = np.arange(1, jmax + 1) * (p * lam / L)
        level_edges2.append(s_ * (2 * f + s_))
    regions = [(amap[g], des.foci[amap[g]].focal_length_mm, L / (p * des.foci[amap[g]].design_wavelength_nm * 1e-6),
                des.max_height_um(des.foci[amap[g]])) for g in range(fu.n_regions)]
    return {"P": 0.0, "fi": 0.0, "n_rings": rings, "n_sectors": fu.n_sectors if fu.scheme != "rings" else 1,
            "twist": math.radians(fu.sector_twist_deg) if fu.scheme == "ring-sectors" else 0.0,
            "edges2": edges2, "level_edges2": level_edges2, "regions": regions, "L": L}


def synth_tables(layout: dict, R: float, ns: int) -> dict:
    """The integer m2 = (r / h)^2 thresholds of one sub-sample grid (ns per side, h = R / ns):
    an edge at r^2 = e is reached by the sub-samples with m2 >= ceil(e / h^2)."""
    h2 = (R / ns) ** 2
    if ns > 32768:
        raise ConfigError(f"pupil_n x subsamples = {ns} exceeds 32768 per side (the device's integer radii).")
    out = {"rim": ns * ns, "ring_thr": np.ones(1, np.int32), "zone": np.zeros(4), "thr": np.zeros(1, np.int32)}
    if not layout["n_rings"]:
        return out
    if len(layout["edges2"]):
        out["ring_thr"] = np.ceil(np.asarray(layout["edges2"]) / h2).astype(np.int32)
    offs, thr = [], []
    o = 0
    for e in layout["level_edges2"]:
        offs.append((o, len(e)))
        thr.append(np.ceil(e / h2).astype(np.int64))
        o += len(e)
    out["thr"] = np.minimum(np.concatenate(thr), 2**31 - 1).astype(np.int32)
    out["zone"] = np.array([[offs[fi][0], offs[fi][1], f, scale] for fi, f, scale, _ in layout["regions"]]).ravel()
    return out


def ideal_moments(eq: np.ndarray, settings, h: float) -> np.ndarray:
    """(N, 4) complex: per sample column i, sum_b eq[i S + b] ax_b^q for q = 0..3, ax_b = (mx_b^2 -
    mxc^2) h^2 in float64 (pupil_ideal's separable sum; the rows share the table)."""
    N, S = settings.pupil_n, settings.subsamples
    ns = N * S
    mx = (2 * np.arange(ns) + 1 - ns).reshape(N, S).astype(np.float64)
    mxc = (S * (2 * np.arange(N) + 1) - ns).astype(np.float64)
    ax = (mx**2 - mxc[:, None] ** 2) * (h * h)  # mm^2, as the remainder's slope is per mm^2
    return np.stack([(eq.reshape(N, S) * ax**q).sum(axis=1) for q in range(4)], axis=1)


_RIM: dict = {}  # (N, S) -> the samples the rim crosses


def rim_samples(N: int, S: int) -> np.ndarray:
    """Pixel indices j N + i (int32) of the samples with sub-samples on both sides of the rim (m2 =
    mx^2 + my^2 <= (N S)^2 for some, not all): pupil_ideal leaves them to pupil_synth (which takes
    them as (i, j) pairs). Geometry only: kept per (N, S)."""
    if (N, S) not in _RIM:
        ns = N * S
        a = np.abs(S * (2 * np.arange(N, dtype=np.int64) + 1) - ns)
        hi2, lo2 = (a + S - 1) ** 2, np.maximum(a - (S - 1), 0) ** 2
        rows, B = [], max(1, 2**20 // N)
        for j0 in range(0, N, B):  # blocks of rows: "all inside" fails and "all outside" fails
            jj, ii = np.nonzero((hi2[None, :] + hi2[j0:j0 + B, None] > ns * ns) & (lo2[None, :] + lo2[j0:j0 + B, None] <= ns * ns))
            rows.append((jj + j0) * N + ii)
        while len(_RIM) >= 8:
            _RIM.pop(next(iter(_RIM)))
        _RIM[(N, S)] = np.concatenate(rows).astype(np.int32)
    return _RIM[(N, S)]


class Pupils:
    """Area-averaged 2D pupil fields of one optic, one per (wavelength, d_ref): synthesized on the
    device sub-sample by sub-sample for the built-in optics (``pupil_synth``), else averaged from
    sub-sample phases computed on the host (``pupil_average``)."""

    def __init__(self, optic, settings, dev):
        self.optic, self.settings, self.dev = optic, settings, dev
        self._geometry: dict = {}  # host path: d_ref -> sub-sample geometry
        self._tables: dict = {}  # device path: sub-samples per side -> uploaded integer thresholds
        self.layout = synth_layout(optic)
        if self.layout is None:
            log.info("2D pupils of %s from host phases (a fusion scheme the device kernel does not know)",
                     getattr(optic, "name", type(optic).__name__))

    def _subsamples(self, d_ref):
        """lambda-independent float64 geometry at the sub-samples (once per d_ref)."""
        if d_ref not in self._geometry:
            s = self.settings
            R = self.optic.aperture_radius_mm
            ns = s.pupil_n * s.subsamples
            ds_ = 2 * R / ns
            xs = (np.arange(ns) + 0.5) * ds_ - R
            X, Y = np.meshgrid(xs, xs)
            r2 = X * X + Y * Y
            sphere = r2 / (np.sqrt(r2 + d_ref * d_ref) + d_ref)  # OPD of the sensor-side sphere, mm
            base = self.optic.lens_base(X, Y) if hasattr(self.optic, "lens_base") else None
            self._geometry[d_ref] = (X, Y, sphere, ds_, base)
        return self._geometry[d_ref]

    def pupil(self, wavelength_nm: float, d_ref: float):
        """Device array (N, N) of the area-averaged pupil field at the reference sensor distance."""
        if self.layout is not None:
            return self._synth(wavelength_nm, d_ref)
        dev, s = self.dev, self.settings
        X, Y, sphere, ds_, base = self._subsamples(d_ref)
        k = 2 * math.pi / (wavelength_nm * 1e-6)
        lens = self.optic.phase_from_base(base, wavelength_nm) if base is not None else self.optic.phase_rad(X, Y, wavelength_nm)
        phase = np.mod(lens + k * sphere, 2 * math.pi).astype(dev.real_dtype)  # reduced in float64, sent at the precision
        ph = cla.to_device(dev.queue, phase)
        t = cla.empty(dev.queue, (s.pupil_n, s.pupil_n), dev.complex_dtype)
        R = self.optic.aperture_radius_mm
        kernels(dev).get("pupil_average")((s.pupil_n, s.pupil_n), None, ph, t, s.pupil_n, s.subsamples, ds_, R, R * R)
        return t

    def _synth(self, wavelength_nm: float, d_ref: float):
        dev, s, L = self.dev, self.settings, self.layout
        assert L is not None  # the device path runs only for the layouts its kernel knows
        rdt, cdt = dev.real_dtype, dev.complex_dtype
        R = self.optic.aperture_radius_mm
        ns = s.pupil_n * s.subsamples
        h = R / ns
        lam = wavelength_nm * 1e-6
        xs = (2 * np.arange(ns) + 1 - ns) * h
        eq = np.exp(1j * np.mod(math.pi * xs * xs * (1.0 / d_ref - L["P"]) / lam, 2 * math.pi))  # float64, then sent
        par = np.array([h, 2 * math.pi / lam, d_ref, L["fi"]])
        levels = int(L.get("L", 1))
        if L["n_rings"]:  # every level's phase per region at this wavelength
            a = float(self.optic.phase_from_base(1.0, wavelength_nm))  # rad per um of glass
            hf = np.array([r[3] for r in L["regions"]])
            elev = np.exp(1j * np.mod(a * hf[:, None] * np.arange(levels)[None, :] / levels, 2 * math.pi)).ravel()
        else:
            elev = np.ones(1)
        if ns not in self._tables:  # the grid's integer thresholds, uploaded once
            tb = synth_tables(L, R, ns)
            self._tables[ns] = [cla.to_device(dev.queue, np.asarray(v, dtype)) for v, dtype in (
                (np.array([tb["rim"], levels]), np.int32), (tb["ring_thr"], np.int32), (tb["zone"], rdt), (tb["thr"], np.int32),
                (np.array([L["twist"]]), np.float64 if dev.info.fp64 else np.float32))]
        ipar, ring_thr, zone, thr, twist = self._tables[ns]
        t = cla.empty(dev.queue, (s.pupil_n, s.pupil_n), cdt)
        gshape = (s.pupil_n, s.pupil_n)
        eq_d, par_d = cla.to_device(dev.queue, eq.astype(cdt)), cla.to_device(dev.queue, par.astype(rdt))
        ideal = not L["n_rings"]
        listed = ipar  # pupil_synth's sample list: none (a placeholder) for a DOE's whole grid
        if ideal:  # every sample inside the rim in O(1) from per-axis moments, then the rim's samples
            X = ideal_moments(eq, s, h)  # (N, 4) complex -> planar (8, N): real parts, then imaginary
            mom = cla.to_device(dev.queue, np.ascontiguousarray(np.concatenate([X.real.T, X.imag.T]), rdt))
            # eight samples per work-item as vectors (float32; double8 breaks PoCL 3.0's build, see spread_cols)
            vec = 8 if s.pupil_n % 8 == 0 and rdt == np.float32 else 1
            ki = kernels(dev).get("pupil_ideal", PS_S=s.subsamples, PI_VEC=vec)
            a = np.abs(s.subsamples * (2 * np.arange(s.pupil_n, dtype=np.int64) + 1) - ns)
            near2 = cla.to_device(dev.queue, (np.maximum(a - (s.subsamples - 1), 0) ** 2).astype(np.int32))
            vshape = (s.pupil_n // vec, s.pupil_n)

            def launch_ideal(local):
                ki(vshape, local, t, mom, near2, par_d, ns * ns, s.pupil_n)

            launch_ideal(tuning.local_2d(dev, "pupil_ideal", ki.kernel, vshape, launch_ideal, min_items=TUNE_MIN_ITEMS // 8))
            rim = rim_samples(s.pupil_n, s.subsamples)
            if not len(rim):
                return t
            listed = cla.to_device(dev.queue, np.stack([rim % s.pupil_n, rim // s.pupil_n], axis=1).astype(np.int32))
        k = kernels(dev).get("pupil_synth", PS_S=s.subsamples, PS_IDEAL=int(ideal), PS_LIST=int(ideal))
        args = (t, eq_d, listed, par_d, ipar, ring_thr, zone, cla.to_device(dev.queue, elev.astype(cdt)), thr, twist, s.pupil_n,
                L["n_rings"], L["n_sectors"])
        if ideal:
            k((len(rim),), None, *args)
            return t

        def launch(local):
            k(gshape, local, *args)

        launch(tuning.local_2d(dev, "pupil_synth", k.kernel, gshape, launch, min_items=TUNE_MIN_ITEMS))
        return t
