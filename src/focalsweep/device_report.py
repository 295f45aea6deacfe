"""What ``focalsweep devices`` reports, as one record: every OpenCL platform and device the ICD
loader sees (focalsweep/runtime/icd.py), the default device and how it was chosen, the FFT backend
measured for each, the PSF engine's transform rates and the hot kernels' tuning records."""

from __future__ import annotations

from .errors import FocalSweepError


def _device_row(cl_dev, info, *, default, measure: bool, shape, fft, tune: bool) -> dict:
    """One device's entry; a device that cannot be measured gets its error in ``fft``."""
    from .runtime import tuning
    from .runtime.device import Device
    from .runtime.fft import available_backends, fast_shape
    from .runtime.fft_choice import choose_backend

    row = info.as_dict()
    row["default"] = info.label == default
    if not measure:
        return row
    try:
        dev = Device(cl_dev)
        row["fft_backends"] = {k: (v or "available") for k, v in available_backends(dev).items()}
        choice = choose_backend(dev, shape, dev.complex_dtype, override=fft)
        row["fft"] = {"backend": choice.name, "source": choice.source, "shape": list(shape), "dtype": choice.dtype,
                      "padded_shapes": {k: list(fast_shape(shape, k)) for k in choice.times_ms},
                      "times_ms": choice.times_ms}
        from .psf.propagate import device_rates
        from .psf.transforms import Gemm
        from .workloads import tune_kernels

        g = Gemm(dev, "auto")
        row["psf_transform_rates"] = {**device_rates(dev, g), "gemm_kind": g.kind, "gemm_tile": g.tile}
        row["kernel_tuning"] = tune_kernels(dev) if tune and not info.is_simulator else tuning.records(dev)
    except Exception as exc:  # noqa: BLE001 - reported in the row; the next device is measured
        row["fft"] = {"error": f"{type(exc).__name__}: {exc}"}
    return row


def device_report(*, measure: bool = True, shape: tuple[int, int] = (1024, 1024), fft=None, tune: bool = False) -> dict:
    """``{"vendors", "default", "devices", "blas_thread_timeout", "set_for_libraries"}`` (the JSON of ``focalsweep devices
    --json``). *measure*: choose the FFT backend of each device at *shape* (``fft`` forces one; a
    backend that runs on no device is a FocalSweepError); *tune*: sweep the hot kernels where no
    choice is cached. The default device is the one ``select_device()`` picks, by the same rule."""
    from . import BLAS_THREAD_TIMEOUT
    from .config import config, library_settings
    from .runtime.device import last_choice, opencl_devices, select_device
    from .runtime.icd import vendors_state

    try:
        default = select_device().info.label
        chosen = last_choice()
    except FocalSweepError as exc:
        if config().device:  # a device asked for and not there: an error, not a line of the report
            raise FocalSweepError(f"FOCALSWEEP_DEVICE={config().device!r}: {exc}") from None
        default, chosen = None, {"error": str(exc)}
    rows = [_device_row(cl_dev, info, default=default, measure=measure, shape=shape, fft=fft, tune=tune)
            for cl_dev, info in opencl_devices()]
    failed = [r["fft"]["error"] for r in rows if "error" in r.get("fft", {})]
    if fft is not None and rows and len(failed) == len(rows):  # the backend asked for runs nowhere: an error, not a cell
        raise FocalSweepError(f"--fft {getattr(fft, 'value', fft)}: {failed[0]}")
    if measure and rows and len(failed) == len(rows) and config().fft and "cannot run on this device" in failed[0]:
        raise FocalSweepError(f"FOCALSWEEP_FFT={config().fft}: {failed[0]} (or unset FOCALSWEEP_FFT)")
    if measure and rows and len(failed) == len(rows):  # no backend runs this shape anywhere (memory): an error, not cells
        raise FocalSweepError(f"--fft-shape {shape[0]}x{shape[1]}: {failed[0]} (a smaller --fft-shape)")
    return {"vendors": vendors_state(), "default": {**chosen, "label": default}, "devices": rows,
            "blas_thread_timeout": BLAS_THREAD_TIMEOUT,
            "set_for_libraries": {k: {"value": v, "why": w} for k, (v, w) in library_settings().items()}}
