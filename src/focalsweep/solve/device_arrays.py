"""Device arrays of the ADMM engine (solve/engine.py): uploads that do not keep their host copies
alive, and the stopping test's two reductions, built once per device."""

from __future__ import annotations

import numpy as np

from ..runtime.device import Device


def uploaded(arr, host):
    """arr[:] = host (converted to arr's dtype only where it differs), and the copy's event dropped:
    pyopencl keeps it in arr.events, and with it the host array (measured: the OTF's, the
    denominators' and the image's host copies, 39 bytes per RGB pixel, stayed alive); returns arr."""
    arr.set(np.ascontiguousarray(host, dtype=arr.dtype))
    arr.finish()
    return arr


def on_device(queue, host, dtype):
    """A new device array holding *host* in *dtype* (:func:`uploaded` into a fresh buffer)."""
    import pyopencl.array as cla

    return uploaded(cla.empty(queue, np.shape(host), dtype), host)


def reductions(device: Device):
    """The two reduction kernels of the stopping test, built once per device (building them for
    every solve cost about 0.3 s on PoCL)."""
    memo = device.memo.setdefault("admm_reductions", {})
    key = device.precision
    if key not in memo:
        from pyopencl.reduction import ReductionKernel

        rdt = device.real_dtype
        ctype = "double" if rdt == np.float64 else "float"
        diff = ReductionKernel(device.context, rdt, neutral="0", reduce_expr="a+b", map_expr="(x[i]-y[i])*(x[i]-y[i])",
                               arguments=f"__global const {ctype} *x, __global const {ctype} *y")
        norm = ReductionKernel(device.context, rdt, neutral="0", reduce_expr="a+b", map_expr="x[i]*x[i]",
                               arguments=f"__global const {ctype} *x")
        memo[key] = (diff, norm)
    return memo[key]
