#!/usr/bin/env bash
# The generated benchmark of docs/RESULTS.md, built deterministically (same bytes for the same seeds):
#   bash scripts/make_synth_benchmark.sh [ROOT]      (default ROOT: runs/synth-bench)
# 7-Scenes layout at 320x240 (synth-small's input size): 20 training scenes, 2 validation scenes and
# 4 test scenes, each a different procedural room; validation and test rooms are never trained on.
set -euo pipefail
cd "$(dirname "$0")/.."
root=${1:-runs/synth-bench}
workers=${WORKERS:-2}
b23d=.venv/bin/b23d
common=(--layout 7scenes --out "$root/raw" --sequences 1 --width 320 --height 240 --workers "$workers")
[[ -e "$root/raw/train-19" ]] || $b23d synth "${common[@]}" --role train --scene-prefix train --scenes 20 --frames 625 --seed 100 --overwrite
[[ -e "$root/raw/val-01" ]] || $b23d synth "${common[@]}" --role val --scene-prefix val --scenes 2 --frames 250 --seed 200 --overwrite
[[ -e "$root/raw/test-03" ]] || $b23d synth "${common[@]}" --role test --scene-prefix test --scenes 4 --frames 250 --seed 300 --overwrite
$b23d prepare --dataset 7scenes --raw "$root/raw" --out "$root/prepared"
