"""Typed calls of the kernels of one ``.cl`` file: scalars by the types in the source, by name.

Each module that owns a kernel file (solve/engine.py: solver.cl, psf/propagate.py: propagate.cl,
fft.py: fft.cl) gets its kernels as ``KernelFile(device, FILE).get("admm_shrink", NREF=2)``.
The argument list of every ``__kernel`` is read from the source once (name and C type of each
argument), so a kernel is built once per device and variant (``Device.kernel``) with
``set_scalar_arg_dtypes`` set from the source: a call passes device arrays (or buffers) and plain
Python numbers, positionally or by the names the source uses, and a wrong count or an unknown or
missing name is a TypeError that lists the kernel's arguments (instead of a 17-argument positional
call with a hand-written ``np.int32`` per scalar, repeated in tests). A device array whose element
type is not the one the source reads (``real_t``, ``cplx_t`` at the device's precision, ``int``,
``exact_t``...) is a TypeError naming the argument: a float64 array given to a float32 kernel
would otherwise be read as garbage. Bare buffers carry no type and pass unchecked.
"""

from __future__ import annotations

import functools
import re
from typing import Any

import numpy as np

from ..config import config
from ..paths import kernel_path


def _kernel_dir_key() -> str | None:
    k = config().kernel_dir
    return str(k) if k else None

_KERNEL = re.compile(r"__kernel\s+void\s+(\w+)\s*\(([^)]*)\)")
_SCALARS = {"int": np.int32, "uint": np.uint32, "long": np.int64, "ulong": np.uint64, "float": np.float32,
            "double": np.float64}


@functools.cache
def _signatures(filename: str, kernel_dir: str | None) -> dict[str, tuple[tuple[str, str], ...]]:
    """{kernel: ((argument name, "buffer" or its scalar C type), ...)} of kernels/<filename>."""
    out = {}
    for m in _KERNEL.finditer(kernel_path(filename).read_text()):
        args = []
        for a in " ".join(m.group(2).split()).split(","):
            words = a.replace("*", " * ").split()
            kind = "buffer" if "__global" in words or "__local" in words or "*" in words else words[-2]
            args.append((words[-1], kind))
        out[m.group(1)] = tuple(args)
    return out


def signatures(filename: str) -> dict[str, tuple[tuple[str, str], ...]]:
    return _signatures(filename, _kernel_dir_key())


@functools.cache
def _elements(filename: str, kernel_dir: str | None) -> dict[str, tuple[str | None, ...]]:
    """{kernel: (the C element type of each buffer argument, None for a scalar)} of kernels/<filename>."""
    out = {}
    for m in _KERNEL.finditer(kernel_path(filename).read_text()):
        elems: list[str | None] = []
        for a in " ".join(m.group(2).split()).split(","):
            words = a.replace("*", " * ").split()
            elems.append(words[words.index("*") - 1] if "*" in words else None)
        out[m.group(1)] = tuple(elems)
    return out


def _element_dtypes(device) -> dict[str, np.dtype]:
    """The numpy dtype of each buffer element type the kernels use, on ``device`` at its precision
    (exact_t: double where the device has it, kernels/common.h)."""
    return {"real_t": device.real_dtype, "cplx_t": device.complex_dtype, "int": np.dtype(np.int32),
            "uint": np.dtype(np.uint32), "float": np.dtype(np.float32), "double": np.dtype(np.float64),
            "exact_t": np.dtype(np.float64 if device.info.fp64 else np.float32)}


class TypedKernel:
    """One kernel variant on one device, called as ``k(global_size, local_size, *args)`` or with the
    source's argument names as keywords (``global_offset=`` and ``wait_for=`` pass through)."""

    def __init__(self, device, filename: str, name: str, defines: dict[str, Any] | None = None):
        sig = signatures(filename).get(name)
        if sig is None:
            raise ValueError(f"{filename} has no kernel {name!r}; it has {sorted(signatures(filename))}")
        self.device, self.name, self.args = device, name, sig
        self.kernel = device.kernel(filename, name, defines)
        types = {"real_t": device.real_dtype, "cplx_t": device.complex_dtype}
        dtypes: list[np.dtype | None] = []
        for arg, kind in sig:
            if kind == "buffer":
                dtypes.append(None)
            elif kind in types or kind in _SCALARS:
                dtypes.append(np.dtype(types.get(kind) or _SCALARS[kind]))
            else:
                raise ValueError(f"{filename}: {name}'s argument {arg} has a type ({kind}) this wrapper does not know")
        self.kernel.set_scalar_arg_dtypes(dtypes)
        known = _element_dtypes(device)
        elems = _elements(filename, _kernel_dir_key())[name]
        # (argument index, its name, the dtype its elements must have): what every call checks
        self._checks = [(i, arg, known[e]) for i, ((arg, _), e) in enumerate(zip(sig, elems)) if e in known]

    @property
    def names(self) -> list[str]:
        return [a for a, _ in self.args]

    def __call__(self, global_size, local_size=None, *args, global_offset=None, wait_for=None, **named):
        if named:
            if args:
                raise TypeError(f"{self.name}: pass the arguments by position or by name, not both")
            missing = [n for n in self.names if n not in named]
            unknown = sorted(set(named) - set(self.names))
            if missing or unknown:
                raise TypeError(f"{self.name}: missing {missing}, unknown {unknown}; its arguments are {self.names}")
            args = tuple(named[n] for n in self.names)
        elif len(args) != len(self.args):
            raise TypeError(f"{self.name} takes {len(self.args)} arguments ({', '.join(self.names)}), got {len(args)}")
        for i, arg, want in self._checks:  # a device array of the wrong element type is a TypeError, not garbage
            got = getattr(args[i], "dtype", None)
            if got is not None and got != want:
                raise TypeError(f"{self.name}: argument {arg} holds {got} elements, the kernel reads {want} "
                                f"({self.device.precision} on {self.device.info.label})")
        values = [a.data if kind == "buffer" and hasattr(a, "base_data") else a for a, (_, kind) in zip(args, self.args)]
        return self.kernel(self.device.queue, global_size, local_size, *values, global_offset=global_offset,
                           wait_for=wait_for)


class KernelFile:
    """The kernels of one ``.cl`` file on one device: ``get(name, **defines)`` builds (once per
    variant) and returns a :class:`TypedKernel`."""

    def __init__(self, device, filename: str):
        self.device, self.filename = device, filename
        self._memo = device.memo.setdefault(("typed", filename), {})

    def get(self, name: str, **defines) -> TypedKernel:
        key = (name, _kernel_dir_key(), tuple(sorted(defines.items())))
        k = self._memo.get(key)
        if k is None:
            k = self._memo[key] = TypedKernel(self.device, self.filename, name, defines or None)
        return k
