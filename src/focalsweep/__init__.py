"""focalsweep: focal sweep imaging with multi-focal diffractive optics, on OpenCL.

Implements and extends Peng, Dun, Sun, Heide, Heidrich, "Focal Sweep Imaging with Multi-focal
Diffractive Optics" (ICCP 2018).

The notebook surface (``import focalsweep as fs``), loaded on first use (importing the package
starts no OpenCL runtime and no plotting library):

- design: :func:`tri_focal`, :func:`novem_focal`, :func:`load_design`, :func:`resolve_design`, :class:`LensDesign`,
  :class:`Focus`, :class:`Fusion`
- sweep planning (Eq. 1): :func:`plan_sweep`, :class:`SweepPlan`, :class:`SensorRange` (the sweep's sensor
  positions, validated once)
- PSF tables (Eq. 3): :func:`psf_table`, :func:`table_builder`, :func:`read_table`, :func:`write_table`, :class:`PSFTable`
- scenes and simulated captures (Eq. 2): :func:`load_scene`, :class:`Scene`, :class:`Noise`, :class:`SensorSpec`,
  :class:`SweepSpec`, :func:`simulate`
- captures: :func:`read_capture`, :func:`write_capture`
- deconvolution (Eq. 4, Eq. 5): :func:`deconvolve`, :class:`Solver`, :class:`SolverParams`, :class:`SolveReport`
- fusion-scheme search: :func:`optimize_lens`, :class:`SearchSpace`
- devices: :func:`select_device`, :func:`list_devices`
- figures: :mod:`focalsweep.plots` (functions returning matplotlib Figures)

Conventions: lengths carry their unit in the name (``_mm``, ``_m``, ``_um``, ``_nm``); images are
channel-last (``H x W x C``, float in [0, 1]) with ``channel_axis`` as in scikit-image; PSF tables
are channel-first, ``psf[channel, depth, y, x]``, the centre pixel at index ``w // 2``.
"""

from __future__ import annotations

import importlib
import os as _os
import sys as _sys

__version__ = "0.1.0"

# OpenBLAS's worker threads busy-wait for 2^28 cycles (about 0.1 s) after each matrix product before
# they sleep; on a CPU OpenCL device the kernels the PSF engine launches between its host products
# then share the cores with them (measured: the gridding pass 2.3x slower on PoCL, 2 cores). OpenBLAS
# reads OPENBLAS_THREAD_TIMEOUT (2^n cycles) once, when it loads: set here to 2^10 where that can
# still apply (numpy not loaded yet) and the user has not set it. BLAS_THREAD_TIMEOUT says which
# (psf/propagate.py logs it with the PSF engine's matrix products).
if "OPENBLAS_THREAD_TIMEOUT" in _os.environ:
    BLAS_THREAD_TIMEOUT = f"OPENBLAS_THREAD_TIMEOUT={_os.environ['OPENBLAS_THREAD_TIMEOUT']} (set by the user)"
elif "numpy" in _sys.modules:
    BLAS_THREAD_TIMEOUT = ("OpenBLAS's default (numpy was imported before focalsweep: its threads busy-wait about 0.1 s after "
                           "each product, slowing the CPU device's kernels between the PSF engine's products; import focalsweep "
                           "first or set OPENBLAS_THREAD_TIMEOUT=10)")
else:
    from .config import set_for_libraries as _set_for_libraries

    _set_for_libraries("OPENBLAS_THREAD_TIMEOUT", "10", "OpenBLAS's threads sleep after 2^10 cycles, not 2^28")
    BLAS_THREAD_TIMEOUT = "OPENBLAS_THREAD_TIMEOUT=10 (set by focalsweep)"

from .renames import MovedModuleFinder as _MovedModuleFinder

if _MovedModuleFinder not in _sys.meta_path:
    _sys.meta_path.append(_MovedModuleFinder)  # after the real finders: only unknown (old) paths reach it

_EXPORTS = {
    "LensDesign": "focalsweep.optics.doe",
    "Focus": "focalsweep.optics.doe",
    "Fusion": "focalsweep.optics.fusion",
    "tri_focal": "focalsweep.optics.designs",
    "novem_focal": "focalsweep.optics.designs",
    "load_design": "focalsweep.optics.designs",
    "resolve_design": "focalsweep.optics.designs",
    "plan_sweep": "focalsweep.optics.thinlens",
    "SweepPlan": "focalsweep.optics.thinlens",
    "SensorRange": "focalsweep.sensor_range",
    "psf_table": "focalsweep.pipeline",
    "table_builder": "focalsweep.pipeline",
    "simulate": "focalsweep.pipeline",
    "PSFTable": "focalsweep.psf.table",
    "read_table": "focalsweep.psf.tablefile",
    "write_table": "focalsweep.psf.tablefile",
    "Scene": "focalsweep.scene.scene",
    "Noise": "focalsweep.scene.scene",
    "SensorSpec": "focalsweep.scene.scene",
    "SweepSpec": "focalsweep.scene.scene",
    "load_scene": "focalsweep.scene.scene",
    "read_capture": "focalsweep.io",
    "write_capture": "focalsweep.io",
    "deconvolve": "focalsweep.solve.api",
    "Solver": "focalsweep.solve.api",
    "SolverParams": "focalsweep.solve.params",
    "SolveReport": "focalsweep.solve.report",
    "optimize_lens": "focalsweep.optimize.run",
    "SearchSpace": "focalsweep.optimize.space",
    "select_device": "focalsweep.runtime.device",
    "list_devices": "focalsweep.runtime.device_list",
}
_MODULES = ("plots",)

__all__ = ["__version__", *_EXPORTS, *_MODULES]


def _measure_default():
    """Measure which OpenCL device is fastest, once per machine (the library's and the CLI's one
    rule, device.select_device): a short solve on each (focalsweep/workloads.py), recorded."""
    from .workloads import measure_default

    return measure_default()


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
    elif name in _MODULES:
        value = importlib.import_module(f"focalsweep.{name}")
    else:
        from .renames import MOVED_MODULES

        moved = MOVED_MODULES.get(f"focalsweep.{name}")
        raise AttributeError(f"module 'focalsweep' has no attribute {name!r}"
                             + (f": the module moved to {moved}" if moved else ""))
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
