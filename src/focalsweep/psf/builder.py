"""Computing PSF tables: lazily, entry by entry, with a content-addressed entry cache (so an
interrupted run resumes with every finished entry, and tables that share entries share work).
Entries carry a checksum and are keyed on a hash of the PSF code (``engine_identity``)."""

from __future__ import annotations

import functools
import json
import logging
import math
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..paths import atomic_write
from ..renames import SENSOR_RANGE, renamed
from ..sensor_range import SensorRange
from .quadrature import folds
from .table import PSFTable, check_depth, energy_warnings

log = logging.getLogger("focalsweep.psf")


@functools.lru_cache(maxsize=1)
def engine_identity() -> str:
    """Hash of the code a PSF entry depends on (psf/ and optics/ sources, propagate.cl, common.h),
    so that entries cached by another engine are never served after a change."""
    import hashlib

    from ..paths import kernel_dir

    pkg = Path(__file__).resolve().parent.parent
    files = sorted((pkg / "psf").glob("*.py")) + sorted((pkg / "optics").glob("*.py"))
    files += [kernel_dir() / "propagate.cl", kernel_dir() / "common.h"]
    h = hashlib.sha256(f"engine-{ENGINE_VERSION}".encode())
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


ENGINE_VERSION = 2  # raise when the meaning of a cached entry changes


def _entry_key(optic_hash: str, spectrum, depth_m: float, sensor_range_mm, pitch_um: float, window_px: int, settings) -> str:
    import hashlib

    d = {
        "optic": optic_hash, "wl": list(spectrum.wavelengths_nm), "w": list(spectrum.weights), "depth": repr(float(depth_m)),
        "fine": hashlib.sha256(np.asarray([spectrum.fine_nm, spectrum.fine_weights], dtype=np.float64).tobytes()).hexdigest(),
        "sweep": list(SensorRange.of(sensor_range_mm)), "pitch": pitch_um, "window": window_px,
        "settings": settings.as_dict(), "engine": engine_identity(),
    }
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:24]


def _entry_checksum(psf: np.ndarray, outside: float, lost: float) -> str:
    import hashlib

    h = hashlib.sha256(np.ascontiguousarray(psf, dtype=np.float64).tobytes())
    h.update(repr(float(outside)).encode())
    h.update(repr(float(lost)).encode())
    return h.hexdigest()


def in_focus_range_mm(optic, spectra, depths_m) -> tuple[float, float]:
    """The sensor distances (mm) at which some depth of *depths_m* is in focus through some focus
    of *optic* at some wavelength of *spectra* (thin-lens law 1/v = 1/f - 1/u)."""
    inv_u = [0.0 if math.isinf(d) else 1e-3 / d for d in depths_m]  # 1/mm
    v = []
    for s in spectra:
        for lam in (min(s.wavelengths_nm), max(s.wavelengths_nm)):
            for f in optic.focal_lengths_mm(lam):
                v += [1.0 / (1.0 / f - iu) for iu in inv_u if 1.0 / f > iu]
    if not v:
        raise ConfigError(f"no depth of {list(depths_m)} m is farther than a focal length of {optic.name}: nothing "
                          "can be imaged; give depths beyond the focal length.")
    return min(v), max(v)


FOCUS_MARGIN = 0.10  # sensor positions this share of the focal length beyond focus are defocus studies, not mistakes


def check_sensor_images(optic, spectra, sensor_range_mm, depths_m, *, option: str = "--sensor-range-mm",
                        what: str = "the table's depths") -> None:
    """Refuse sensor positions from which no depth of the table is within FOCUS_MARGIN x f of
    focus (e.g. 0.5 mm behind a 50 mm lens: a travel length passed as a position), saying which
    sensor range would image them (*option*: the setting to change)."""
    lo, hi = in_focus_range_mm(optic, spectra, depths_m)
    d = np.asarray(SensorRange.of(sensor_range_mm))
    f_min = min(min(optic.focal_lengths_mm(lam)) for s in spectra for lam in s.wavelengths_nm)
    margin = FOCUS_MARGIN * f_min
    if d.max() < lo - margin or d.min() > hi + margin:
        given = f"{d[0]:g}" if d[0] == d[-1] else f"{d[0]:g}:{d[-1]:g}"
        raise ConfigError(
            f"a sensor at {given} mm behind {optic.name} images none of {what} "
            f"({', '.join('inf' if math.isinf(x) else f'{x:g}' for x in depths_m)} m): they come to focus at "
            f"{lo:.2f}-{hi:.2f} mm. Give sensor distances in that range (e.g. {option} {lo:.2f}:{hi:.2f}, or "
            "the 'sensor sweep' that `focalsweep plan` prints); a sweep's travel length is not a position. "
            "Nothing was computed.")


class TableBuilder:
    """Computes (channel, depth) entries on request, reading finished ones from the cache."""

    @renamed(sweep_mm=SENSOR_RANGE)
    def __init__(self, optic, *, spectra, sensor_range_mm, pitch_um: float, window_px: int, settings=None, device=None,
                 cache: bool = True, sensor: str | None = None):
        from ..paths import cache_dir
        from .engine import PSFEngine
        from .optic import as_optic
        from .settings import PSFSettings

        self.optic = as_optic(optic)
        self.spectra = list(spectra)
        self.sensor_range_mm = SensorRange.of(sensor_range_mm)  # validated here, once
        if isinstance(window_px, bool) or int(window_px) != window_px or not 1 <= int(window_px) <= 8192:
            raise ConfigError(f"the PSF window must be a whole number of pixels in 1-8192, got {window_px!r}.")
        if not (isinstance(pitch_um, (int, float, np.floating)) and math.isfinite(pitch_um) and pitch_um > 0):
            raise ConfigError(f"the pixel pitch must be finite and > 0 um, got {pitch_um!r}.")
        self.pitch_um = float(pitch_um)
        self.window_px = int(window_px)
        self.settings = settings or PSFSettings()
        self.engine = PSFEngine(self.optic, settings=self.settings, device=device)
        self.device = device  # the device the 2D path uses (None: chosen when first needed, or the host radial path)
        self.sensor = sensor  # the sensor's name, where known (the tables record it)
        self.cache_dir = (cache_dir() / "psf-entries") if cache else None
        self.computed = 0  # entries propagated by this builder (not read from the cache)
        self.checkpoint_s = 20.0  # minimum seconds between batch checkpoints
        self.last_stats: dict = {}
        self.damaged: list[str] = []  # cache files found damaged and recomputed

    def _key(self, c: int, depth_m: float) -> str:
        return _entry_key(self.optic.content_hash, self.spectra[c], depth_m, self.sensor_range_mm, self.pitch_um, self.window_px,
                          self.settings)

    def _cached(self, c: int, depth_m: float):
        """A cached entry, verified against its checksum; a damaged or edited one is removed (with a
        warning naming the file) and recomputed."""
        if self.cache_dir is None:
            return None
        path = self.cache_dir / f"{self._key(c, depth_m)}.npz"
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                psf, outside, lost, stored = z["psf"], float(z["outside"]), float(z["lost"]), str(z["sha256"])
            ok = stored == _entry_checksum(psf, outside, lost) and psf.shape == (self.window_px, self.window_px)
            why = "its checksum does not match its content"
        except Exception as exc:  # noqa: BLE001 - truncated zip, missing member, bad header: all mean "damaged"
            ok, why = False, f"it is unreadable ({type(exc).__name__}: {exc})"
        if not ok:
            log.warning("cached PSF entry %s is damaged (%s); it is removed and recomputed.", path, why)
            self.damaged.append(str(path))
            path.unlink(missing_ok=True)
            return None
        return psf, outside, lost

    def _store(self, c: int, depth_m: float, psf: np.ndarray, outside: float, lost: float) -> None:
        if self.cache_dir is not None:
            psf = np.asarray(psf, dtype=np.float64)
            _write_npz(self.cache_dir / f"{self._key(c, depth_m)}.npz", psf=psf, outside=outside, lost=lost,
                       sha256=_entry_checksum(psf, outside, lost))

    def entry(self, channel_index: int, depth_m: float):
        """(psf (M, M), energy_outside, energy_lost, source) for one channel and depth."""
        depth_m = check_depth(depth_m)
        hit = self._cached(channel_index, depth_m)
        if hit is not None:
            return (*hit, "cache")
        e = self.engine.entry(self.spectra[channel_index], depth_m, self.sensor_range_mm, pitch_um=self.pitch_um,
                              window_px=self.window_px)
        self.computed += 1
        self._store(channel_index, depth_m, e.psf, e.energy_outside, e.energy_lost)
        return e.psf, e.energy_outside, e.energy_lost, "computed"

    def _batch(self, chans: list[int], depths: list[float], progress) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Missing entries in one shared-propagation run, checkpointed after every wavelength
        (cache_dir()/psf-batches), so an interrupted run resumes where it stopped."""
        import hashlib
        import time

        spectra = [self.spectra[c] for c in chans]
        ckpt = None
        resume = None
        if self.cache_dir is not None:
            bkey = hashlib.sha256(json.dumps([self._key(c, d) for c in chans for d in depths]).encode()).hexdigest()[:24]
            ckpt = self.cache_dir.parent / "psf-batches" / f"{bkey}.npz"
            if ckpt.is_file():
                try:
                    with np.load(ckpt) as z:
                        resume = (int(z["done"]), z["acc"].copy())
                except (OSError, ValueError, KeyError):
                    resume = None  # unreadable checkpoint: start over (it is rewritten atomically)
        last = [time.monotonic()]

        def save(done, acc):
            if ckpt is None or time.monotonic() - last[0] < self.checkpoint_s:
                return
            _write_npz(ckpt, done=done, acc=acc)
            last[0] = time.monotonic()

        fwd = None
        if progress:
            def fwd(n, tot, info):
                progress(n, tot, {**info, "label": f"{''.join(s.channel for s in spectra)}: {info['lambda_nm']:.0f} nm",
                                  "channels": [s.channel for s in spectra]})
        psf, outside, stats = self.engine.entries(spectra, depths, self.sensor_range_mm, pitch_um=self.pitch_um,
                                                   window_px=self.window_px, progress=fwd, resume=resume, checkpoint=save)
        lost = stats.pop("energy_lost")
        self.last_stats = stats
        self.store_batch(chans, depths, psf, outside, lost)
        if ckpt is not None:
            ckpt.unlink(missing_ok=True)
        return psf, outside, lost

    def store_batch(self, chans: list[int], depths: list[float], psf, outside, lost) -> None:
        """Cache every entry of a batch (channels *chans* x *depths*)."""
        for ci, c in enumerate(chans):
            for k, d in enumerate(depths):
                self._store(c, d, psf[ci, k], float(outside[ci, k]), float(lost[ci, k]))

    def missed_sensor(self, depths_m, outside, lost):
        """(energy_lost (C, D), how it was found): for a diffractive lens the light that misses the
        sensor by the order model (optics.orders.missed_light: beyond the sensor's diagonal, a
        physical figure independent of the preset's sampling), at most the light outside the
        window; else the propagation's (the light no window holds)."""
        design = getattr(self.optic, "design", None)
        if design is None:
            return lost, "propagation: the light no window holds"
        from ..optics.orders import missed_light
        from ..optics.sensor import DEFAULT_SENSOR, SENSORS, diagonal_at_pitch_mm

        name = self.sensor if self.sensor in SENSORS else DEFAULT_SENSOR
        half = diagonal_at_pitch_mm(self.pitch_um, name)
        phys = np.array([[missed_light(design, sp.wavelengths_nm, sp.weights, d, self.sensor_range_mm, half_mm=half)
                          for d in depths_m] for sp in self.spectra])
        return np.minimum(phys, outside), (f"orders: the light beyond {half:.2f} mm of the axis "
                                           f"(the {name} sensor's diagonal at {self.pitch_um:g} um)")

    def table(self, depths_m, *, progress=None, batch=None) -> PSFTable:
        """Every (channel, depth) entry: cached ones read, the rest computed, in one shared batch
        where the engine shares propagations, else entry by entry. ``batch(chans, depths, progress)``
        computes the shared batch instead of this process (focalsweep.batch.cluster.psf_batch_on)."""
        depths_m = [check_depth(d, "a table depth") for d in depths_m]
        if len(set(depths_m)) != len(depths_m) or not depths_m:
            raise ConfigError(f"table depths {depths_m} must be distinct and at least one.")
        check_sensor_images(self.optic, self.spectra, self.sensor_range_mm, depths_m)
        C, D = len(self.spectra), len(depths_m)
        psf = np.zeros((C, D, self.window_px, self.window_px))
        outside = np.zeros((C, D))
        lost = np.zeros((C, D))
        missing = []
        for c in range(C):
            for k, dm in enumerate(depths_m):
                hit = self._cached(c, dm)
                if hit is None:
                    missing.append((c, k))
                else:
                    psf[c, k], outside[c, k], lost[c, k] = hit
        if missing and self.engine.shares(self.sensor_range_mm):
            chans = sorted({c for c, _ in missing})
            ks = sorted({k for _, k in missing})
            p, o, lo = (batch or self._batch)(chans, [depths_m[k] for k in ks], progress)  # every channel in one batch
            self.computed += len(missing)  # (the batch's rectangle may redo a cached one)
            for ci, c in enumerate(chans):
                psf[c, ks], outside[c, ks], lost[c, ks] = p[ci], o[ci], lo[ci]
        else:
            n = C * D - len(missing)
            for c, k in missing:
                psf[c, k], outside[c, k], lost[c, k], src = self.entry(c, depths_m[k])
                n += 1
                if progress:
                    dm = depths_m[k]
                    progress(n, C * D, {"channel": self.spectra[c].channel, "depth_m": dm, "source": src,
                                        "label": f"{self.spectra[c].channel} @ {dm:.2f} m"})
        lost, lost_model = self.missed_sensor(depths_m, outside, lost)
        attrs = {
            "optic": self.optic.name, "optic_hash": self.optic.content_hash, "pitch_um": self.pitch_um,
            "window_px": self.window_px, "sensor_range_mm": list(self.sensor_range_mm),
            "method": self.engine.method, "settings": self.settings.as_dict(),
            "spectra": [{"channel": s.channel, "wavelengths_nm": s.wavelengths_nm, "weights": s.weights,
                         "fine_nm": [min(s.fine_nm), max(s.fine_nm), len(s.fine_nm)] if s.continuous else []}
                        for s in self.spectra],
            "spectrum_folded": bool(self.engine.shares(self.sensor_range_mm) and folds(self.spectra, self.settings, self.optic)),
            "energy_outside": outside.tolist(),
            "energy_lost": lost.tolist(),
            "energy_lost_model": lost_model,
        }
        attrs["energy_warnings"] = energy_warnings(attrs["spectra"], outside, lost, self.window_px)
        for w in attrs["energy_warnings"]:
            log.warning("PSF table: %s", w, extra={"note": "energy"})
        from .. import __version__

        attrs["code_version"] = __version__
        attrs.update(optic_provenance(self.optic))
        from .solver_defaults import tuned_for

        tuned = tuned_for(self.optic.content_hash) if C > 1 else None  # the cross-channel settings of a tuned lens
        if tuned:
            attrs["solver_defaults"] = tuned
        return PSFTable(psf, np.asarray(depths_m, dtype=np.float64), "".join(s.channel for s in self.spectra), attrs)


def optic_provenance(optic) -> dict:
    """What a table records of its optic: the design as TOML (loadable by every command) for a
    diffractive lens, the focal length and aperture for the ideal one."""
    if hasattr(optic, "design"):
        from ..optics.designs import design_to_toml

        return {"design_toml": design_to_toml(optic.design)}
    return {"optic_params": {k: getattr(optic, k) for k in ("focal_length_mm", "aperture_diameter_mm")}}


def _write_npz(path: Path, **arrays) -> None:
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    with atomic_write(path, "wb") as fh:
        fh.write(buf.getvalue())
