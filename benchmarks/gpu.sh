#!/usr/bin/env bash
# The paper config's FPS per top-K on one CUDA GPU, in the paper's table form (top-K, params,
# FPS beside the paper's 6.4 / 6.0 / 5.5 FPS on an A100): batch 1 and 8, sparse execution,
# PyTorch eager, torch.compile and ONNX Runtime's CUDA execution provider, one interleaved
# `prismad bench fps` run (ratios within the run; random weights: speed does not depend on
# them except through top-2 routing).
#
#   benchmarks/gpu.sh [OUT_DIR]            # default benchmarks/results/gpu
#   PRECISION=bf16 benchmarks/gpu.sh       # torch rows under autocast bf16 (default fp32)
#   ITERS=50 BATCHES=1,8 benchmarks/gpu.sh
#
# From a fresh checkout: `make setup` (or `pip install -e '.[dev]'`) first; for the ONNX
# Runtime row the onnxruntime-gpu wheel must replace onnxruntime (`pip install
# onnxruntime-gpu`): without CUDAExecutionProvider the row is left out, saying so. Expect a few
# minutes: the ONNX export of the paper model (~1-4 min on the CPU side), torch.compile's
# first calls per batch size, then ITERS timed calls per row.
set -euo pipefail

cd "$(dirname "$0")/.."
OUT=${1:-benchmarks/results/gpu}
PY=${PY:-python}
if [ -x .venv/bin/python ] && [ "$PY" = python ]; then PY=.venv/bin/python; fi
ITERS=${ITERS:-30}
WARMUP=${WARMUP:-5}
BATCHES=${BATCHES:-1,8}
PRECISION=${PRECISION:-fp32}
mkdir -p "$OUT"

"$PY" - <<'EOF'
import sys
import torch
if not torch.cuda.is_available():
    sys.exit("benchmarks/gpu.sh: PyTorch sees no CUDA GPU (torch %s, CUDA build %s)"
             % (torch.__version__, torch.version.cuda))
print("GPU:", torch.cuda.get_device_name(0), "| torch", torch.__version__, "| CUDA", torch.version.cuda)
EOF

BACKENDS=torch,torch:compile
if "$PY" -c "import onnxruntime as o, sys; sys.exit(0 if 'CUDAExecutionProvider' in o.get_available_providers() else 1)"; then
  BACKENDS=$BACKENDS,onnx:cuda
else
  echo "onnxruntime has no CUDAExecutionProvider (pip install onnxruntime-gpu): no ONNX Runtime row" >&2
fi

nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv > "$OUT/nvidia_smi.csv" 2>/dev/null || true

"$PY" -m prismad.cli bench fps --config paper --device cuda --precision "$PRECISION" \
  --backend "$BACKENDS" --execution sparse --top-k 1,2,3 --batch-sizes "$BATCHES" \
  --parts model --iters "$ITERS" --warmup "$WARMUP" --block 5 --frames 4 --no-profile \
  --workdir runs/bench_gpu --note "benchmarks/gpu.sh, precision $PRECISION" \
  --json "$OUT/fps_paper_gpu.json" --markdown "$OUT/fps_paper_gpu.md"

echo "wrote $OUT/fps_paper_gpu.md (the paper's form is its first table)"
