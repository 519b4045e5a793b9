"""Training throughput on this machine's cores: threads, DataLoader workers, DDP processes, compared.

Each configuration is a real ``b23d train`` run (a fresh subprocess, ``--max-steps`` steps on a prepared
root's train split) with a callback that timestamps every optimiser step; the time per *pair* is the
median step interval (after ``--warmup`` steps) divided by the number of DDP processes. Configurations
are interleaved round by round and each round's ratios are taken against that round's baseline
(``1 thread``), so that other users of the machine slow them alike; the spread over rounds says how noisy
the machine was.

    .venv/bin/python benchmarks/bench_cores.py --data PREPARED_ROOT [--preset synth-small]
        [--precision auto] [--steps 12] [--rounds 2] [--only NAME ...] [--baseline REV]

``--baseline REV`` also runs ``1 thread`` (and ``DDP 2x1`` when it is among the configurations) from a
``git worktree`` of REV, in the same rounds, and prints every configuration's speed-up against the
baseline's ``1 thread`` of its round too: the side-by-side figure of an optimisation.

Configurations: ``1 thread``, ``2 threads`` (intra-op; ``passive``: OMP_WAIT_POLICY=PASSIVE),
``1 thread + worker`` / ``2 threads + worker`` (a DataLoader worker loads the next pair and builds its
loss targets during the step), ``DDP 2x1`` (torchrun, two gloo processes of one thread each, each its
own pair per step).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLOCK_FILE = "step_clock.txt"

# name -> (processes, threads per process, DataLoader workers, extra environment)
CONFIGS: dict[str, tuple[int, int, int, dict[str, str]]] = {
    "1 thread": (1, 1, 0, {}),
    "2 threads": (1, 2, 0, {}),
    # OpenMP threads that sleep instead of spinning at each barrier: on a busy machine a spinning pool
    # waits for the descheduled thread while burning its own core.
    "2 threads passive": (1, 2, 0, {"OMP_WAIT_POLICY": "PASSIVE"}),
    "1 thread + worker": (1, 1, 1, {}),
    "2 threads + worker": (1, 2, 1, {}),
    "DDP 2x1": (2, 1, 0, {}),
}


class StepClock:
    """Training callback (``--callback bench_cores:StepClock``): one perf_counter line per step."""

    def __init__(self, run_dir: Path) -> None:
        self.path = Path(run_dir) / CLOCK_FILE

    def on_step(self, trainer, record, output, sample) -> None:
        with open(self.path, "a", encoding="utf-8") as handle:
            handle.write(f"{time.perf_counter()}\n")


def run_config(name: str, args: argparse.Namespace, workdir: Path, checkout: Path = ROOT) -> float:
    """Seconds per training pair of one configuration (one fresh run) of the code in ``checkout``."""
    processes, threads, workers, extra_env = CONFIGS[name]
    out = Path(tempfile.mkdtemp(dir=workdir, prefix=name.replace(" ", "_").replace("+", "") + "-"))
    train = ["-m", "b23d.cli", "train", "--preset", args.preset, "--data", str(args.data), "--out", str(out)]
    train += ["--max-steps", str(args.steps + args.warmup), "--checkpoint-every", "100000", "--no-progress"]
    train += ["--threads", str(threads), "--workers", str(workers), "--precision", args.precision]
    train += ["--callback", "bench_cores:StepClock"]
    if processes > 1:
        command = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
        command += ["--nproc-per-node", str(processes), *train]
    else:
        command = [sys.executable, *train]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), **extra_env}
    # The clock callback is this checkout's; the code under test is ``checkout``'s (first on the path).
    env["PYTHONPATH"] = os.pathsep.join([str(checkout), str(ROOT / "benchmarks"), env.get("PYTHONPATH", "")])
    done = subprocess.run(command, cwd=checkout, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"{name}: b23d train failed\n{done.stderr[-3000:]}")
    stamps = [float(line) for line in (out / CLOCK_FILE).read_text().split()]
    intervals = [b - a for a, b in zip(stamps[args.warmup - 1 :], stamps[args.warmup :], strict=False)]
    return statistics.median(intervals) / processes


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, required=True, help="prepared root with a train split")
    parser.add_argument("--preset", default="synth-small")
    parser.add_argument("--precision", default="auto", choices=["fp32", "bf16", "auto"])
    parser.add_argument("--steps", type=int, default=12, help="timed steps per run")
    parser.add_argument("--warmup", type=int, default=3, help="untimed first steps per run")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--only", nargs="+", choices=list(CONFIGS), default=list(CONFIGS))
    parser.add_argument("--baseline", metavar="REV", help="also time this git revision (a worktree)")
    args = parser.parse_args()
    args.data = args.data.resolve()  # runs start in the baseline's worktree too
    names = args.only if "1 thread" in args.only else ["1 thread", *args.only]
    baseline_names = [n for n in ("1 thread", "DDP 2x1") if n in names] if args.baseline else []

    print(f"{args.preset}, precision {args.precision}, {args.steps} timed steps after {args.warmup}, "
          f"{os.cpu_count()} CPUs visible; load average {os.getloadavg()[0]:.1f}")  # fmt: skip
    labels = [*(f"{args.baseline} {n}" for n in baseline_names), *names]
    seconds: dict[str, list[float]] = {label: [] for label in labels}
    ratios: dict[str, list[float]] = {label: [] for label in labels}
    against: dict[str, list[float]] = {label: [] for label in labels}
    with tempfile.TemporaryDirectory(prefix="bench_cores-") as workdir:
        checkout = _worktree(args.baseline, Path(workdir)) if args.baseline else None
        try:
            for round_index in range(args.rounds):
                for name in baseline_names:
                    seconds[f"{args.baseline} {name}"].append(run_config(name, args, Path(workdir), checkout))
                for name in names:
                    seconds[name].append(run_config(name, args, Path(workdir)))
                base = seconds[f"{args.baseline} 1 thread"][-1] if args.baseline else None
                for label in labels:
                    ratios[label].append(seconds["1 thread"][-1] / seconds[label][-1])
                    if base is not None:
                        against[label].append(base / seconds[label][-1])
                line = ", ".join(f"{n} {1e3 * seconds[n][-1]:.0f} ms" for n in labels)
                print(f"round {round_index + 1}: {line}; load average {os.getloadavg()[0]:.1f}")
        finally:
            if checkout is not None:
                subprocess.run(["git", "worktree", "remove", "--force", str(checkout)], cwd=ROOT, check=False)

    header = f"{'configuration':<28} {'ms / pair':>20} {'speed-up vs 1 thread':>24}"
    print("\n" + header + (f" {'vs ' + args.baseline + ' 1 thread':>26}" if args.baseline else ""))
    for label in labels:
        per_round = ", ".join(f"{r:.2f}" for r in ratios[label])
        times = ", ".join(f"{1e3 * s:.0f}" for s in seconds[label])
        versus = ", ".join(f"{r:.2f}" for r in against[label])
        print(f"{label:<28} {times:>20} {per_round:>24}" + (f" {versus:>26}" if args.baseline else ""))
    best = max(names, key=lambda n: statistics.median(ratios[n]))
    print(f"\nfastest: {best} (median speed-up {statistics.median(ratios[best]):.2f}x)")


def _worktree(revision: str, workdir: Path) -> Path:
    """A detached ``git worktree`` of ``revision`` under ``workdir``."""
    path = workdir / "baseline"
    done = subprocess.run(
        ["git", "worktree", "add", "--detach", str(path), revision], cwd=ROOT, capture_output=True, text=True
    )
    if done.returncode != 0:
        sys.exit(f"--baseline {revision}: {done.stderr.strip() or 'git worktree add failed'}")
    return path


if __name__ == "__main__":
    main()
