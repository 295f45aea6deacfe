"""Device choice, precision and program building."""

from __future__ import annotations

import os

import numpy as np
import pyopencl.array as cla
import pytest

from focalsweep import device as devmod
from focalsweep.device import DeviceInfo, list_devices, select_device
from focalsweep.errors import DeviceError, KernelBuildError, PrecisionError


def _info(name, dtype, platform="Portable Computing Language", version="OpenCL 3.0 PoCL 3.0"):
    return DeviceInfo(platform, version, "x", name, dtype, "1", "OpenCL 3.0", 4, 2**30, 2**28, True, True)


def test_lists_pocl_cpu_device():
    infos = list_devices()
    assert infos
    pocl = [i for i in infos if i.is_pocl and i.is_cpu]
    assert pocl, f"PoCL CPU device expected, got {[i.label for i in infos]}"
    d = pocl[0].as_dict()
    for k in ("platform_name", "platform_version", "device_name", "device_type", "compute_units", "global_mem_bytes", "fp64"):
        assert k in d


def test_preference_gpu_then_pocl_cpu_then_cpu():
    gpu = _info("gpu", "GPU", platform="NVIDIA CUDA", version="OpenCL 3.0 CUDA")
    pocl = _info("pthread", "CPU")
    other = _info("cpu", "CPU", platform="Intel(R) OpenCL", version="OpenCL 3.0")
    ranked = sorted([other, pocl, gpu], key=devmod._rank)
    assert [r.device_name for r in ranked] == ["gpu", "pthread", "cpu"]


def test_a_simulator_is_never_the_default(monkeypatch):
    """Oclgrind calls itself ACCELERATOR | CPU | GPU; installed beside PoCL it must not be chosen
    unless asked for by name (it once became the default and ran the whole suite in simulation)."""
    sim = _info("Oclgrind Simulator", "ACCELERATOR | ALL | CPU | DEFAULT | GPU", platform="Oclgrind", version="OpenCL 1.2")
    pocl = _info("pthread", "CPU")
    monkeypatch.setattr(devmod, "_all_cl_devices", lambda: [("sim", sim), ("pocl", pocl)])
    assert devmod._pick(None)[1].device_name == "pthread"
    assert devmod._pick("oclgrind")[1].device_name == "Oclgrind Simulator"
    monkeypatch.setattr(devmod, "_all_cl_devices", lambda: [("sim", sim)])
    with pytest.raises(DeviceError, match="only a simulator"):
        devmod._pick(None)


def test_key_is_identity_not_index():
    a = _info("pthread", "CPU", version="OpenCL 3.0 PoCL 3.0")
    b = _info("pthread", "CPU", version="OpenCL 3.0 PoCL 5.0")
    assert a.label == b.label and a.key != b.key


def test_select_by_substring_case_insensitive(device):
    name = device.info.device_name[:6].upper()
    d = select_device(name)
    assert d.info.label == device.info.label


def test_select_by_platform_substring():
    d = select_device("portable computing")
    assert d.info.is_pocl


def test_env_pattern(monkeypatch, device):
    monkeypatch.setenv("FOCALSWEEP_DEVICE", device.info.device_name[:5])
    assert select_device().info.label == device.info.label


def test_unknown_pattern_lists_devices(device):
    with pytest.raises(DeviceError) as exc:
        select_device("no-such-device-xyz")
    assert device.info.label in str(exc.value) and "--device" in str(exc.value)


def test_default_precision_is_float32(device):
    assert device.precision == "float32"
    assert device.real_dtype == np.float32 and device.complex_dtype == np.complex64


def test_bad_precision_message():
    with pytest.raises(PrecisionError, match="float32"):
        select_device(precision="half")


def test_forced_fp32_only_path(monkeypatch):
    """Even on a device with fp64: pretend it has none; float64 fails clearly, float32 works."""
    monkeypatch.setenv("FOCALSWEEP_DISABLE_FP64", "1")
    assert not any(i.fp64 for i in list_devices())
    with pytest.raises(PrecisionError) as exc:
        select_device(precision="float64")
    assert "cl_khr_fp64" in str(exc.value) and "float32" in str(exc.value)
    d = select_device(precision="float32")
    assert "-DFS_FP64=0" in d.build_options()
    k = d.kernel("fft.cl", "take_real")
    z = cla.to_device(d.queue, (np.arange(6) + 1j).astype(np.complex64))
    x = cla.empty(d.queue, 6, np.float32)
    k(d.queue, (6,), None, z.data, x.data)
    np.testing.assert_array_equal(x.get(), np.arange(6, dtype=np.float32))


def test_float64_device(device64):
    assert "-DFS_FP64=1" in device64.build_options()
    assert device64.real_dtype == np.float64


def test_fast_math_only_on_request(device):
    assert "-cl-fast-relaxed-math" not in device.build_options()
    d = select_device(device.info.device_name, fast_math=True)
    assert "-cl-fast-relaxed-math" in d.build_options()


def test_programs_memoized(device):
    assert device.program("fft.cl") is device.program("fft.cl")
    assert device.kernel("fft.cl", "take_real") is device.kernel("fft.cl", "take_real")
    assert device.program("fft.cl", {"EXTRA": 1}) is not device.program("fft.cl")


def test_build_failure_carries_compiler_log(tmp_path, monkeypatch, device):
    (tmp_path / "common.h").write_text("")
    (tmp_path / "broken.cl").write_text("__kernel void k(__global float *x) { x[0] = undefined_symbol; }\n")
    monkeypatch.setenv("FOCALSWEEP_KERNEL_DIR", str(tmp_path))
    with pytest.raises(KernelBuildError) as exc:
        device.program("broken.cl")
    assert "undefined_symbol" in exc.value.build_log
    assert "broken.cl" in str(exc.value)


def test_missing_kernel_file(device):
    from focalsweep.errors import KernelNotFoundError

    with pytest.raises(KernelNotFoundError, match="nope.cl"):
        device.program("nope.cl")


def test_pocl_cache_dir_is_set_before_the_icd_loads(tmp_path):
    """device.py sets POCL_CACHE_DIR (under focalsweep's cache) when the user did not, before
    pyopencl first loads the ICDs (conftest sets it for the suite, so this runs a fresh process)."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "POCL_CACHE_DIR"}
    env["FOCALSWEEP_CACHE_DIR"] = str(tmp_path / "fscache")
    code = ("import os; from focalsweep.device import list_devices; list_devices(); "
            "print(os.environ.get('POCL_CACHE_DIR', ''))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().startswith(str(tmp_path / "fscache")), out.stdout
