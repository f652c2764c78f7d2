#!/usr/bin/env bash
# The GPU checks as one command for a machine with an NVIDIA GPU, where torch, triton,
# pybind11 and pytest are installed (no network needed): build the C++ kernels in
# place, run the op tests with the Triton kernels on CUDA (tests/conftest.py turns the
# interpreter on only without a GPU), then the timed targets
# (python -m mononerd.benchmarks.gpu). Logs go to $OUT (default: the current folder).
#
#   bash bench/gpu_check.sh
set -uo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-.}"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
status=0
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$out/gpu.txt"
python -c "import sys, torch, triton; print(sys.version.split()[0], torch.__version__, \
triton.__version__, torch.cuda.device_count(), 'device(s)')" | tee -a "$out/gpu.txt"
if ! python setup.py -q build_ext --inplace > "$out/build.log" 2>&1; then
  tail -30 "$out/build.log"; exit 1
fi
timeout 420 python -m pytest -q -p no:cacheprovider tests/ops -k "triton or cuda" \
  2>&1 | tee "$out/tests.log" | tail -25 || status=1
timeout 240 python -m mononerd.benchmarks.gpu 2>&1 | tee "$out/targets.txt" || status=1
exit "$status"
