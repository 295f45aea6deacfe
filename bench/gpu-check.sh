#!/usr/bin/env bash
# The GPU check: on a Linux machine with an NVIDIA (or other) GPU and only pip available, install
# focalsweep, run the kernel tests on the GPU and `focalsweep bench --size M` there, and write
# everything to one folder. Budget: under 10 minutes.
#
#   bash bench/gpu-check.sh OUT_DIR [DEVICE_PATTERN]      (pattern default: gpu)
#
# OUT_DIR receives: devices.json, tests.log (the kernel, FFT, PSF and solver tests on the GPU, in
# float32 and, where the GPU has it, float64), bench/ (focalsweep bench JSON + markdown + PNG,
# sizes M, the GPU beside the CPU's PoCL) and summary.md.
set -uo pipefail
out=${1:?usage: bash bench/gpu-check.sh OUT_DIR [DEVICE_PATTERN]}
pattern=${2:-gpu}
cd "$(dirname "$0")/.."
mkdir -p "$out"
export PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_INPUT=1 CI=true
start=$(date +%s)
python3 -m venv .venv-gpu
# nvcc on the machine would make pyvkfft build its CUDA backend: ask for the OpenCL one
VKFFT_BACKEND=opencl .venv-gpu/bin/pip install -q -e '.[test,vkfft]' > "$out/install.log" 2>&1 \
  || .venv-gpu/bin/pip install -q -e '.[test]' >> "$out/install.log" 2>&1
.venv-gpu/bin/focalsweep devices --json > "$out/devices.json" 2> "$out/devices.err"
echo "devices: $(.venv-gpu/bin/python -c "import json; print([d['label'] for d in json.load(open('$out/devices.json'))['devices']])")"
label=$(.venv-gpu/bin/python -c "from focalsweep.device import select_device; print(select_device('$pattern').info.label)") \
  || { echo "no device matches $pattern: see $out/devices.json" | tee "$out/summary.md"; exit 2; }
echo "GPU: $label"
timeout 300 .venv-gpu/bin/python -m pytest -q -p no:cacheprovider --devices "$pattern" \
  tests/test_solver_kernels.py tests/test_fft.py tests/test_psf.py tests/test_solve.py > "$out/tests.log" 2>&1
tests_rc=$?
timeout 240 .venv-gpu/bin/focalsweep bench --device "$pattern" --device pocl --size M --repeat 3 --out "$out/bench" \
  > "$out/bench.log" 2>&1
bench_rc=$?
{
  echo "# GPU check: $label"
  echo
  echo "- date $(date -u +%F' '%T) UTC; commit $(git rev-parse --short HEAD 2>/dev/null || echo '?'); wall $(( $(date +%s) - start )) s"
  echo "- tests (exit $tests_rc): $(tail -n 1 "$out/tests.log")"
  echo "- bench (exit $bench_rc): $(ls "$out"/bench/*.md 2>/dev/null | head -n 1)"
} > "$out/summary.md"
cat "$out/summary.md"
[ $tests_rc = 0 ] && [ $bench_rc = 0 ]
