"""The OpenCL runtimes of this environment, made visible to the ICD loader before it starts.

pyopencl's wheel ships its own ICD loader (ocl-icd), which always loads the runtimes beside it
(PoCL and Oclgrind from pip) and reads the vendors folder ``OCL_ICD_VENDORS`` names, by default
``/etc/OpenCL/vendors`` (system drivers: NVIDIA, AMD, Debian's PoCL...). Runtimes installed from
pip elsewhere are not found: Intel's CPU runtime (``intel-opencl-rt``, the ``focalsweep[intel]``
extra) puts ``libintelocl.so`` in the environment's ``lib`` folder with an ICD file naming a
placeholder path.

``assemble_vendors`` (called once, before the first platform query) writes a vendors folder in
focalsweep's cache holding the system's ICD files and one for each runtime found in this
environment at its real path, and points ``OCL_ICD_VENDORS`` at it, unless the user set that
variable: then nothing is changed, and ``focalsweep devices`` says so. The runtimes beside
pyopencl are not listed there (the loader would load them twice).
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

log = logging.getLogger("focalsweep.device")

SYSTEM_VENDORS = Path("/etc/OpenCL/vendors")
# runtimes a pip install puts in the environment's lib folder: (ICD file name, library)
ENV_RUNTIMES = (("focalsweep-intel-cpu.icd", "libintelocl.so"),)

_state: dict = {}


def _entries(prefix: Path, system: Path) -> dict[str, str]:
    out = {}
    if system.is_dir():
        for f in sorted(system.glob("*.icd")):
            try:
                out[f.name] = f.read_text().strip()
            except OSError as exc:
                log.warning("cannot read the ICD file %s (%s); skipped", f, exc)
    for name, lib in ENV_RUNTIMES:
        path = prefix / "lib" / lib
        if path.is_file():
            out[name] = str(path)
    env = prefix / "etc" / "OpenCL" / "vendors"
    if env.is_dir():  # an environment's own ICD files, where they name a library that exists
        for f in sorted(env.glob("*.icd")):
            target = f.read_text().strip()
            if Path(target).is_file() and target not in out.values():
                out[f.name] = target
    return out


def assemble_vendors(cache: Path | None = None, *, prefix: Path | None = None, system: Path = SYSTEM_VENDORS) -> dict:
    """Write the vendors folder and set ``OCL_ICD_VENDORS`` (once per process; see the module
    notes). Returns what was done: ``managed`` (bool), ``folder``, ``entries`` {file: library},
    ``reason``."""
    if _state:
        return dict(_state)
    if os.environ.get("OCL_ICD_VENDORS"):
        _state.update(managed=False, folder=os.environ["OCL_ICD_VENDORS"], entries={},
                      reason="OCL_ICD_VENDORS was set by the user; focalsweep leaves it as it is")
        return dict(_state)
    entries = _entries(Path(prefix or sys.prefix), system)
    extra = {k: v for k, v in entries.items() if not (system / k).is_file()}
    if not extra:  # nothing beyond what the loader finds by itself
        _state.update(managed=False, folder=str(system), entries=entries,
                      reason="no OpenCL runtime in this environment beyond pyopencl's own and the system's")
        return dict(_state)
    if cache is None:
        from ..paths import cache_dir

        cache = cache_dir()
    folder = Path(cache) / "opencl-vendors"
    folder.mkdir(parents=True, exist_ok=True)
    for f in folder.glob("*.icd"):
        if f.name not in entries:
            f.unlink()
    for name, lib in entries.items():
        path = folder / name
        if not path.is_file() or path.read_text().strip() != lib:
            tmp = path.with_suffix(".tmp")
            tmp.write_text(lib + "\n")
            os.replace(tmp, path)
    from ..config import set_for_libraries

    set_for_libraries("OCL_ICD_VENDORS", str(folder), f"the ICD loader finds {', '.join(sorted(extra))} there")
    _state.update(managed=True, folder=str(folder), entries=entries,
                  reason=f"runtimes of this environment added: {', '.join(sorted(extra))}")
    log.info("OpenCL vendors folder %s: %s", folder, ", ".join(f"{k} -> {v}" for k, v in entries.items()))
    return dict(_state)


def vendors_state() -> dict:
    """What ``assemble_vendors`` did in this process (empty before it ran)."""
    return dict(_state)
