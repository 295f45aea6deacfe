"""What a simulation runs for a scene, and nothing more (the users' "simulate only the effects a
scene calls for"): ``make_plan`` lists the stages a :class:`~focalsweep.scene.scene.Scene` asks for
(``focalsweep simulate --explain`` prints them), ``depth_bins`` splits a depth map evenly in 1/u."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from .scene import Scene, lens_name


@dataclass
class Plan:
    stages: list[tuple[str, str]]
    depths_m: list[float]  # PSF entries needed, per channel
    channels: str
    noise: bool
    mosaic: bool
    quantize: bool
    shift: bool

    @property
    def psf_entries(self) -> list[tuple[str, float]]:
        return [(c, d) for c in self.channels for d in self.depths_m]

    def explain(self) -> str:
        return "\n".join(f"{i + 1}. {name}: {detail}" for i, (name, detail) in enumerate(self.stages))


def depth_bins(depth_map: np.ndarray, n: int) -> tuple[list[float], np.ndarray]:
    """Bin a depth map (metres) into n depths evenly spaced in 1/u; returns (depths, labels)."""
    inv = 1.0 / np.asarray(depth_map, dtype=np.float64)
    lo, hi = inv.min(), inv.max()
    if hi - lo < 1e-12 or n == 1:
        return [float(1 / np.mean(inv))], np.zeros(depth_map.shape, int)
    centres = np.linspace(lo, hi, n)
    labels = np.argmin(np.abs(inv[..., None] - centres), axis=-1)
    used = sorted(set(labels.ravel().tolist()))
    remap = {k: i for i, k in enumerate(used)}
    return [float(1 / centres[k]) if centres[k] > 0 else math.inf for k in used], np.vectorize(remap.get)(labels)


def make_plan(scene: Scene, depth_map: np.ndarray | None = None, cached=lambda c, d: False) -> Plan:
    chans = "rgb" if scene.channels == "rgb" else "g"
    if scene.depth_m is not None:
        depths = [float(scene.depth_m)]
        how = f"one distance, {scene.depth_m:g} m"
    elif scene.layers:
        depths = sorted({float(layer.depth_m) for layer in scene.layers}, reverse=True)
        how = f"{len(scene.layers)} layers, composited back to front with occlusion"
    else:
        if depth_map is None:
            raise ConfigError("the scene names a depth map; load it (np.load) and pass it to make_plan.")
        depths, _ = depth_bins(depth_map, scene.depth_bins)
        how = f"depth map binned into {len(depths)} depth(s), even in 1/u"
    todo = [(c, d) for c in chans for d in depths if not cached(c, d)]
    images = (", ".join(f"{layer.image}" + (f" (alpha {layer.alpha})" if layer.alpha else "") for layer in scene.layers)
              if scene.layers else f"{scene.image}")  # a layered scene renders its layers' images, not `image`
    stages = [("load", images + (f" resized to {scene.rows} rows" if scene.rows else "") + f", {scene.channels}"),
              ("depths", how + ": " + ", ".join(f"{d:g} m" for d in depths))]
    stages.append(("PSFs", f"{len(chans) * len(depths)} entries ({len(chans)} channel(s) x {len(depths)} depth(s)) of "
                           f"{lens_name(scene.lens)}, {scene.spectrum}, {scene.accuracy} preset; {len(todo)} to propagate, "
                           f"{len(chans) * len(depths) - len(todo)} already available"))
    shift = any(abs(s) > 0 for s in scene.sweep.tilt_shift_px)
    if shift:
        stages.append(("sweep shift", f"PSFs smeared along {tuple(scene.sweep.tilt_shift_px)} px (tilted sweep axis)"))
    if scene.halo_window_px and scene.halo_window_px > scene.window_px:
        stages.append(("halo", f"the light beyond the {scene.window_px} px core in a {scene.halo_window_px} px window"))
    elif scene.halo == "sensor":
        stages.append(("halo", f"the light beyond the {scene.window_px} px core: radial lenses out to the "
                               f"{scene.sensor.name} sensor's diagonal (coarse), 2D lenses in a 256 px window"))
    stages.append(("blur", "b_c = K_c i_c per channel (Eq. 2), linear convolution"))
    if scene.noise.kind != "none":
        n = scene.noise
        if n.kind == "gaussian":
            detail = f"Gaussian sigma {n.sigma}"
        else:
            detail = f"Poisson, full well {n.full_well_e:g} e-, read noise {n.read_noise_e:g} e-"
        stages.append(("noise", detail + f", seed {n.seed}"))
    if scene.sensor.saturation < 1.0 or scene.sensor.bit_depth:
        stages.append(("saturation", f"clip at {scene.sensor.saturation:g}"))
    if scene.flat_field:
        stages.append(("flat field", "each channel's gain 1 / (the light its kernels hold), after the noise"))
    if scene.sensor.cfa:
        stages.append(("mosaic", f"{scene.sensor.cfa} Bayer mosaic"))
    if scene.sensor.bit_depth:
        stages.append(("quantize", f"{scene.sensor.bit_depth} bit, black level {scene.sensor.black_level}"))
    stages.append(("write", "capture: " + ("16-bit TIFF" if scene.sensor.bit_depth else "float32 TIFF") + " + JSON metadata"))
    return Plan(stages, depths, chans, scene.noise.kind != "none", bool(scene.sensor.cfa), bool(scene.sensor.bit_depth), shift)
