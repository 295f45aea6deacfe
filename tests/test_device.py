"""Device choice, precision and program building."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyopencl.array as cla
import pytest

from focalsweep.errors import ConfigError, DeviceError, KernelBuildError, PrecisionError
from focalsweep.runtime import device as devmod
from focalsweep.runtime import device_list as devlist
from focalsweep.runtime.device import DeviceInfo, list_devices, select_device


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
    ranked = sorted([other, pocl, gpu], key=devlist._rank)
    assert [r.device_name for r in ranked] == ["gpu", "pthread", "cpu"]


def test_a_simulator_is_never_the_default(monkeypatch):
    """Oclgrind calls itself ACCELERATOR | CPU | GPU; installed beside PoCL it must not be chosen
    unless asked for by name (it once became the default and ran the whole suite in simulation)."""
    sim = _info("Oclgrind Simulator", "ACCELERATOR | ALL | CPU | DEFAULT | GPU", platform="Oclgrind", version="OpenCL 1.2")
    pocl = _info("pthread", "CPU")
    monkeypatch.setattr(devlist, "opencl_devices", lambda: [("sim", sim), ("pocl", pocl)])
    assert devlist._pick(None)[1].device_name == "pthread"
    assert devlist._pick("oclgrind")[1].device_name == "Oclgrind Simulator"
    monkeypatch.setattr(devlist, "opencl_devices", lambda: [("sim", sim)])
    with pytest.raises(DeviceError, match="only a simulator"):
        devlist._pick(None)


def test_key_is_identity_not_index():
    a = _info("pthread", "CPU", version="OpenCL 3.0 PoCL 3.0")
    b = _info("pthread", "CPU", version="OpenCL 3.0 PoCL 5.0")
    assert a.label == b.label and a.key != b.key


def test_select_by_substring_case_insensitive(device):
    d = select_device(device.info.label.upper())
    assert d.info.label == device.info.label


def test_select_by_platform_substring():
    d = select_device("portable computing")
    assert d.info.is_pocl


def test_env_pattern(monkeypatch, device):
    monkeypatch.setenv("FOCALSWEEP_DEVICE", device.info.label)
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
    d = select_device(device.info.label, fast_math=True)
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
    code = ("import os; from focalsweep.runtime.device import list_devices; list_devices(); "
            "print(os.environ.get('POCL_CACHE_DIR', ''))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().startswith(str(tmp_path / "fscache")), out.stdout


def _fakes():
    pocl = _info("pthread-Intel(R) Xeon(R) Processor", "CPU")
    intel = DeviceInfo("Intel(R) OpenCL", "OpenCL 3.0 LINUX", "Intel(R) Corporation", "Intel(R) Xeon(R) Processor", "CPU",
                       "2026", "OpenCL 3.0", 2, 2**30, 2**28, True, True)
    sim = _info("Oclgrind Simulator", "ACCELERATOR | ALL | CPU | DEFAULT | GPU", platform="Oclgrind", version="OpenCL 1.2")
    return [("pocl", pocl), ("intel", intel), ("sim", sim)]


def test_runtime_names_match_the_platform_and_ambiguity_is_an_error(monkeypatch):
    """'intel' once chose PoCL (its device is named pthread-Intel(R) Xeon(R)) and 'pocl' matched
    nothing: a runtime's name matches the platform; a pattern that matches two devices is an
    error that lists them, never a silent choice."""
    monkeypatch.setattr(devlist, "opencl_devices", _fakes)
    assert devlist._pick("intel")[1].platform_name == "Intel(R) OpenCL"
    assert devlist._pick("POCL")[1].is_pocl
    assert devlist._pick("oclgrind")[1].is_simulator
    assert devlist._pick("pthread")[1].is_pocl
    for pattern in ("xeon", "cpu"):
        with pytest.raises(DeviceError) as exc:
            devlist._pick(pattern)
        assert "matches 2 OpenCL devices" in str(exc.value) and "Intel(R) OpenCL" in str(exc.value) \
            and "Portable Computing Language" in str(exc.value)
    with pytest.raises(DeviceError, match="nvidia"):
        devlist._pick("gpu")  # the simulator calls itself a GPU but is no candidate


def test_default_is_the_device_measured_fastest_and_cached(monkeypatch, tmp_path):
    """Without a pattern, several real devices: each runs the choice workload, the fastest is the
    default (not a fixed preference for PoCL), recorded per set of devices; devices that cannot
    run it are no candidates; unmeasured, the preference is used and said so."""
    from focalsweep.runtime import device_choice

    monkeypatch.setenv("FOCALSWEEP_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(devlist, "opencl_devices", _fakes)
    assert devlist._pick(None)[1].is_pocl  # not measured yet: the preference
    assert "not measured" in devmod.last_choice()["measured"]["source"]
    calls = []

    def fake(cl_dev):
        calls.append(cl_dev)
        return {"pocl": 1.1, "intel": 0.8}[cl_dev]

    chosen, rec = device_choice.fastest(devmod.candidates_for_default(), measure=fake)
    assert chosen[1].platform_name == "Intel(R) OpenCL" and sorted(calls) == ["intel", "pocl"]  # never the simulator
    assert rec["source"] == "measured" and rec["seconds"]["Intel(R) OpenCL : Intel(R) Xeon(R) Processor"] == 0.8
    assert devlist._pick(None)[1].platform_name == "Intel(R) OpenCL"
    assert devmod.last_choice()["measured"]["source"] == "cached"
    assert device_choice.fastest(devmod.candidates_for_default(), measure=fake)[1]["source"] == "cached" and len(calls) == 2

    def broken(cl_dev):
        if cl_dev == "intel":
            raise RuntimeError("no such kernel")
        return 2.0

    (tmp_path / "device-choice.json").unlink()
    assert device_choice.fastest(devmod.candidates_for_default(), measure=broken)[0][1].is_pocl

    # PoCL 3.0 from pip (LLVM 14) on AMD's Zen 5 builds no kernel: left out of the default, the
    # record says why and what to do (`focalsweep devices` prints it)
    from focalsweep.errors import KernelBuildError

    def zen5(cl_dev):
        if cl_dev == "pocl":
            info = next(i for d, i in _fakes() if d == "pocl")
            raise KernelBuildError("building solver.cl for 'pocl' with -DX failed; "
                                   + devmod._build_advice(info, "error: unknown target CPU 'generic'"), "unknown target CPU")
        return 0.9

    (tmp_path / "device-choice.json").unlink()
    chosen, rec = device_choice.fastest(devmod.candidates_for_default(), measure=zen5)
    assert chosen[1].platform_name == "Intel(R) OpenCL"
    [(label, why)] = rec["failed"].items()
    assert "Portable" in label and why.startswith("the compiler of") and "--device intel" in why
    assert devmod._build_advice(chosen[1], "syntax error").startswith("fix the kernel source")


def test_vendors_folder_lists_this_environments_runtimes(tmp_path, monkeypatch):
    """icd.assemble_vendors: the system's ICD files and Intel's runtime at its real path (its own
    ICD file names a placeholder), OCL_ICD_VENDORS pointed at the folder; a user's own
    OCL_ICD_VENDORS is left as it is and said so."""
    from focalsweep.runtime import icd

    prefix, system = tmp_path / "env", tmp_path / "etc-vendors"
    (prefix / "lib").mkdir(parents=True)
    (prefix / "lib" / "libintelocl.so").write_bytes(b"")
    (prefix / "etc" / "OpenCL" / "vendors").mkdir(parents=True)
    (prefix / "etc" / "OpenCL" / "vendors" / "intel-cpu.icd").write_text("/opt/anaconda1anaconda2anaconda3/lib/libintelocl.so\n")
    system.mkdir()
    (system / "nvidia.icd").write_text("libnvidia-opencl.so.1\n")
    monkeypatch.delenv("OCL_ICD_VENDORS", raising=False)
    monkeypatch.setattr(icd, "_state", {})
    st = icd.assemble_vendors(tmp_path / "cache", prefix=prefix, system=system)
    folder = tmp_path / "cache" / "opencl-vendors"
    assert st["managed"] and os.environ["OCL_ICD_VENDORS"] == str(folder)
    assert sorted(p.name for p in folder.glob("*.icd")) == ["focalsweep-intel-cpu.icd", "nvidia.icd"]
    assert (folder / "focalsweep-intel-cpu.icd").read_text().strip() == str(prefix / "lib" / "libintelocl.so")
    monkeypatch.setattr(icd, "_state", {})
    monkeypatch.setenv("OCL_ICD_VENDORS", "/mine")
    st = icd.assemble_vendors(tmp_path / "cache2", prefix=prefix, system=system)
    assert not st["managed"] and "set by the user" in st["reason"] and os.environ["OCL_ICD_VENDORS"] == "/mine"
    assert not (tmp_path / "cache2").exists()


@pytest.mark.oclgrind_memory
def test_oclgrind_false_positive_on_a_vector_of_scalars():
    """Why conftest.OCLGRIND_FALSE_POSITIVES exists: with its uninitialized-value check on,
    Oclgrind reports every store of (float2)(a[i], 0) as uninitialized although a was uploaded
    (focalsweep's kernels store scalars instead; reikna's FFT kernel has the pattern), while the
    same value stored as two scalars is clean. Run in a child process: the check is set at start."""
    import subprocess
    import sys

    if not any(i.is_simulator for i in list_devices()):
        pytest.skip("Oclgrind is not installed (pip install 'focalsweep[oclgrind]')")
    code = """
import numpy as np, pyopencl as cl, pyopencl.array as cla
from focalsweep.runtime.device import select_device
d = select_device("oclgrind")
src = '''__kernel void vec(__global const float *a, __global float *b) {
    ((__global float2 *)b)[get_global_id(0)] = (float2)(a[get_global_id(0)], 0.0f); }
__kernel void two(__global const float *a, __global float *b) {
    b[2 * get_global_id(0)] = a[get_global_id(0)]; b[2 * get_global_id(0) + 1] = 0.0f; }'''
prg = cl.Program(d.context, src).build()
a = cla.to_device(d.queue, np.arange(4, dtype=np.float32)); b = cla.empty(d.queue, 8, np.float32)
import sys
for name in ("two", "vec"):
    getattr(prg, name)(d.queue, (4,), None, a.data, b.data); d.queue.finish()
    print("==", name, file=sys.stderr, flush=True)
"""
    env = {**os.environ, "OCLGRIND_UNINITIALIZED": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    two, vec = out.stderr.split("== two")[0], out.stderr.split("== two")[1].split("== vec")[0]
    assert "Uninitialized" not in two and vec.count("Uninitialized value written") == 4


@pytest.mark.oclgrind_memory
def test_oclgrind_keeps_a_released_buffers_shadow():
    """Why conftest keeps every buffer alive under Oclgrind's uninitialized-value check: the plugin
    keeps a released buffer's shadow memory (it has no release handler) and Oclgrind gives the
    freed slot to the next buffer, which inherits the old shadow's size. Here a 4-byte buffer is
    written and released; a 1000-float buffer then takes its slot, is zeroed by a kernel and read by
    another: 999 reads are reported uninitialized (all past the old 4 bytes), none without the
    release, none with conftest's keep-alive. This is what made a whole solve after another solve
    report admm_shrink's stores and the 2D engine report its gridding passes, by test order."""
    import subprocess
    import sys

    if not any(i.is_simulator for i in list_devices()):
        pytest.skip("Oclgrind is not installed (pip install 'focalsweep[oclgrind]')")
    code = """
import sys, numpy as np
sys.path.insert(0, sys.argv[2])
if sys.argv[1] == "keep":
    import conftest; conftest._keep_oclgrind_buffers_alive()
from focalsweep.runtime.device import select_device, _cl
cl = _cl()
d = select_device("oclgrind"); q = d.queue
prg = cl.Program(d.context, '''__kernel void zero(__global float *x) { x[get_global_id(0)] = 0.0f; }
__kernel void twice(__global const float *a, __global float *b) { b[get_global_id(0)] = 2.0f * a[get_global_id(0)]; }''').build()
if sys.argv[1] != "fresh":
    small = cl.Buffer(d.context, cl.mem_flags.READ_WRITE, 4)
    prg.zero(q, (1,), None, small); q.finish()
    del small
a = cl.Buffer(d.context, cl.mem_flags.READ_WRITE, 4000); b = cl.Buffer(d.context, cl.mem_flags.READ_WRITE, 4000)
prg.zero(q, (1000,), None, a); prg.twice(q, (1000,), None, a, b); q.finish()
out = np.empty(1000, np.float32); cl.enqueue_copy(q, out, b); assert not out.any()
"""
    env = {k: v for k, v in os.environ.items() if k != "FOCALSWEEP_DEVICE"}
    env["OCLGRIND_UNINITIALIZED"] = "1"
    counts = {}
    for case in ("fresh", "reuse", "keep"):
        out = subprocess.run([sys.executable, "-c", code, case, str(Path(__file__).parent)], env=env,
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        counts[case] = out.stderr.count("Uninitialized value written")
    assert counts == {"fresh": 0, "reuse": 999, "keep": 0}


def test_typed_kernels_take_numbers_and_names_and_say_what_is_wrong(device):
    from focalsweep.runtime.typed_kernels import KernelFile, signatures

    sig = dict(signatures("solver.cl")["admm_divergence"])
    assert sig == {"q": "buffer", "r": "buffer", "H": "int", "W": "int"}
    assert [k for k, _ in signatures("propagate.cl")["accumulate_scaled"]][-1] == "node"
    k = KernelFile(device, "fft.cl").get("crop_half")
    assert k is KernelFile(device, "fft.cl").get("crop_half")  # built and typed once per device and variant
    z = cla.to_device(device.queue, (np.arange(21).reshape(3, 7) + 1j).astype(device.complex_dtype))
    h = cla.empty(device.queue, (3, 4), device.complex_dtype)
    k((4, 3), None, z=z, h=h, nx=7, nh=4)  # plain Python ints, by the source's names
    np.testing.assert_array_equal(h.get(), z.get()[:, :4])
    with pytest.raises(TypeError, match=r"crop_half takes 4 arguments \(z, h, nx, nh\), got 3"):
        k((4, 3), None, z, h, 7)
    with pytest.raises(TypeError, match=r"missing \['nh'\], unknown \['n_half'\]"):
        k((4, 3), None, z=z, h=h, nx=7, n_half=4)
    with pytest.raises(ValueError, match="has no kernel 'nosuch'"):
        KernelFile(device, "fft.cl").get("nosuch")


def test_one_context_per_device_in_a_process(monkeypatch):
    """`fs.psf_table(...)` (a 2D lens: the PSF engine runs on a device) then `fs.deconvolve(...)` in
    one notebook once held two OpenCL contexts on one device: every layer now resolves its device
    through select_device, which keeps one per device and settings."""
    import pyopencl as cl

    import focalsweep as fs

    monkeypatch.setattr(devmod, "_DEVICES", {})
    devmod._default.cache_clear()
    made = []
    real = cl.Context

    def counting(*a, **kw):
        ctx = real(*a, **kw)
        made.append(ctx)
        return ctx

    monkeypatch.setattr(cl, "Context", counting)
    table = fs.psf_table("novem-focal", [2.0], (50.75, 51.25), channels="mono", accuracy="fast", window_px=16, cache=False)
    out = fs.deconvolve(np.full((24, 24), 0.5), table.psf[0, 0], iterations_tv=2)
    assert out.shape == (24, 24)
    assert select_device() is select_device() and select_device(precision="float32") is devmod.default_device()
    assert len(made) == 1, made
    devmod._default.cache_clear()


def test_cannot_build_is_none_on_a_device_that_builds_kernels(device):
    """The probe CI runs before the device matrix on a runtime: None on a device that builds kernels
    (every test's device does), else the advice of the failed build."""
    from focalsweep.runtime.device import cannot_build

    assert cannot_build(device.cl_device) is None


def test_environment_settings_are_checked_and_a_device_keeps_its_own(device, monkeypatch):
    """config() refuses a value it cannot use, naming the variable; select_device gives a new
    device when a setting changes, and mapped() follows the device it is given (never the
    environment of the moment: a resident device keeps copying after the variable is unset)."""
    from focalsweep.config import config
    from focalsweep.runtime.device import mapped

    for name, bad in [("FOCALSWEEP_DEVICE_RESIDENT", "maybe"), ("FOCALSWEEP_MAX_WORK_GROUP", "-4"),
                      ("FOCALSWEEP_PRECISION", "float16"), ("FOCALSWEEP_FFT", "fftw"), ("FOCALSWEEP_MEMORY", "lots"),
                      ("FOCALSWEEP_MEMORY", "0"), ("FOCALSWEEP_MEMORY", "-2G"), ("FOCALSWEEP_MEMORY", "100")]:
        with pytest.raises(ConfigError, match=name):
            config({name: bad})
    assert config({}).device_key() == config({"FOCALSWEEP_DEVICE": "x"}).device_key()
    assert [config({"FOCALSWEEP_MEMORY": v}).memory_bytes for v in ("2G", "512m", "1.5GiB", "3000000")] == \
        [2 * 2**30, 512 * 2**20, 3 * 2**29, 3000000] and config({}).memory_bytes is None
    pattern = device.info.label
    host_dev = select_device(pattern, precision=device.precision)
    monkeypatch.setenv("FOCALSWEEP_DEVICE_RESIDENT", "1")
    res_dev = select_device(pattern, precision=device.precision)
    assert res_dev is not host_dev and res_dev.resident and not host_dev.resident
    monkeypatch.delenv("FOCALSWEEP_DEVICE_RESIDENT")
    a = cla.to_device(res_dev.queue, np.arange(6, dtype=np.float32))
    with mapped(res_dev, a, write=True) as h:
        assert h.flags.owndata  # a host copy, not a map
        h[:] = 7
    np.testing.assert_array_equal(a.get(), 7)
