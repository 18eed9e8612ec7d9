#!/usr/bin/env bash
# Every table of the README's training, ablation and closed-loop sections, from the runs of
# checkpoints/tiny/recipe.sh:
#
#   bash checkpoints/tiny/evaluate.sh [RUNS] [DATA]     (defaults: runs/see, synthetic)
#
# Writes benchmarks/results/eval_tiny_*.{json,md}, closed_loop_tiny.{json,md} and docs/eval/.
set -euo pipefail
RUNS=${1:-runs/see}
DATA=${2:-synthetic}
P=${PRISMAD:-prismad}
OUT=benchmarks/results
mkdir -p "$OUT" docs/eval
S=$RUNS/planner/stage3
# the served model (causal ego status in the intent tokens), with every baseline
$P eval --checkpoint "$S" --data "$DATA" --split val --baselines --stage1 "$RUNS/planner/stage1" \
  --plot docs/eval --json "$OUT/eval_tiny_val.json"
for split in test turning; do
  $P eval --checkpoint "$S" --data "$DATA" --split $split --baselines --stage1 "$RUNS/planner/stage1" \
    --json "$OUT/eval_tiny_$split.json"
done
# the paper's claim: the mixture against one planner with the mixture's planner budget, and
# the expert / fusion / top-K ablations (with the recipe's controls; CONTROLS=0 skips them)
if [[ -d "$RUNS/single150/stage1" && -d "$RUNS/gating/stage3" ]]; then
  $P eval --checkpoint "$S" --data "$DATA" --split test --baselines --stage1 "$RUNS/single150/stage1" \
    --json "$OUT/eval_tiny_test_single150.json"
  # val: the ablation tables, with the single planner as the stage-1 row
  $P eval --checkpoint "$S" --data "$DATA" --split val --ablations --gating-checkpoint "$RUNS/gating/stage3" \
    --baselines --stage1 "$RUNS/single150/stage1" --json "$OUT/ablations_tiny_val.json"
else
  echo "evaluate: no controls in $RUNS (recipe CONTROLS=0): single-planner and ablation tables skipped"
fi
# the experts' ego tokens (the paper's Fig. 2)
$P eval --checkpoint "$S" --data "$DATA" --split val --tsne docs/eval/tsne_experts.png --json "$OUT/tsne_tiny_val.json"
# the paper protocol: no ego status at all
for split in val test; do
  $P eval --checkpoint "$RUNS/noego/stage3" --data "$DATA" --split $split --baselines \
    --stage1 "$RUNS/noego/stage1" --json "$OUT/eval_tiny_no_ego_status_$split.json"
done
# closed loop (NeuroNCAP-style scenarios, never trained on)
$P closed-loop --checkpoint "$S" --stage1 "$RUNS/planner/stage1" --top-k 1,2,3 \
  --scenarios stationary,frontal,side --runs 3 --seed 0 --json "$OUT/closed_loop_tiny.json" \
  --markdown "$OUT/closed_loop_tiny.md" --plot docs/
