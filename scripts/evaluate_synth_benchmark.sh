#!/usr/bin/env bash
# Measure the benchmark runs the way docs/RESULTS.md reports them:
#   bash scripts/evaluate_synth_benchmark.sh [ROOT]      (default ROOT: runs/synth-bench)
# 1. Test-split tables of full's and BL's final checkpoints, at their own (the reference's) fine threshold
#    and without it.
# 2. full against BL at the five newest steps both runs have checkpoints of (RR moves by several points
#    between checkpoints 500 steps apart, so one checkpoint per run would not do): b23d compare's paired
#    one-sided test, at the reference threshold.
# 3. Claim (a): the modality gap (MMD, t-SNE) along each run's five newest common checkpoints; claim (b):
#    the AUROC of patch variance for wrong coarse matches of full's final checkpoint.
# Two jobs at a time, one thread each (the machine has two cores); about 30 minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
root=${1:-runs/synth-bench}
out="$root/results"
mkdir -p "$out"
export OMP_NUM_THREADS=1
last() { ls "$1"/checkpoints/step-*.pt | sort | tail -1; }
evaluate() {  # checkpoint, output stem, extra args...
  local checkpoint=$1 stem=$2
  shift 2
  .venv/bin/b23d eval --checkpoint "$checkpoint" --data "$root/prepared" --split test --threads 1 \
    --json "$out/$stem.json" --no-progress "$@" > "$out/$stem.txt"
}
for run in full BL; do
  evaluate "$(last "$root/$run")" "eval-$run" &
  evaluate "$(last "$root/$run")" "eval-$run-nothreshold" --override matching__fine_min_similarity=0 &
  wait
done
steps=$(comm -12 <(ls "$root/full/checkpoints" | sort) <(ls "$root/BL/checkpoints" | sort) | tail -5)
for step in $steps; do
  for run in full BL; do
    evaluate "$root/$run/checkpoints/$step" "same-step-$run-${step%.pt}" &
  done
  wait
done
.venv/bin/b23d compare --names full BL --a "$out"/same-step-full-step-*.json --b "$out"/same-step-BL-step-*.json \
  --json "$out/compare-full-BL.json" > "$out/compare-full-BL.txt"
for run in full BL; do
  .venv/bin/python -m viz gap --checkpoints $(for step in $steps; do echo "$root/$run/checkpoints/$step"; done) \
    --data "$root/prepared" --split test --pairs 8 --out "$out/gap-$run.rrd" --json "$out/gap-$run.json" \
    > "$out/gap-$run.txt" &
done
wait
.venv/bin/python -m viz.uncertainty_auroc --checkpoint "$(last "$root/full")" --data "$root/prepared" \
  --split test --json "$out/auroc-full.json" > /dev/null
for run in full BL; do cat "$out/eval-$run.txt" "$out/eval-$run-nothreshold.txt"; done
cat "$out/compare-full-BL.txt" "$out"/gap-full.txt "$out"/gap-BL.txt "$out"/auroc-full.json
