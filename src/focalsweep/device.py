"""OpenCL device choice, precision, and program building.

A :class:`Device` value carries the context, the queue, the precision and a memo of built
programs. Nothing here keeps mutable module-level state apart from the lazily created default
returned by :func:`default_device`.

Choosing a device
    ``select_device(pattern)``: a runtime's usual name (``pocl``, ``intel``, ``oclgrind``,
    ``nvidia``, ``amd``) or a device type (``gpu``, ``cpu``; simulators excluded) matches the
    platform or type (``ALIASES``); any other pattern is a case-insensitive substring of
    ``"<platform name> : <device name>"``. A pattern that matches more than one device is an
    error listing them. ``FOCALSWEEP_DEVICE`` supplies the pattern when none is given. Without a
    pattern the default is the real device measured fastest on a short solve (device_choice.py
    keeps the record per set of devices; workloads.measure_default measures, which the command line
    does on first use; unmeasured, the preference GPU > PoCL > CPU, with a warning; a simulator
    never). Devices are never chosen by index alone: two installed PoCLs show two platforms with
    the same name, so every choice is logged with the platform version and driver version.
    Before the first platform query the runtimes of this environment are made visible to the ICD
    loader (icd.py).

Device-resident mode
    ``FOCALSWEEP_DEVICE_RESIDENT=1`` (read when a Device is made, and by ``mapped``) makes a CPU device run
    the code paths a GPU takes: FFTs on the device (reikna, VkFFT; the host backend is excluded),
    the PSF engine's matrix products in the ``cgemm`` kernel, and ``mapped`` copies buffers to and
    from the host instead of mapping them; so those paths are tested without a GPU.

Precision
    ``float32`` by default; ``float64`` needs ``cl_khr_fp64``, else :class:`PrecisionError`.
    ``FOCALSWEEP_DISABLE_FP64=1`` makes every device report no fp64 support (to test the
    fp32-only path, or to emulate a GPU without double precision).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import logging
import os
import sys
import warnings
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .errors import ConfigError, DeviceError, KernelBuildError, PrecisionError
from .paths import cache_dir, kernel_dir, kernel_path

log = logging.getLogger("focalsweep.device")

PRECISIONS = ("float32", "float64")


def _configure_pocl_cache() -> None:
    # PoCL reads POCL_CACHE_DIR when the ICD initialises, so set it before the first
    # clGetPlatformIDs. This is the compile cache that counts on PoCL.
    if "POCL_CACHE_DIR" not in os.environ:
        path = cache_dir() / "pocl"
        path.mkdir(parents=True, exist_ok=True)
        os.environ["POCL_CACHE_DIR"] = str(path)


def _cl():
    _configure_pocl_cache()
    from .icd import assemble_vendors

    assemble_vendors()
    import pyopencl as cl

    return cl


def _resident_env() -> bool:
    return os.environ.get("FOCALSWEEP_DEVICE_RESIDENT", "").strip().lower() in ("1", "true", "yes")


def _fp64_disabled() -> bool:
    return os.environ.get("FOCALSWEEP_DISABLE_FP64", "").strip().lower() in ("1", "true", "yes")


@dataclass(frozen=True)
class DeviceInfo:
    """What a user needs to identify a device (and what keys per-device caches)."""

    platform_name: str
    platform_version: str
    platform_vendor: str
    device_name: str
    device_type: str
    driver_version: str
    opencl_version: str
    compute_units: int
    global_mem_bytes: int
    max_alloc_bytes: int
    fp64: bool
    host_unified_memory: bool

    @property
    def label(self) -> str:
        return f"{self.platform_name} : {self.device_name}"

    @property
    def file_tag(self) -> str:
        """The device name as a short file-name part (bench/results/*-TAG.md)."""
        import re

        return re.sub(r"[^A-Za-z0-9]+", "-", self.device_name).strip("-").lower()[:40]

    @property
    def is_cpu(self) -> bool:
        return "CPU" in self.device_type

    @property
    def is_gpu(self) -> bool:
        return "GPU" in self.device_type

    @property
    def is_simulator(self) -> bool:
        """Oclgrind: a device simulator for checking kernels, which calls itself every device type
        (GPU included) and runs orders of magnitude slower; chosen only by name."""
        return "oclgrind" in self.platform_name.lower()

    @property
    def is_pocl(self) -> bool:
        return "portable computing language" in self.platform_name.lower() or "pocl" in (
            self.platform_version.lower()
        )

    @property
    def key(self) -> str:
        """Stable identity (not an index) used to key caches such as the FFT choice."""
        text = "|".join(
            [self.platform_name, self.platform_version, self.device_name, self.driver_version]
        )
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["label"] = self.label
        d["key"] = self.key
        return d

    @classmethod
    def from_cl(cls, dev) -> DeviceInfo:
        cl = _cl()
        plat = dev.platform
        try:
            unified = bool(dev.host_unified_memory)
        except Exception:  # removed in OpenCL 2.0+ on some drivers
            unified = dev.type & cl.device_type.CPU != 0
        return cls(
            platform_name=plat.name.strip(),
            platform_version=plat.version.strip(),
            platform_vendor=plat.vendor.strip(),
            device_name=dev.name.strip(),
            device_type=cl.device_type.to_string(dev.type),
            driver_version=dev.driver_version.strip(),
            opencl_version=dev.version.strip(),
            compute_units=int(dev.max_compute_units),
            global_mem_bytes=int(dev.global_mem_size),
            max_alloc_bytes=int(dev.max_mem_alloc_size),
            fp64=("cl_khr_fp64" in dev.extensions) and not _fp64_disabled(),
            host_unified_memory=unified,
        )


def _all_cl_devices() -> list[tuple[Any, DeviceInfo]]:
    cl = _cl()
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:  # no ICD at all
        raise DeviceError(
            f"no OpenCL platform found ({exc}); install the default CPU driver with "
            "`pip install pocl-binary-distribution` or a vendor OpenCL driver."
        ) from exc
    found = []
    for plat in platforms:
        try:
            devs = plat.get_devices()
        except cl.Error as exc:
            log.warning("platform %r lists no devices (%s); skipped", plat.name, exc)
            continue
        for dev in devs:
            found.append((dev, DeviceInfo.from_cl(dev)))
    if not found:
        raise DeviceError(
            "OpenCL platforms exist but none has a device; install "
            "`pocl-binary-distribution` (CPU) or a vendor driver."
        )
    return found


def list_devices() -> list[DeviceInfo]:
    """Every OpenCL device on every platform the ICD loader sees (PoCL, Intel's runtime and
    Oclgrind from pip are made visible to it: focalsweep/icd.py).

    Returns
    -------
    list of DeviceInfo
        Platform and device names, type, compute units, memory, fp64, ``label`` (a pattern that
        selects exactly this device).

    Examples
    --------
    What is listed depends on the machine; every entry's label selects it:

    >>> import focalsweep as fs
    >>> devices = fs.list_devices()
    >>> len(devices) >= 1, all(" : " in d.label for d in devices)
    (True, True)
    >>> info = next(d for d in devices if not d.is_simulator)
    >>> fs.select_device(info.label).info.label == info.label
    True
    >>> sorted(info.as_dict())[:4]
    ['compute_units', 'device_name', 'device_type', 'driver_version']
    """
    return [info for _, info in _all_cl_devices()]


def _rank(info: DeviceInfo) -> int:
    """Tie-breaker between devices of one name, and the order candidates are listed in."""
    if info.is_simulator:
        return 9
    if info.is_gpu:
        return 0
    if info.is_cpu and info.is_pocl:
        return 1
    if info.is_cpu:
        return 2
    return 3


def _is_intel_runtime(i: DeviceInfo) -> bool:
    return not i.is_pocl and ("intel(r) opencl" in i.platform_name.lower() or i.platform_vendor.lower().startswith("intel"))


# a runtime's usual name or a device type -> which devices it means (matched before substrings)
ALIASES = {
    "pocl": lambda i: i.is_pocl,
    "intel": _is_intel_runtime,
    "oclgrind": lambda i: i.is_simulator,
    "nvidia": lambda i: "nvidia" in i.platform_name.lower() or "nvidia" in i.platform_vendor.lower(),
    "amd": lambda i: "amd" in i.platform_name.lower() or "advanced micro devices" in i.platform_vendor.lower(),
    "gpu": lambda i: i.is_gpu and not i.is_simulator,
    "cpu": lambda i: i.is_cpu and not i.is_simulator,
}


def _listing(devices) -> str:
    return "\n  ".join(i.label for _, i in devices)


def _matches(pattern: str, devices):
    needle = pattern.strip().lower()
    if needle in ALIASES:
        return [m for m in devices if ALIASES[needle](m[1])]
    return [m for m in devices if needle in m[1].label.lower()]


def _pick(pattern: str | None):
    devices = _all_cl_devices()
    if pattern:
        matches = _matches(pattern, devices)
        if not matches:
            raise DeviceError(
                f"no OpenCL device matches {pattern!r}; the available devices are:\n  {_listing(devices)}\n"
                f"Pass a name ({', '.join(ALIASES)}) or a substring of one of these to --device or FOCALSWEEP_DEVICE."
            )
        if len({i.label for _, i in matches}) > 1:
            raise DeviceError(
                f"{pattern!r} matches {len(matches)} OpenCL devices:\n  {_listing(matches)}\n"
                "Give more of one name (or a runtime's name: pocl, intel, oclgrind, nvidia, amd) to --device or "
                "FOCALSWEEP_DEVICE."
            )
        record = None
    else:
        matches = [m for m in devices if not m[1].is_simulator]
        if not matches:
            raise DeviceError(
                "only a simulator (Oclgrind) is installed as an OpenCL device; it is used only when asked for by "
                "name (--device oclgrind). Install a real runtime: pip install pocl-binary-distribution."
            )
        record = None
        cands = _distinct(matches)
        if len(cands) > 1:
            from .device_choice import cached

            hit = cached(cands)
            measure = getattr(sys.modules.get(__package__ or ""), "_measure_default", None)
            if hit is None and measure is not None and not _measuring:  # the library measures as the CLI does, once
                _measuring.append(True)  # (a nested choice during the measurement takes the preference below)
                log.warning("%d OpenCL devices and no measurement of which is fastest yet: measuring it once for this "
                            "machine (a short solve on each; pass --device or FOCALSWEEP_DEVICE to skip)", len(cands))
                try:
                    measure()
                finally:
                    _measuring.clear()
                hit = cached(cands)
            if hit is not None:
                chosen, record = hit
                log.info("default OpenCL device: %s, measured fastest on the choice workload (%s)", chosen[1].label,
                         ", ".join(f"{k} {v:.3f} s" for k, v in record.get("seconds", {}).items()))
                matches = [m for m in matches if m[1].label == chosen[1].label]
            else:
                record = {"source": "preference (not measured yet)"}
                log.warning("%d OpenCL devices and no measurement of which is fastest yet: using %s by preference "
                            "(GPU > PoCL > other CPU); `focalsweep devices` measures it (or pass --device)",
                            len(cands), sorted(matches, key=lambda m: _rank(m[1]))[0][1].label)
    matches = sorted(matches, key=lambda m: _rank(m[1]))
    best = matches[0]
    twins = [i for _, i in matches[1:] if i.label == best[1].label]
    if twins:
        log.warning(
            "%d devices are named %r (several installs of one driver?); using the one with "
            "platform version %r, driver %r",
            len(twins) + 1,
            best[1].label,
            best[1].platform_version,
            best[1].driver_version,
        )
    _last_choice.clear()
    _last_choice.update({"pattern": pattern, "label": best[1].label, "measured": record})
    return best


_last_choice: dict = {}


def cannot_build(cl_device) -> str | None:
    """None where ``cl_device`` builds a one-line kernel, else why it cannot (and what to do):
    the check CI makes before it runs the device matrix on a runtime."""
    cl = _cl()
    prg = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", cl.CompilerWarning)
            prg = cl.Program(cl.Context([cl_device]), "__kernel void probe(__global float *x) { x[get_global_id(0)] = 1.0f; }")
            prg.build()
        return None
    except (cl.RuntimeError, cl.LogicError) as exc:
        try:
            text = prg.get_build_info(cl_device, cl.program_build_info.LOG) if prg is not None else str(exc)
        except Exception:  # noqa: BLE001 - the log is a courtesy; the failure is what is reported
            text = str(exc)
        return _build_advice(DeviceInfo.from_cl(cl_device), f"{text}\n{exc}")


def _build_advice(info: DeviceInfo, build_log: str) -> str:
    """What to do about a failed build: a runtime whose compiler does not know this CPU (PoCL 3.0
    from pip links LLVM 14, which names AMD's Zen 5 and newer CPUs 'generic' and then refuses
    that name) cannot build any kernel here, so another runtime is the way out; otherwise the
    kernel source is at fault."""
    if "unknown target CPU" in build_log:
        return (f"the compiler of {info.platform_name or 'this runtime'} does not know this CPU, so it builds no kernel "
                "here: use another OpenCL runtime (--device intel: Intel's CPU runtime, which focalsweep installs from "
                "pip on Linux x86-64; or a GPU driver).")
    return "fix the kernel source (or report it with the log below)."


def _distinct(matches):
    """One (cl_device, info) per label, the best-ranked of twins, in rank order."""
    distinct: dict = {}
    for m in sorted(matches, key=lambda m: _rank(m[1])):
        distinct.setdefault(m[1].label, m)
    return list(distinct.values())


def candidates_for_default():
    """The devices a default is chosen among: every real (non-simulator) device, one per name."""
    return _distinct([m for m in _all_cl_devices() if not m[1].is_simulator])


def last_choice() -> dict:
    """How the last ``select_device`` chose: its pattern, the device, and the measurement if any."""
    return dict(_last_choice)


class Device:
    """An OpenCL context + in-order queue on one device, at one precision."""

    def __init__(self, cl_device, *, precision: str = "float32", fast_math: bool = False):
        cl = _cl()
        if precision not in PRECISIONS:
            raise PrecisionError(
                f"precision must be one of {PRECISIONS}, not {precision!r}."
            )
        info = DeviceInfo.from_cl(cl_device)
        if precision == "float64" and not info.fp64:
            raise PrecisionError(
                f"device {info.label!r} has no double precision (cl_khr_fp64"
                + (", disabled by FOCALSWEEP_DISABLE_FP64" if _fp64_disabled() else "")
                + "); use --precision float32 or choose another device with --device."
            )
        self.cl_device = cl_device
        self.info = info
        self.precision = precision
        self.fast_math = bool(fast_math)
        self.resident = _resident_env()  # read once per device; mapped() reads the same variable
        self.context = cl.Context([cl_device])
        self.queue = cl.CommandQueue(self.context)
        self._programs: dict[tuple[str, str], Any] = {}  # (file, hash of sources and options) -> program
        self._by_name: dict[tuple, Any] = {}  # (file, kernel folder, defines) -> program
        # what other modules build once per device (FFT backends, reduction kernels), by owner:
        # declared here so no module writes into another's object
        self.memo: dict[str, dict] = {}
        self._kernels: dict[tuple[int, str], Any] = {}
        log.info("OpenCL device: %s", self.describe())

    # -- dtypes ---------------------------------------------------------------------------
    @property
    def real_dtype(self) -> np.dtype:
        return np.dtype(np.float64 if self.precision == "float64" else np.float32)

    @property
    def complex_dtype(self) -> np.dtype:
        return np.dtype(np.complex128 if self.precision == "float64" else np.complex64)

    def describe(self) -> str:
        i = self.info
        return (
            f"{i.device_name} [{i.device_type}] on {i.platform_name} ({i.platform_version}), "
            f"{i.compute_units} CU, {i.global_mem_bytes / 2**30:.1f} GiB, precision "
            f"{self.precision}{', fast-relaxed-math' if self.fast_math else ''}"
            f"{', device-resident (GPU code paths)' if self.resident else ''}"
        )

    # -- programs -------------------------------------------------------------------------
    def build_options(self, defines: dict[str, Any] | None = None) -> list[str]:
        opts = [f"-I{kernel_dir()}"]
        fp64 = self.precision == "float64"
        opts.append(f"-DFS_FP64={1 if fp64 else 0}")
        # double precision available (for the few exact decisions of float32 kernels, e.g. which side
        # of a sector edge a pupil sub-sample lies on)
        opts.append(f"-DFS_HAS_FP64={1 if self.info.fp64 else 0}")
        # Oclgrind's uninitialized-value check cannot follow sincos's private output pointer (it
        # stops with "Work item needed to access private memory"): cos and sin there instead
        opts.append(f"-DFS_SINCOS={0 if 'oclgrind' in self.info.platform_name.lower() else 1}")
        for name, value in sorted((defines or {}).items()):
            opts.append(f"-D{name}={value}" if value is not None else f"-D{name}")
        if self.fast_math:
            opts.append("-cl-fast-relaxed-math")
        return opts

    def program(self, filename: str, defines: dict[str, Any] | None = None):
        """Build (once per options) the program in ``kernels/<filename>``. The sources are read and
        hashed once per (file, FOCALSWEEP_KERNEL_DIR, defines): a later call is one dictionary lookup."""
        fast_key = (filename, os.environ.get("FOCALSWEEP_KERNEL_DIR"), tuple(sorted((defines or {}).items())))
        prg = self._by_name.get(fast_key)
        if prg is not None:
            return prg
        prg = self._program(filename, defines)
        self._by_name[fast_key] = prg
        return prg

    def _program(self, filename: str, defines: dict[str, Any] | None):
        cl = _cl()
        path = kernel_path(filename)
        source = path.read_text()
        # Headers are #included, so their text is part of the key too.
        headers = "".join(p.read_text() for p in sorted(path.parent.glob("*.h")))
        opts = self.build_options(defines)
        key = (filename, hashlib.sha256((source + headers + " ".join(opts)).encode()).hexdigest())
        prg = self._programs.get(key)
        if prg is not None:
            return prg
        prg = cl.Program(self.context, source)
        try:
            with warnings.catch_warnings(record=True) as said:
                warnings.simplefilter("always", cl.CompilerWarning)
                prg.build(options=opts)
            for w in said:  # a build that succeeded but said something: the log, not the user's terminal
                if issubclass(w.category, cl.CompilerWarning):
                    log.debug("compiler output for %s on %s: %s", filename, self.info.label, w.message)
                else:
                    warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        except (cl.RuntimeError, cl.LogicError) as exc:
            try:
                build_log = prg.get_build_info(self.cl_device, cl.program_build_info.LOG)
            except Exception:
                build_log = str(exc)
            raise KernelBuildError(
                f"building {filename} for {self.info.label!r} with {' '.join(opts)} failed; "
                + _build_advice(self.info, build_log or str(exc)),
                build_log or str(exc),
            ) from exc
        self._programs[key] = prg
        return prg

    def kernel(self, filename: str, name: str, defines: dict[str, Any] | None = None):
        """A kernel of ``kernels/<filename>``, created once per program (retrieval is costly)."""
        cl = _cl()
        prg = self.program(filename, defines)
        key = (id(prg), name)
        k = self._kernels.get(key)
        if k is None:
            k = self._kernels[key] = cl.Kernel(prg, name)
        return k

    def __repr__(self) -> str:
        return f"Device({self.describe()})"


def max_work_group(dev, kernel=None) -> int:
    """The work-group size a launch may use: the device's limit, the kernel's (when given) and the
    cap FOCALSWEEP_MAX_WORK_GROUP (a knob for testing smaller devices: 64, 128, 256)."""
    cl = _cl()
    limit = int(dev.cl_device.max_work_group_size)
    if kernel is not None:
        limit = min(limit, int(kernel.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE, dev.cl_device)))
    cap = os.environ.get("FOCALSWEEP_MAX_WORK_GROUP", "").strip()
    if cap:
        if not cap.isdigit() or int(cap) < 1:
            raise ConfigError(f"FOCALSWEEP_MAX_WORK_GROUP must be a whole number of work-items, got {cap!r}.")
        limit = min(limit, int(cap))
    return limit


@contextlib.contextmanager
def mapped(queue, arr, *, write: bool, read: bool = True):
    """A device array as a numpy view for the host (zero-copy on CPU devices), unmapped on exit.
    ``write`` without ``read`` maps with WRITE_INVALIDATE_REGION: the old contents are not kept.
    In device-resident mode (FOCALSWEEP_DEVICE_RESIDENT=1) the buffer is copied to a host array and,
    when written, back: what a discrete GPU needs."""
    cl = _cl()
    if _resident_env():
        host = np.empty(arr.shape, arr.dtype)
        if read:
            cl.enqueue_copy(queue, host, arr.base_data, src_offset=arr.offset, is_blocking=True)
        yield host
        if write:
            cl.enqueue_copy(queue, arr.base_data, host, dst_offset=arr.offset, is_blocking=True)
        return
    flags = 0
    if read:
        flags |= cl.map_flags.READ
    if write:
        flags |= cl.map_flags.WRITE if read else cl.map_flags.WRITE_INVALIDATE_REGION
    host, _ = cl.enqueue_map_buffer(queue, arr.base_data, flags, arr.offset, arr.shape, arr.dtype, is_blocking=True)
    try:
        yield host
    finally:
        host.base.release(queue)


def select_device(
    pattern: str | None = None,
    *,
    precision: str | None = None,
    fast_math: bool = False,
) -> Device:
    """An OpenCL device by name or pattern (or ``FOCALSWEEP_DEVICE``), else the one measured fastest.

    An ambiguous pattern is an error that lists the matches; the choice is logged.

    Parameters
    ----------
    pattern : str, optional
        A runtime's name (``pocl``, ``intel``, ``oclgrind``, ``nvidia``, ``amd``), ``gpu`` / ``cpu``,
        or a substring of a platform or device name.
    precision : str, optional
        ``"float32"`` (default) or ``"float64"`` (refused where the device lacks cl_khr_fp64).
    fast_math : bool
        Build kernels with -cl-fast-relaxed-math.

    Returns
    -------
    Device
        ``describe()`` says which device, runtime and precision.

    Examples
    --------
    The default device (the machine decides which; ``FOCALSWEEP_DEVICE`` names one):

    >>> import focalsweep as fs
    >>> dev = fs.select_device()
    >>> dev.precision, dev.real_dtype, dev.complex_dtype
    ('float32', dtype('float32'), dtype('complex64'))
    >>> dev.describe()  # doctest: +ELLIPSIS
    '... on ... precision float32...'

    A pattern that matches no device is an error listing the devices there are:

    >>> fs.select_device("no-such-device")
    Traceback (most recent call last):
        ...
    focalsweep.errors.DeviceError: no OpenCL device matches 'no-such-device'; the available devices are: ...
    """
    pattern = pattern if pattern is not None else os.environ.get("FOCALSWEEP_DEVICE") or None
    precision = precision or os.environ.get("FOCALSWEEP_PRECISION") or "float32"
    dev, _ = _pick(pattern)
    # the settings a Device reads from the environment when made (resident mode, fp64, work-group caps)
    env = tuple(sorted((k, v) for k, v in os.environ.items() if k.startswith("FOCALSWEEP_")))
    key = (int(dev.int_ptr), precision, bool(fast_math), env)
    d = _DEVICES.get(key)
    if d is None:  # one context per device and settings in a process: every layer that asks shares it
        d = _DEVICES[key] = Device(dev, precision=precision, fast_math=fast_math)
    return d


# select_device's resolved devices, by (OpenCL device, precision, fast math, FOCALSWEEP_* settings): the
# library, the CLI and every layer share one context per device in a process. Where several
# devices are present and none is recorded, the default is measured by the package's
# ``_measure_default`` (focalsweep/__init__.py wires it: the measurement is a solve, above this layer).
_DEVICES: dict[tuple, Device] = {}
_measuring: list[bool] = []  # non-empty while the default device is being measured


@functools.cache
def _default(pattern: str | None, precision: str) -> Device:
    return select_device(pattern, precision=precision)


def default_device() -> Device:
    """The lazily created default device (from ``FOCALSWEEP_DEVICE``/``FOCALSWEEP_PRECISION``)."""
    return _default(
        os.environ.get("FOCALSWEEP_DEVICE") or None,
        os.environ.get("FOCALSWEEP_PRECISION") or "float32",
    )
