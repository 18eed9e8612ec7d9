#!/usr/bin/env bash
# Regenerate benchmarks/results/ on this machine (CPU). Run it on an otherwise idle machine:
# the figures are ratios within one run, but contention still widens their intervals.
#
#   benchmarks/run_results.sh [TINY_CHECKPOINT]      (default: checkpoints/tiny/stage3, the shipped model)
#
# PAPER=0 skips the paper config (its forward takes 10-20 s per frame on a 2-core CPU).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
CKPT=${1:-checkpoints/tiny/stage3}
OUT=benchmarks/results
WORK=${WORK:-runs/bench}
NOTE=${NOTE:-}
mkdir -p "$OUT"

# 1. FPS per backend / execution / top-K / batch size, full model and planning head (tiny),
#    on one thread (fps_tiny.*) and on two (fps_tiny_2threads.*)
for THREADS in 1 2; do
    NAME=fps_tiny$([ "$THREADS" = 1 ] || echo "_${THREADS}threads")
    "$BIN/prismad" bench fps --checkpoint "$CKPT" --backend torch,onnx --execution sparse,dense \
        --top-k 1,2,3 --batch-sizes 1,8 --iters "${ITERS:-100}" --warmup 5 --block 5 \
        --threads "$THREADS" --workdir "$WORK" ${NOTE:+--note "$NOTE"} \
        --json "$OUT/$NAME.json" --markdown "$OUT/$NAME.md" --plot "$OUT/$NAME.png"
done

# 2. Decode + resize of six 1600x900 JPEGs per decoder
"$BIN/prismad" bench preprocess --config tiny,paper --iters 30 \
    --json "$OUT/preprocess.json" --markdown "$OUT/preprocess.md"

# 3. The HTTP service (the shipped form: the tiny model exported to ONNX, sparse experts)
ONNX=$("$BIN/python" -c "import sys; from prismad.checkpoint import weights_hash; \
print('$WORK/model_' + weights_hash(sys.argv[1])[:12] + '_sparse.onnx')" "$CKPT")
"$BIN/prismad" bench http --serve "$ONNX" --backend onnx --concurrency 1,4,16 --duration-s 20 \
    --sequences 4 --frames 10 ${NOTE:+--note "$NOTE"} \
    --json "$OUT/http_tiny.json" --markdown "$OUT/http_tiny.md"

# 4. The paper config: the full model at batch 1, a few calls (each takes seconds); the planning
#    head alone at batch 1 and 8 (perception outputs of one rendered frame cached). Its ONNX
#    export takes ~4 min per execution mode on 2 cores (PAPER_BACKENDS=torch skips it).
if [ "${PAPER:-1}" != 0 ]; then
    "$BIN/prismad" bench fps --config paper --backend "${PAPER_BACKENDS:-torch,onnx}" \
        --execution sparse,dense \
        --parts model --top-k 1,2,3 --batch-sizes 1 --iters 3 --warmup 1 --block 1 --frames 2 \
        --scenes 1 --workdir "$WORK" ${NOTE:+--note "$NOTE"} \
        --json "$OUT/fps_paper.json" --markdown "$OUT/fps_paper.md" --plot "$OUT/fps_paper.png"
    "$BIN/prismad" bench fps --config paper --backend "${PAPER_BACKENDS:-torch,onnx}" \
        --execution sparse,dense --parts head --top-k 1,2,3 --batch-sizes 1,8 --iters 100 --warmup 5 --frames 1 \
        --scenes 1 --no-profile --workdir "$WORK" ${NOTE:+--note "$NOTE"} \
        --json "$OUT/fps_paper_head.json" --markdown "$OUT/fps_paper_head.md" \
        --plot "$OUT/fps_paper_head.png"
fi

# 5. The sequence store (memory vs a loopback Redis: needs redis-server) and Ray Serve replicas
#    (needs the 'ray' extra: make test-ray installs it); SCALE=0 skips both.
if [ "${SCALE:-1}" != 0 ]; then
    "$BIN/prismad" bench state ${NOTE:+--note "$NOTE"} \
        --json "$OUT/state_store.json" --markdown "$OUT/state_store.md"
    "$BIN/prismad" bench scale --duration-s 30 ${NOTE:+--note "$NOTE"} \
        --json "$OUT/ray_scale_tiny.json" --markdown "$OUT/ray_scale_tiny.md"
fi
