"""Cameras behind one small interface, for the sweep runner and PSF calibration.

``Camera``: ``configure(exposure_ms, trigger)`` (trigger "software" or "hardware" = the stage's
position trigger), ``trigger()`` (a software trigger; returns the host time it was sent),
``fetch(record)`` (the frame of the last exposure; ``record`` is the runner's log of that
exposure: window, trajectory), ``describe()`` (what the camera reports of itself: model, pixel
format, CFA, trigger mode, exposure, read back, never assumed) and ``close()``.

- ``SimulatedCamera`` renders a scene through the optics along the logged trajectory of the
  sensor: the PSF at each sampled sensor distance, shifted laterally when the stage axis is
  tilted, weighted by the time spent there; then the Bayer mosaic, shot and read noise, hot
  pixels, 12-bit counts.
- ``AravisCamera``: GenICam cameras (USB3 Vision, GigE Vision: the paper's GS3) through Aravis
  (PyGObject); tests use Aravis's fake camera ``Fake_1``.
- ``FileCamera``: captures made elsewhere: TIFF / NPY, or raw + JSON sidecar (width, height,
  dtype), one per trigger, in name order.

``open_camera(spec)`` parses ``sim[:SCENE]``, ``aravis:NAME`` and ``files:DIR``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError, FocalSweepError

# GenICam pixel formats name the 2x2 pattern from the first pixel: BayerRG8 is R G / G B. (OpenCV
# names the same data "BayerBG": its codes count from the second row and column, hence the classic
# red/blue swap when BayerRG8 frames go through cv2.COLOR_BayerRG2RGB.)
GENICAM_CFA = {"BayerRG": "RGGB", "BayerBG": "BGGR", "BayerGR": "GRBG", "BayerGB": "GBRG"}


def cfa_of_pixel_format(fmt: str) -> str | None:
    for prefix, pattern in GENICAM_CFA.items():
        if fmt.startswith(prefix):
            return pattern
    return None


class CameraError(FocalSweepError):
    pass


@dataclass
class Frame:
    image: np.ndarray  # raw counts: uint8 / uint16, H x W (a mosaic when meta["cfa"])
    meta: dict = field(default_factory=dict)


class Camera:
    name = "camera"
    hardware_trigger = False  # can it start an exposure on an external trigger line?
    trigger_wired = False  # is that line known to be wired to the stage's trigger output? (gating auto uses it)

    def configure(self, exposure_ms: float, trigger: str) -> dict:
        raise NotImplementedError

    def trigger(self) -> float:
        raise NotImplementedError

    def fetch(self, record: dict, timeout_s: float = 5.0) -> Frame:
        raise NotImplementedError

    def describe(self) -> dict:
        return {"camera": self.name}

    def close(self) -> None:
        pass


# ------------------------------------------------------------------------------------------------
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
                 window_px: int = 32, full_well: float = 4000.0, read_noise: float = 2.0, black_level: int = 64,
                 bits: int = 12, hot_pixels: int = 5, samples: int = 9, edges=None, seed: int = 0, settings=None,
                 point_level: float = 0.8):
        from ..psf.optic import as_optic

        self.optic = as_optic(optic)
        self.scene = scene
        self.depth_m = float(depth_m)
        self.d0, self.x0, self.direction = float(sensor_mm_at_start), float(stage_mm_at_start), int(direction)
        self.tilt = math.radians(tilt_deg)
        self.pitch_um, self.cfa, self.window_px = float(pitch_um), cfa, int(window_px)
        self.full_well, self.read_noise, self.black, self.bits = full_well, read_noise, int(black_level), int(bits)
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
        self._psf_cache: dict = {}
        self.exposure_ms = None
        self.mode = None
        self._trig: float | None = None
        self.frame_id = 0

    def configure(self, exposure_ms: float, trigger: str) -> dict:
        if trigger == "hardware" and not self.hardware_trigger:
            raise CameraError("the simulated camera has no trigger line here; use software triggering.")
        self.exposure_ms, self.mode = float(exposure_ms), trigger
        self._n_edges = len(self.edges()) if self.edges else 0
        return self.describe()

    def describe(self) -> dict:
        return {"camera": "sim", "model": "focalsweep simulated camera", "pixel_format": "BayerRG16" if self.cfa else "Mono16",
                "cfa": self.cfa, "trigger": self.mode, "exposure_ms": self.exposure_ms, "bits": self.bits,
                "black_level": self.black, "width": self.shape[1], "height": self.shape[0], "tilt_deg": math.degrees(self.tilt),
                "lens": self.optic.name, "depth_m": self.depth_m, "light": self.light}

    def trigger(self) -> float:
        self._trig = time.monotonic()
        return self._trig

    def _psf(self, d_mm: float) -> np.ndarray:
        key = round(d_mm, 5)
        if key not in self._psf_cache:
            self._psf_cache[key] = np.stack([
                self.engine.entry(sp, self.depth_m, d_mm, pitch_um=self.pitch_um, window_px=self.window_px).psf
                for sp in self.spectra])
        return self._psf_cache[key]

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

        from ..optics.sensor import mosaic
        from ..scene.render import blur

        t0 = self.exposure_start(timeout_s)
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
        psf = acc / acc.sum(axis=(-2, -1), keepdims=True)
        H, W = self.shape
        if not self.light:
            img = np.zeros((H, W, psf.shape[0]))
        elif isinstance(self.scene, str):  # a point source: the PSF itself, centred
            img = np.zeros((H, W, psf.shape[0]))
            h, w = psf.shape[-2:]
            y0, x0 = H // 2 - h // 2, W // 2 - w // 2
            img[y0:y0 + h, x0:x0 + w] = np.moveaxis(psf, 0, -1) / psf.max() * self.point_level
        else:
            scene = np.asarray(self.scene, dtype=np.float64)
            img = blur(scene if self.cfa else scene.mean(axis=-1), psf if self.cfa else psf[1 if len(psf) > 1 else 0])
        raw = mosaic(img, self.cfa) if self.cfa else (img if img.ndim == 2 else img[..., 0])
        electrons = self.rng.poisson(np.clip(raw, 0, None) * self.full_well) + self.read_noise * self.rng.standard_normal(raw.shape)
        top = 2**self.bits - 1
        counts = electrons / self.full_well * (top - self.black) + self.black
        counts[self.hot] = top  # hot pixels: fixed sites, saturated
        counts = np.clip(np.round(counts), 0, top).astype(np.uint16)
        self.frame_id += 1
        self._trig = None
        meta = {**self.describe(), "frame_id": self.frame_id, "timestamp_s": t0, "white_level": top,
                "exposure_start_s": t0, "sensor_mm_sampled": [float(self.d0 + t) for t in travel]}
        return Frame(counts, meta)


# ------------------------------------------------------------------------------------------------
ARAVIS_HELP = ("Aravis is not available: on Debian/Ubuntu `apt-get install gir1.2-aravis-0.8 aravis-tools "
               "libgirepository1.0-dev libcairo2-dev` and `pip install 'PyGObject<3.51'` in this environment.")


def aravis():
    try:
        import gi

        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ImportError, ValueError) as exc:
        raise CameraError(f"{ARAVIS_HELP} ({exc})") from None
    return Aravis


def list_aravis(fake: bool = True) -> list[str]:
    A = aravis()
    if fake:
        A.enable_interface("Fake")
    A.update_device_list()
    return [A.get_device_id(i) for i in range(A.get_n_devices())]


class AravisCamera(Camera):
    """A GenICam camera through Aravis; settings are read back from the camera into the metadata."""

    def __init__(self, name: str, pixel_format: str | None = None):
        A = aravis()
        self.pixel_format = pixel_format
        self.A = A
        if name.startswith("Fake"):
            A.enable_interface("Fake")
        try:
            self.cam = A.Camera.new(name)
        except Exception as exc:  # GLib.Error
            raise CameraError(f"no camera {name!r} through Aravis ({exc}); `arv-tool-0.8` lists the cameras.") from None
        self.name = f"aravis:{name}"
        self.stream = None
        self.mode = None
        self.hardware_trigger = True  # Line0; whether it is wired to the stage is the user's to say (--gating trigger)
        self._sent = None

    def configure(self, exposure_ms: float, trigger: str) -> dict:
        cam = self.cam
        if self.stream is not None:
            cam.stop_acquisition()
        if self.pixel_format:
            avail = list(cam.dup_available_pixel_formats_as_strings())
            if self.pixel_format not in avail:
                raise CameraError(f"{self.name} has no pixel format {self.pixel_format!r}; it offers {', '.join(avail)}.")
            cam.set_pixel_format_from_string(self.pixel_format)
        cam.set_exposure_time(float(exposure_ms) * 1e3)
        if trigger == "software":
            cam.set_trigger("Software")
        elif trigger == "hardware":
            cam.set_trigger("Line0")  # the stage's trigger output wired to the camera's input line
        else:
            raise ConfigError(f"trigger must be software or hardware, got {trigger!r}.")
        self.mode = trigger
        if self.stream is None:
            self.stream = cam.create_stream(None, None)
            payload = cam.get_payload()
            for _ in range(4):
                self.stream.push_buffer(self.A.Buffer.new_allocate(payload))
        else:  # frames left from an earlier exposure are not this one's
            while (b := self.stream.try_pop_buffer()) is not None:
                self.stream.push_buffer(b)
        cam.start_acquisition()
        return self.describe()

    def describe(self) -> dict:
        cam = self.cam
        fmt = cam.get_pixel_format_as_string()
        x, y, w, h = cam.get_region()
        return {"camera": self.name, "vendor": cam.get_vendor_name(), "model": cam.get_model_name(),
                "serial": cam.get_device_serial_number(), "pixel_format": fmt, "cfa": cfa_of_pixel_format(fmt),
                "exposure_ms": cam.get_exposure_time() / 1e3, "trigger": self.mode, "width": w, "height": h,
                "offset": [x, y], "trigger_source": cam.get_trigger_source() if self.mode else None}

    def trigger(self) -> float:
        self._sent = time.monotonic()
        self.cam.software_trigger()
        return self._sent

    def fetch(self, record: dict, timeout_s: float = 5.0) -> Frame:
        buf = self.stream.timeout_pop_buffer(int(timeout_s * 1e6))
        if buf is None:
            raise CameraError(f"{self.name}: no frame within {timeout_s} s (trigger not received?).")
        try:
            if buf.get_status() != self.A.BufferStatus.SUCCESS:
                raise CameraError(f"{self.name}: frame incomplete ({buf.get_status().value_nick}).")
            fmt = self.cam.get_pixel_format_as_string()
            data = bytes(buf.get_data())
            w, h = buf.get_image_width(), buf.get_image_height()
            dtype = np.uint16 if ("16" in fmt or "12" in fmt or "10" in fmt) else np.uint8
            img = np.frombuffer(data, dtype=dtype)[: w * h].reshape(h, w).copy()
            bits = 8 if dtype is np.uint8 else 16
            meta = {**self.describe(), "frame_id": int(buf.get_frame_id()), "timestamp_camera_ns": int(buf.get_timestamp()),
                    "timestamp_system_ns": int(buf.get_system_timestamp()), "white_level": 2**bits - 1, "black_level": 0,
                    "software_trigger_s": self._sent}
        finally:
            self.stream.push_buffer(buf)
        return Frame(img, meta)

    def close(self) -> None:
        try:
            self.cam.stop_acquisition()
        except Exception:  # noqa: BLE001 - closing must not raise over a camera already gone
            pass


# ------------------------------------------------------------------------------------------------
class FileCamera(Camera):
    """Frames from a folder, one per trigger: .tif/.tiff/.npy, or .raw with a JSON sidecar giving
    width, height and dtype (and, as for any frame, cfa, black_level, white_level)."""

    SUFFIXES = (".tif", ".tiff", ".npy", ".raw")

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise CameraError(f"files camera: {self.folder} is not a folder of frames.")
        self.files = sorted(f for f in self.folder.iterdir() if f.suffix.lower() in self.SUFFIXES and not f.name.startswith("."))
        if not self.files:
            raise CameraError(f"files camera: no frames ({', '.join(self.SUFFIXES)}) in {self.folder}.")
        self.name = f"files:{self.folder}"
        self.k = 0
        self.mode = None
        self.exposure_ms = None
        self._trig = None

    def configure(self, exposure_ms: float, trigger: str) -> dict:
        self.exposure_ms, self.mode = exposure_ms, trigger
        return self.describe()

    def describe(self) -> dict:
        return {"camera": self.name, "frames": len(self.files), "trigger": self.mode, "exposure_ms": self.exposure_ms}

    def trigger(self) -> float:
        self._trig = time.monotonic()
        return self._trig

    def fetch(self, record: dict, timeout_s: float = 5.0) -> Frame:
        if self.k >= len(self.files):
            raise CameraError(f"files camera: all {len(self.files)} frames in {self.folder} are used.")
        path = self.files[self.k]
        self.k += 1
        return Frame(*read_frame_file(path))


def read_frame_file(path: Path) -> tuple[np.ndarray, dict]:
    """Raw counts and sidecar of one frame file (the capture reader of io.py, plus headerless .raw)."""
    from ..io import read_image_array, read_sidecar

    side = path.with_suffix(".json")
    try:
        meta = read_sidecar(path)
        if path.suffix.lower() == ".raw":
            try:
                w, h, dt = int(meta["width"]), int(meta["height"]), np.dtype(meta.get("dtype", "uint16"))
            except (KeyError, TypeError, ValueError):
                raise CameraError(f"{path}: a raw frame needs {side.name} with width, height and dtype.") from None
            data = np.fromfile(path, dtype=dt)
            if data.size != w * h:
                raise CameraError(f"{path}: {data.size} values, but {side.name} says {w} x {h}; the file is truncated or the size wrong.")
            img = data.reshape(h, w)
        else:
            img = read_image_array(path)
    except ConfigError as exc:
        raise CameraError(str(exc)) from None
    return np.asarray(img), {**meta, "source_file": str(path)}


# ------------------------------------------------------------------------------------------------
def open_camera(spec: str, **sim_kw) -> Camera:
    """``sim`` / ``sim:point`` / ``sim:skimage:NAME`` / ``sim:IMAGE``, ``aravis:NAME[@PIXELFORMAT]``, ``files:DIR``."""
    kind, _, arg = spec.partition(":")
    if kind == "sim":
        scene = arg or "point"
        if scene != "point":
            from ..scene.scene import load_image

            scene = load_image(scene, ".", rows=sim_kw.pop("scene_rows", 96))
        else:
            sim_kw.pop("scene_rows", None)
        return SimulatedCamera(scene, **sim_kw)
    if kind == "aravis":
        if not arg:
            raise ConfigError("aravis:NAME needs the camera's name (e.g. aravis:Fake_1; `arv-tool-0.8` lists them).")
        name, _, fmt = arg.partition("@")
        return AravisCamera(name, fmt or None)
    if kind == "files":
        return FileCamera(arg)
    raise ConfigError(f"unknown camera {spec!r}; use sim[:SCENE], aravis:NAME or files:DIR.")
