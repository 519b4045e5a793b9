#!/usr/bin/env bash
# Measure the benchmark runs the way docs/RESULTS.md reports them:
#   bash scripts/evaluate_synth_benchmark.sh [ROOT]      (default ROOT: runs/synth-bench)
# Environment: FULL / BL name the run folders under ROOT (default full, BL); COMPARE_SPLIT the split of
# the five-step comparison (default test); NO_THRESHOLD=0 skips the tables without the fine threshold.
# 1. Test-split tables of full's and BL's final checkpoints, at their own (the reference's) fine threshold
#    and without it.
# 2. full against BL at the five newest steps both runs have checkpoints of (RR moves by several points
#    between checkpoints 500 steps apart, so one checkpoint per run would not do): b23d compare's paired
#    one-sided test, at the reference threshold.
# 3. Claim (a): the modality gap (MMD, t-SNE) along each run's five newest common checkpoints; claim (b):
#    the AUROC of patch variance for wrong coarse matches of full's final checkpoint.
# Two jobs at a time, one thread each (the machine has two cores); about 20-30 minutes. Results already
# in ROOT/results-FULL-BL/ are kept, so a rerun measures only what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
root=${1:-runs/synth-bench}
full=${FULL:-full}
bl=${BL:-BL}
compare_split=${COMPARE_SPLIT:-test}
out="$root/results-$full-$bl"
mkdir -p "$out"
export OMP_NUM_THREADS=1
last() { ls "$1"/checkpoints/step-*.pt | sort | tail -1; }
evaluate() {  # checkpoint, output stem, split, extra args...
  local checkpoint=$1 stem=$2 split=$3
  shift 3
  [[ -s "$out/$stem.json" ]] && return 0  # measured by an earlier run of this script
  .venv/bin/b23d eval --checkpoint "$checkpoint" --data "$root/prepared" --split "$split" --threads 1 \
    --json "$out/$stem.json" --no-progress "$@" > "$out/$stem.txt"
}
evaluate "$(last "$root/$full")" "eval-full" test &
evaluate "$(last "$root/$bl")" "eval-BL" test &
wait
if [[ ${NO_THRESHOLD:-1} != 0 ]]; then
  for run in "$full" "$bl"; do
    evaluate "$(last "$root/$run")" "eval-$run-nothreshold" test --override matching__fine_min_similarity=0 &
  done
  wait
fi
steps=$(comm -12 <(ls "$root/$full/checkpoints" | grep '\.pt$' | sort) \
  <(ls "$root/$bl/checkpoints" | grep '\.pt$' | sort) | tail -5)
for step in $steps; do
  evaluate "$root/$full/checkpoints/$step" "same-step-full-${step%.pt}" "$compare_split" &
  evaluate "$root/$bl/checkpoints/$step" "same-step-BL-${step%.pt}" "$compare_split" &
  wait
done
.venv/bin/b23d compare --names full BL --a "$out"/same-step-full-step-*.json --b "$out"/same-step-BL-step-*.json \
  --json "$out/compare-full-BL.json" > "$out/compare-full-BL.txt"
for pair in "full $full" "BL $bl"; do
  set -- $pair
  .venv/bin/python -m viz gap --checkpoints $(for step in $steps; do echo "$root/$2/checkpoints/$step"; done) \
    --data "$root/prepared" --split test --pairs 8 --out "$out/gap-$1.rrd" --json "$out/gap-$1.json" \
    > "$out/gap-$1.txt" &
done
wait
.venv/bin/python -m viz.uncertainty_auroc --checkpoint "$(last "$root/$full")" --data "$root/prepared" \
  --split test --json "$out/auroc-full.json" > /dev/null
cat "$out/eval-full.txt" "$out/eval-BL.txt"
cat "$out/compare-full-BL.txt" "$out"/gap-full.txt "$out"/gap-BL.txt "$out"/auroc-full.json
