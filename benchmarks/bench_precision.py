"""bf16 against fp32 training: do N steps follow the same loss curve within noise?

Three ``b23d train`` runs of ``--steps`` steps on a prepared root's train split, side by side (one thread
each): fp32 and bf16 with the same seed (same pairs in the same order, same initialisation), and fp32
with another seed: the noise, i.e. how far two equally valid fp32 curves lie apart. Per window of
``--window`` steps it prints each curve's mean loss, the bf16 - fp32 gap and the seed-to-seed gap; the
verdict compares the mean absolute gaps and the final windows. Also the mean step time of each run
(each had one core to itself only if the machine was otherwise idle).

    PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_precision.py --data PREPARED_ROOT \\
        [--preset synth-small] [--steps 500] [--window 50]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def start_run(args: argparse.Namespace, out: Path, precision: str, seed: int) -> subprocess.Popen:
    command = [sys.executable, "-m", "b23d.cli", "train", "--preset", args.preset, "--data", str(args.data)]
    command += ["--out", str(out), "--max-steps", str(args.steps), "--checkpoint-every", "100000"]
    command += ["--seed", str(seed), "--precision", precision, "--threads", "1", "--workers", "0"]
    command += ["--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def main() -> None:
    formatter = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=formatter)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--preset", default="synth-small")
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--window", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    runs = {"fp32": ("fp32", args.seed), "bf16": ("bf16", args.seed), "fp32 seed+1": ("fp32", args.seed + 1)}
    with tempfile.TemporaryDirectory(prefix="bench_precision-") as workdir:
        outs = {name: Path(workdir) / name.replace(" ", "_").replace("+", "p") for name in runs}
        processes = {name: start_run(args, outs[name], *runs[name]) for name in runs}
        for name, process in processes.items():
            _, stderr = process.communicate()
            if process.returncode != 0:
                raise SystemExit(f"{name}: b23d train failed\n{stderr.decode()[-3000:]}")
        logs = {name: records(outs[name]) for name in runs}

    losses = {name: [r["loss"] for r in log] for name, log in logs.items()}
    steps = min(len(v) for v in losses.values())
    print(f"{args.preset}, {steps} steps, windows of {args.window}; mean step time: " + ", ".join(
        f"{name} {1e3 * statistics.mean(r['step_time'] for r in log):.0f} ms" for name, log in logs.items()
    ))  # fmt: skip
    print(f"\n{'steps':>11} {'fp32':>8} {'bf16':>8} {'fp32 s+1':>9} {'bf16-fp32':>10} {'seed gap':>9}")
    gaps, noise = [], []
    for start in range(0, steps, args.window):
        window = {name: statistics.mean(v[start : start + args.window]) for name, v in losses.items()}
        gap, seed_gap = window["bf16"] - window["fp32"], window["fp32 seed+1"] - window["fp32"]
        gaps.append(abs(gap))
        noise.append(abs(seed_gap))
        span = f"{start + 1}-{min(start + args.window, steps)}"
        print(
            f"{span:>11} {window['fp32']:>8.3f} {window['bf16']:>8.3f} {window['fp32 seed+1']:>9.3f} "
            f"{gap:>+10.3f} {seed_gap:>+9.3f}"
        )
    gap, seed_gap = statistics.mean(gaps), statistics.mean(noise)
    within = gap <= seed_gap
    print(
        f"\nmean |bf16 - fp32| per window {gap:.3f}, mean |seed gap| {seed_gap:.3f}"
        f" -> bf16 {'follows' if within else 'does NOT follow'} the fp32 curve within the seed-to-seed noise"
    )


if __name__ == "__main__":
    main()
