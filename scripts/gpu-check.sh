#!/usr/bin/env bash
# The device checks of a session that was lent a CUDA GPU (run from the repository root, on
# the GPU machine, with the project's environment already set up by `make .venv/.installed`):
# the Warp backend's GPU tests, the GPU benchmark with its stages, and the viewer streaming
# 1M particles on warp. Each step is time-limited so that one hang cannot eat the lease;
# figures go to stdout and, as JSON, under ${OUT:-gpu-check}/.
set -u -o pipefail
out="${OUT:-gpu-check}"
mkdir -p "$out"
py=.venv/bin/python
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true
status=0
timeout 240 "$py" -m pytest -q -m gpu tests/test_warp_backend.py tests/test_flip_warp.py \
    tests/test_accurate_warp.py \
    2>&1 | tail -25 || status=1
timeout 240 "$py" benchmarks/bench_gpu.py --sizes 100k,1M --stages --seconds 2 \
    --json "$out/bench_gpu.json" 2>&1 | tail -40 || status=1
timeout 120 "$py" benchmarks/bench_viewer.py --backend warp --sizes 1000000 --seconds 5 \
    --trials 3 --set solver=flip 2>&1 | tail -5 || status=1
exit $status
