#!/usr/bin/env bash
# The GPU checks as one command for a machine with an NVIDIA GPU where torch, triton,
# pybind11, setuptools, pytest, pytest-benchmark and hypothesis are installed (no network
# needed). First the timed targets (python -m mononerd.benchmarks.gpu: it needs no
# build), then the C++ kernels built in place and the Triton op tests on CUDA
# (tests/conftest.py turns the interpreter on only without a GPU). Logs go to $OUT
# (default: the current folder). About 1 minute for the targets; the tests compile
# about 130 kernel variants (~2 s each) before they run.
#
#   bash bench/gpu_check.sh            # both
#   bash bench/gpu_check.sh targets    # only the timed targets
#   bash bench/gpu_check.sh tests      # only the build and the tests
set -uo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-.}"
what="${1:-all}"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
status=0
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$out/gpu.txt"
python -c "import sys, torch, triton; print(sys.version.split()[0], torch.__version__, \
triton.__version__, torch.cuda.device_count(), 'device(s)')" | tee -a "$out/gpu.txt"
if [ "$what" != tests ]; then
  timeout 240 python -m mononerd.benchmarks.gpu 2>&1 | tee "$out/targets.txt" || status=1
fi
if [ "$what" != targets ]; then
  python -c "import setuptools, pybind11, pytest, pytest_benchmark, hypothesis" || exit 1
  if ! python setup.py -q build_ext --inplace > "$out/build.log" 2>&1; then
    tail -30 "$out/build.log"; exit 1
  fi
  timeout 480 python -m pytest -q -p no:cacheprovider -k "triton or cuda" \
    tests/ops/test_cuda.py tests/ops/test_volume_render.py tests/ops/test_frustum_sampling.py \
    tests/ops/test_triton_compile.py 2>&1 | tee "$out/tests.log" | tail -25 || status=1
fi
exit "$status"
