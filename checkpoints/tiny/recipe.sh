#!/usr/bin/env bash
# The whole recipe of the shipped tiny models, resumable: run it again after an interruption
# and every finished step is skipped, an interrupted one continues from its last checkpoint.
#
#   bash checkpoints/tiny/recipe.sh [RUNS] [DATA]      (defaults: runs/see, synthetic)
#
# Steps (the schedule is fixed here, before training; the base planner's later cycles were added
# after the first schedule's train and val fit showed it underfit; nothing is picked by test):
#   1. perception + base planner on sequence lanes (8 scenes in parallel), 4 epochs, with query
#      denoising and dense image supervision (prismad/train/perception_aux.py); the planner
#      beside it has six plan modes per command, SparseDrive's (tiny's one regressed mode takes
#      the full L1 of every plan from the first step, and its gradient into perception cost
#      map mAP 0.25 -> 0.15 on val: docs/ARCHITECTURE.md, "Plan modes of the tiny config"); the head
#      steps re-fit the plan anchors for one mode on the frozen perception
#   2-4. perception frozen and cached: base planner 120 epochs in three cosine cycles of 30, 30
#      and 60 epochs (it also trains the intent tokens' status encoder; the paper-protocol model:
#      180 epochs, a fourth cycle of 60, see checkpoints/tiny/README.md), three experts 30
#      epochs, router
#      5 epochs; for the served model (tiny: causal ego status in the intent tokens) and the
#      paper-protocol model (configs/tiny_no_ego_status.json: no ego status anywhere), both
#      at lr 1e-3 given explicitly (the configs' "training" preset is tiny's too; the flag keeps the recipe self-contained)
#      from step 1's perception
#   5. the DiffusionDrive variant (configs/tiny_diffusion.json: truncated-diffusion planning
#      decoders, six anchors): the same three head steps on step 1's perception (DIFFUSION=0
#      skips it)
#   6. controls: a single planner with the mixture's planner budget (the served model's base
#      planner, 120 epochs, trained 30 more as the experts are: 150), and a router trained
#      without the learned noise (the fusion ablation's "gating" row)
set -euo pipefail
RUNS=${1:-runs/see}
DATA=${2:-synthetic}
P=${PRISMAD:-prismad}
T=${THREADS:-1}
CYCLES="30 30 60"  # the base planner's cosine cycles (epochs): the served model
NOEGO_CYCLES="30 30 60 60"  # the paper-protocol model (a fourth cycle: its val L2 still fell)
step() {  # step NAME CMD...: run CMD unless NAME is done; mark it done after
  local name=$1; shift
  if [[ -f "$RUNS/done/$name" ]]; then echo "recipe: $name done"; return; fi
  echo "recipe: $name"; "$@"; mkdir -p "$RUNS/done"; touch "$RUNS/done/$name"
}
heads() {  # heads CONFIG OUT [CYCLES]: steps 2-4 on step 1's frozen perception
  # CYCLES: the base planner's epochs per cosine cycle (default "30"; the served model
  # "30 30 60", the paper-protocol model "30 30 60 60"), each cycle continuing the last one's planner
  local cfg=$1 out=$2 cycles=${3:-30} init="$RUNS/stage1" n=0 dir name
  local last; last=$(wc -w <<< "$cycles")
  for epochs in $cycles; do
    n=$((n + 1))
    # the last cycle writes OUT/stage1 (the experts' start and the --stage1 baseline)
    if [[ $n == "$last" ]]; then dir=$out; else dir=$out/base$n; fi
    if [[ $last == 1 ]]; then name=$(basename "$out")-planner; else name=$(basename "$out")-planner-cycle$n; fi
    step "$name" $P train --config "$cfg" --data "$DATA" --stage 1 \
      --init "$init" --freeze-perception --epochs "$epochs" --lr 1e-3 --out "$dir" --threads "$T" --resume \
      --json "$dir/train_planner_stage1.json"
    init=$dir/stage1
  done
  step "$(basename "$out")-experts" $P train --config "$cfg" --data "$DATA" --stage 2 --init "$out/stage1" \
    --freeze-perception --epochs 30 --lr 1e-3 --out "$out" --threads "$T" --resume --json "$out/train_planner_stage2.json"
  step "$(basename "$out")-router" $P train --config "$cfg" --data "$DATA" --stage 3 --freeze-perception \
    --epochs 5 --lr 1e-3 --out "$out" --threads "$T" --resume --json "$out/train_planner_stage3.json"
}
step perception $P train --config tiny --plan-modes 6 --data "$DATA" --stage 1 --out "$RUNS" --lanes 8 --epochs 4 \
  --lr 1e-3 --threads "${PERCEPTION_THREADS:-1}" --resume --json "$RUNS/train_stage1.json"
if [[ "${PARALLEL:-1}" == 1 ]]; then  # the two variants side by side, one core each
  heads tiny "$RUNS/planner" "$CYCLES" & a=$!
  heads configs/tiny_no_ego_status.json "$RUNS/noego" "$NOEGO_CYCLES" & b=$!
  # wait for both (a failed variant does not orphan the other), then fail if either did
  ok=1; wait $a || ok=0; wait $b || ok=0
  if [[ $ok == 0 ]]; then echo "recipe: a variant's head steps failed (see above); run again to resume"; exit 1; fi
else
  heads tiny "$RUNS/planner" "$CYCLES"
  heads configs/tiny_no_ego_status.json "$RUNS/noego" "$NOEGO_CYCLES"
fi
if [[ "${DIFFUSION:-1}" == 1 ]]; then heads configs/tiny_diffusion.json "$RUNS/diffusion"; fi
if [[ "${CONTROLS:-1}" == 0 ]]; then echo "recipe: controls skipped (CONTROLS=0)"; exit 0; fi
step single150 $P train --config tiny --data "$DATA" --stage 1 --init "$RUNS/planner/stage1" --freeze-perception \
  --epochs 30 --lr 1e-3 --out "$RUNS/single150" --threads "$T" --resume
step gating $P train --config tiny --data "$DATA" --stage 3 --init "$RUNS/planner/stage2" --freeze-perception \
  --epochs 5 --fusion gating --out "$RUNS/gating" --threads "$T" --resume
echo "recipe: all done"
