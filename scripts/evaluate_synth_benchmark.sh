#!/usr/bin/env bash
# Measure the benchmark runs the way docs/RESULTS.md reports them:
#   bash scripts/evaluate_synth_benchmark.sh [ROOT]      (default ROOT: runs/synth-bench)
# Test-split tables of every run's final checkpoint (full, BL, and M1-M3 where they exist), with the
# reference's fine threshold and without it, a learning curve of full and BL (steps 2000 and 10000, no
# fine threshold), the modality gap (MMD, t-SNE) along their checkpoints, and the AUROC of patch
# variance for wrong coarse matches of the full run. full-patch (full continued from step 11949 with
# L_fine_patch, docs/RESULTS.md) is evaluated like the others, and against full at their last common step.
set -euo pipefail
cd "$(dirname "$0")/.."
root=${1:-runs/synth-bench}
out="$root/results"
mkdir -p "$out"
export OMP_NUM_THREADS=1
last() { ls "$1"/checkpoints/step-*.pt | sort | tail -1; }
runs=()
for run in full BL M1 M2 M3 full-patch; do [[ -d "$root/$run/checkpoints" ]] && runs+=("$run"); done
evaluate() {  # run, suffix, extra args...
  local run=$1 suffix=$2
  shift 2
  .venv/bin/b23d eval --checkpoint "$(last "$root/$run")" --data "$root/prepared" --split test \
    --json "$out/eval-$run$suffix.json" --no-progress "$@" > "$out/eval-$run$suffix.txt"
}
for run in "${runs[@]}"; do
  evaluate "$run" "" --cache "$out/cache" &
  evaluate "$run" "-nothreshold" --override matching__fine_min_similarity=0 &
  wait
done
# Learning curve of full and BL, without the fine threshold.
for step in 2000 10000; do
  for run in full BL; do
    ckpt=$(printf "%s/%s/checkpoints/step-%07d.pt" "$root" "$run" "$step")
    [[ -f "$ckpt" ]] || continue
    .venv/bin/b23d eval --checkpoint "$ckpt" --data "$root/prepared" --split test --no-progress \
      --override matching__fine_min_similarity=0 --json "$out/curve-$run-$step.json" > /dev/null &
  done
  wait
done
# full-patch against full at the five newest steps both have checkpoints of (RR moves by several points
# between checkpoints 500 steps apart, so one checkpoint per run would not do).
if [[ -d "$root/full-patch/checkpoints" ]]; then
  steps=$(comm -12 <(ls "$root/full/checkpoints" | sort) <(ls "$root/full-patch/checkpoints" | sort) | tail -5)
  for step in $steps; do
    for run in full full-patch; do
      .venv/bin/b23d eval --checkpoint "$root/$run/checkpoints/$step" --data "$root/prepared" --split test \
        --no-progress --override matching__fine_min_similarity=0 --json "$out/same-step-$run-${step%.pt}.json" \
        > /dev/null &
    done
    wait
  done
  .venv/bin/python benchmarks/fine_recall.py --data "$root/prepared" --split val \
    --checkpoints "$root/full/checkpoints/step-0011949.pt" "$root/full/checkpoints/$step" \
    "$root/full-patch/checkpoints/$step" > "$out/fine-recall.txt"
fi
for run in full BL; do
  .venv/bin/python -m viz gap --checkpoints $(ls "$root/$run"/checkpoints/step-*.pt | sort) \
    --data "$root/prepared" --split test --pairs 8 --out "$out/gap-$run.rrd" --json "$out/gap-$run.json" \
    > "$out/gap-$run.txt" &
done
wait
.venv/bin/python -m viz.uncertainty_auroc --checkpoint "$(last "$root/full")" --data "$root/prepared" \
  --split test --json "$out/auroc-full.json" > /dev/null
for run in "${runs[@]}"; do cat "$out/eval-$run.txt" "$out/eval-$run-nothreshold.txt"; done
if [[ -f "$out/fine-recall.txt" ]]; then
  .venv/bin/python benchmarks/summarize_evals.py "$out"/same-step-full-step-*.json
  .venv/bin/python benchmarks/summarize_evals.py "$out"/same-step-full-patch-step-*.json
  cat "$out/fine-recall.txt"
fi
cat "$out"/gap-full.txt "$out"/gap-BL.txt "$out"/auroc-full.json
