#!/usr/bin/env bash
# Measure the benchmark runs the way docs/RESULTS.md reports them:
#   bash scripts/evaluate_synth_benchmark.sh [ROOT]      (default ROOT: runs/synth-bench)
# Test-split tables of the full and BL runs' final checkpoints, the modality gap (MMD, t-SNE) along the
# full run's checkpoints and of BL's last one, and the AUROC of patch variance for wrong coarse matches.
set -euo pipefail
cd "$(dirname "$0")/.."
root=${1:-runs/synth-bench}
out="$root/results"
mkdir -p "$out"
export OMP_NUM_THREADS=1
last() { ls "$1"/checkpoints/step-*.pt | sort | tail -1; }
full=$(last "$root/full")
bl=$(last "$root/BL")
.venv/bin/b23d eval --checkpoint "$full" --data "$root/prepared" --split test --json "$out/eval-full.json" \
  --cache "$out/cache" --no-progress > "$out/eval-full.txt" &
.venv/bin/b23d eval --checkpoint "$bl" --data "$root/prepared" --split test --json "$out/eval-BL.json" \
  --cache "$out/cache" --no-progress > "$out/eval-BL.txt" &
wait
.venv/bin/python -m viz gap --checkpoints $(ls "$root"/full/checkpoints/step-*.pt | sort) --data "$root/prepared" \
  --split test --pairs 8 --out "$out/gap-full.rrd" --json "$out/gap-full.json" > "$out/gap-full.txt" &
.venv/bin/python -m viz gap --checkpoints $(ls "$root"/BL/checkpoints/step-*.pt | sort) --data "$root/prepared" \
  --split test --pairs 8 --out "$out/gap-BL.rrd" --json "$out/gap-BL.json" > "$out/gap-BL.txt" &
.venv/bin/python -m viz.uncertainty_auroc --checkpoint "$full" --data "$root/prepared" --split test \
  --json "$out/auroc-full.json" > /dev/null &
wait
cat "$out"/eval-full.txt "$out"/eval-BL.txt "$out"/gap-full.txt "$out"/gap-BL.txt "$out"/auroc-full.json
