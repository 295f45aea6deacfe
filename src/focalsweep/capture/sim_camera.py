"""The simulated camera of the capture layer: a scene rendered through the optics along the
logged trajectory of the sensor.

The PSF at each sampled sensor distance, shifted laterally when the stage axis is tilted, weighted
by the time spent there, and, for a diffractive lens, every diffraction order's light beyond that
window where it lands on the sensor (the render's coarse halo, scene.kernels.order_light_kernels,
over the sensor distances the exposure covered); then the Bayer mosaic and the sensor model the
scene simulator uses (``sensor_noise``: shot and read noise, counts), plus hot pixels. It stands
in for a bench camera behind the capture layer's ``Camera`` interface (``capture/camera.py``).
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..errors import ConfigError
from ..optics.sensor import mosaic
from ..scene.render import CoarseHaloKernels, absolute_kernels, blur, select_channels
from ..scene.sensor_noise import shot_and_read_noise, to_counts
from .camera import Camera, CameraError, Frame

MAX_TILT_DEG = 20.0  # beyond it the image walks off the frame during a sweep: a typo, not a misalignment


class SimulatedCamera(Camera):
    """Renders ``scene`` (H x W x 3 in [0, 1], or "point") at ``depth_m`` through ``optic``.

    The sensor sits ``sensor_mm_at_start`` behind the lens when the stage is at ``stage_mm_at_start``
    and moves with the stage (``direction`` +1 / -1). ``tilt_deg``: angle between the stage axis and
    the optical axis; the image then shifts laterally by tan(tilt) x the travel. ``edges``: a
    callable returning the position trigger's (clock time, position) edges (the simulator's), which
    makes the camera hardware-triggered.
    """

    name = "sim"

    def __init__(self, scene, *, optic, depth_m: float, sensor_mm_at_start: float, stage_mm_at_start: float,
                 direction: int = 1, tilt_deg: float = 0.0, pitch_um: float = 6.45, cfa: str | None = "RGGB",
                 window_px: int = 32, full_well: float = 4000.0, read_noise: float = 2.0, black_level: int | None = None,
                 pixel_format: str | None = None, hot_pixels: int = 5, samples: int = 9, edges=None, seed: int = 0, settings=None,
                 point_level: float = 0.8):
        from ..psf.optic import as_optic

        self.optic = as_optic(optic)
        self.scene = scene
        self.depth_m = float(depth_m)
        self.d0, self.x0, self.direction = float(sensor_mm_at_start), float(stage_mm_at_start), int(direction)
        if not (math.isfinite(tilt_deg) and abs(tilt_deg) <= MAX_TILT_DEG):
            raise ConfigError(f"--tilt-deg {tilt_deg}: the simulated camera models a stage axis misaligned by at most "
                              f"{MAX_TILT_DEG:g} degrees from the optical axis (a misalignment, not a side view).")
        self.tilt = math.radians(tilt_deg)
        from .pfnc import pixel_format as pfnc_format

        # frames leave the camera as the bytes of a GenICam pixel format and are decoded as a real
        # camera's are (capture/pfnc.py); the format names the CFA and the bit depth
        self.pf = pfnc_format(pixel_format or ("BayerRG12" if cfa else "Mono12"))
        cfa = self.pf.cfa
        self.pitch_um, self.cfa, self.window_px = float(pitch_um), cfa, int(window_px)
        self.bits = self.pf.bits
        black = round(64 * self.pf.white_level / 4095) if black_level is None else int(black_level)  # 64 of 12 bits
        self.full_well, self.read_noise, self.black = full_well, read_noise, black
        self.samples = int(samples)
        self.edges = edges
        self.hardware_trigger = self.trigger_wired = edges is not None
        self.rng = np.random.default_rng(seed)
        self.point_level = float(point_level)
        self.light = True  # False: the source / scene is off (dark frames)
        self.shape = (96, 128) if isinstance(scene, str) else tuple(np.shape(scene)[:2])
        hp = np.random.default_rng(seed + 1)
        self.hot = (hp.integers(0, self.shape[0], hot_pixels), hp.integers(0, self.shape[1], hot_pixels))
        from ..psf.engine import PSFEngine
        from ..psf.settings import preset

        self.engine = PSFEngine(self.optic, settings=settings or preset("fast", sweep_samples=1))
        from ..psf.spectrum import channel_spectra

        self.spectra = channel_spectra("rgb" if cfa else "g", "narrowband", self.engine.settings.wavelength_samples)
        from ..psf.builder import check_sensor_images

        check_sensor_images(self.optic, self.spectra, (self.d0,), [self.depth_m], option="--sensor-mm",
                            what="the point's depth" if isinstance(scene, str) else "the scene's depth")
        self._psf_cache: dict = {}
        self.exposure_ms: float | None = None
        self.mode: str | None = None
        self._trig: float | None = None
        self.frame_id = 0

    def configure(self, exposure_ms: float, trigger: str) -> dict:
        if trigger == "hardware" and not self.hardware_trigger:
            raise CameraError("the simulated camera has no trigger line here; use software triggering.")
        self.exposure_ms, self.mode = float(exposure_ms), trigger
        self._n_edges = len(self.edges()) if self.edges else 0
        return self.describe()

    def describe(self) -> dict:
        return {"camera": "sim", "model": "focalsweep simulated camera", "pixel_format": self.pf.name,
                "cfa": self.cfa, "trigger": self.mode, "exposure_ms": self.exposure_ms, "bits": self.bits,
                "black_level": self.black, "pixel_pitch_um": self.pitch_um,
                "width": self.shape[1], "height": self.shape[0], "tilt_deg": math.degrees(self.tilt),
                "lens": self.optic.name, "lens_hash": getattr(self.optic, "content_hash", None),  # reconstruct checks it
                "depth_m": self.depth_m, "light": self.light}

    def trigger(self) -> float:
        self._trig = time.monotonic()
        return self._trig

    def _psf(self, d_mm: float) -> np.ndarray:
        """The kernels at one sensor distance, in fractions of the light entering the aperture."""
        key = round(d_mm, 5)
        if key not in self._psf_cache:
            es = [self.engine.entry(sp, self.depth_m, d_mm, pitch_um=self.pitch_um, window_px=self.window_px)
                  for sp in self.spectra]
            self._psf_cache[key] = absolute_kernels(np.stack([e.psf for e in es]), [e.energy_outside for e in es])
        return self._psf_cache[key]

    def _with_orders(self, core: np.ndarray, d_lo: float, d_hi: float):
        """The exposure's kernels, as the render's (scene.kernels.render_kernels): ``core`` (C, w, w)
        inside a wide window (the render's 96 px at the sensor pitch, which holds the design
        orders' diffraction) and, for a diffractive lens, every order's light beyond it on the
        coarse halo out to the sensor's diagonal (order_light_kernels). The wide window and the
        halo are computed once for the sensor distances d_lo..d_hi the exposure covered (to 10 um:
        they are smooth; unshifted by a tilt, whose shift over the sweep is far below their reach)."""
        design = getattr(self.optic, "design", None)
        if design is None:
            return core
        from ..scene.kernels import WINDOW_PX, order_light_kernels

        lo, hi = round(d_lo, 2), round(d_hi, 2)
        sr = (lo, hi) if hi > lo else (lo,)
        M, W = core.shape[-1], max(WINDOW_PX, core.shape[-1])
        key = ("wide", sr, W)
        if key not in self._psf_cache:
            from ..psf.engine import PSFEngine
            from ..psf.settings import preset

            eng = PSFEngine(self.optic, settings=preset("fast"))
            es = [eng.entry(sp, self.depth_m, sr if len(sr) == 2 else sr[0], pitch_um=self.pitch_um, window_px=W)
                  for sp in self.spectra]
            self._psf_cache[key] = absolute_kernels(np.stack([e.psf for e in es]), [e.energy_outside for e in es])
        kern = self._psf_cache[key].copy()
        o = W // 2 - M // 2
        kern[:, o:o + M, o:o + M] = core
        return order_light_kernels(kern, design, [(sp.wavelengths_nm, sp.weights) for sp in self.spectra], self.depth_m,
                                   sr, pitch_um=self.pitch_um, core_px=M)

    def exposure_start(self, timeout_s: float) -> float:
        if self.mode == "hardware":
            t_end = time.monotonic() + timeout_s
            while time.monotonic() < t_end:
                e = self.edges()
                if len(e) > self._n_edges:
                    return float(e[self._n_edges][0])
                time.sleep(0.002)
            raise CameraError(f"no trigger edge within {timeout_s} s: the stage never reached the trigger position.")
        if self._trig is None:
            raise CameraError("fetch before trigger: the camera was never triggered.")
        return self._trig

    def fetch(self, record: dict, timeout_s: float = 5.0) -> Frame:
        import scipy.ndimage as ndi

        t0 = self.exposure_start(timeout_s)
        if self.exposure_ms is None:
            raise CameraError("fetch before configure: the simulated camera has no exposure time.")
        T = self.exposure_ms / 1e3
        polls = record.get("polls") or []
        ts = np.array([p["t"] for p in polls])
        xs = np.array([p["pos_mm"] for p in polls])
        if len(ts) < 2:
            raise CameraError("the simulated camera needs the logged trajectory (at least two position polls).")
        tq = t0 + (np.arange(self.samples) + 0.5) / self.samples * T
        xq = np.interp(tq, ts, xs)  # the stage position during the exposure, from the log
        travel = (xq - self.x0) * self.direction
        p_mm = self.pitch_um * 1e-3
        acc = None
        for tr in travel:
            k = self._psf(self.d0 + tr)
            shift = math.tan(self.tilt) * tr / p_mm  # lateral image shift, pixels (along x)
            if shift:
                k = np.stack([ndi.shift(c, (0.0, shift), order=1, mode="constant") for c in k])
            acc = k if acc is None else acc + k
        assert acc is not None  # the exposure has samples
        core: np.ndarray = acc / len(travel)  # the time average over the exposure (equal time per sample)
        psf = self._with_orders(core, self.d0 + float(travel.min()), self.d0 + float(travel.max()))
        H, W = self.shape
        nc = core.shape[0]
        if not self.light:
            img = np.zeros((H, W, nc))
        elif isinstance(self.scene, str):  # a point source: its light on the frame, centred
            img = np.zeros((H, W, nc))
            fine = psf.fine(2 * (max(H, W) // 2) + 1) if isinstance(psf, CoarseHaloKernels) else psf
            h, w = fine.shape[-2:]
            y0, x0 = H // 2 - h // 2, W // 2 - w // 2
            ya, yb, xa, xb = max(y0, 0), min(y0 + h, H), max(x0, 0), min(x0 + w, W)
            part = fine[:, ya - y0:yb - y0, xa - x0:xb - x0]
            img[ya:yb, xa:xb] = np.moveaxis(part, 0, -1) / core.max() * self.point_level
        else:
            scene = np.asarray(self.scene, dtype=np.float64)
            one = psf if self.cfa else select_channels(psf, [1 if nc > 1 else 0])
            img = blur(scene if self.cfa else scene.mean(axis=-1, keepdims=True), one, normalize=False)
            img = img if self.cfa else img[..., 0]
        raw = mosaic(img, self.cfa) if self.cfa else (img if img.ndim == 2 else img[..., 0])
        counts = to_counts(shot_and_read_noise(raw, self.full_well, self.read_noise, self.rng), self.bits, self.black, hot=self.hot)
        from .pfnc import decode, encode

        counts = decode(encode(counts, self.pf), W, H, self.pf)  # the camera's bytes, decoded as a real camera's
        top = self.pf.white_level
        self.frame_id += 1
        self._trig = None
        meta = {**self.describe(), "frame_id": self.frame_id, "timestamp_s": t0, "white_level": top,
                "packing": self.pf.packing, "black_level_source": "camera",
                "exposure_start_s": t0, "sensor_mm_sampled": [float(self.d0 + t) for t in travel]}
        return Frame(counts, meta)
