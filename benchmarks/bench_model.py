"""Time, memory and FLOPs of the whole B2-3Dnet per pair, against this machine's dense-matmul FLOP/s.

Measures, each in a fresh subprocess so the peak-RSS delta belongs to one measurement:

- eval forward (``predict``: inference with PnP + RANSAC) for ``synth-small`` and ``paper-7scenes``;
- a training step (forward, loss, backward, Adam step) for ``synth-small``;
- per-stage forward times (hooks on the named submodules; the point pyramid is built outside them);
- FLOPs per pair (``torch.utils.flop_counter.FlopCounterMode``: matmuls and convolutions only, so
  KPConv's gathers and element-wise work are not counted) and the achieved fraction of the machine's
  ``torch.mm`` FLOP/s on 2048x2048, float32 and bf16, measured in the same run;
- with ``--eval-data``: ``b23d eval`` (:func:`b23d.evaluate.evaluate`: inference, PnP, metrics) per pair
  of a prepared split, ``--eval-checkpoint`` on it (defaults: the demo assets).

Then the speed targets (issue 13) against the figures of this run: the ``synth-small`` training step
<= 120 ms, the ``paper-7scenes`` forward (without PnP) <= 0.75 s at >= 25 % of this run's bf16 matmul
rate, ``b23d eval`` <= 0.15 s per pair. ``--precision`` (fp32 / bf16 / auto, :mod:`b23d.precision`)
applies to every measurement; the targets are meant for 2 threads on this machine's AMX cores.

Inputs are the synthetic plane scene of ``tests/test_model.py`` at each preset's image size and point
budget. The training step uses the project's total loss (:class:`b23d.losses.total.B23DLoss`, ground
truth built per step). Run it alone (wall times are only meaningful on an idle machine; CPU times are
printed too):

    PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_model.py [--device cuda] [--repeats 5] [--threads 2]
        [--precision auto] [--eval-data assets/demo] [--profile]

On a shared machine ``--threads 1`` gives the steadiest figures (a contended two-thread pool spins).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from b23d.model.b23dnet import STAGE_MODULES

ROOT = Path(__file__).resolve().parents[1]
STAGES = STAGE_MODULES


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def matmul_flops_per_second(
    device: str, size: int = 2048, repeats: int = 10, dtype: torch.dtype = torch.float32
) -> float:
    a = torch.randn(size, size, device=device, dtype=dtype)
    b = torch.randn(size, size, device=device, dtype=dtype)
    torch.mm(a, b)
    times = []
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        torch.mm(a, b)
        _sync(device)
        times.append(time.perf_counter() - start)
    return 2 * size**3 / statistics.median(times)


def _loss(sample, out, config):
    """The total training loss, targets included."""
    from b23d.losses.total import B23DLoss

    return B23DLoss(config)(out, sample).total


def eval_worker(checkpoint: str, data: str, device: str, precision: str, limit: int, solver: str) -> dict:
    """``b23d eval``'s per-pair time (inference, PnP, patch ground truth, metrics), first pair excluded."""
    from b23d.evaluate import evaluate

    overrides = {"pose__solver": solver} if solver else None
    cpu_start = time.process_time()
    result = evaluate(
        checkpoint, data, "test", device=device, limit=limit, progress=False, precision=precision,
        overrides=overrides,
    )  # fmt: skip
    cpu = (time.process_time() - cpu_start) / len(result.seconds)  # all pairs: the first one included
    timed = result.seconds[1:] or result.seconds
    return {
        "seconds": statistics.mean(timed),
        "median": statistics.median(timed),
        "pairs": len(timed),
        "cpu_seconds": cpu,
    }


def worker(preset: str, mode: str, device: str, repeats: int, profile: bool, precision: str) -> dict:
    sys.path.insert(0, str(ROOT))
    from b23d.model.b23dnet import build_model
    from b23d.precision import resolve_precision
    from tests.test_model import plane_pair

    torch.manual_seed(0)
    chosen = resolve_precision(precision, device)
    model = chosen.prepare(build_model(preset).to(device))
    height, width = model.config.image_size
    sample = plane_pair(height, width, num_points=model.config.point_backbone.max_points).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4, weight_decay=1e-6)

    stage_times: dict[str, list[float]] = {name: [] for name in STAGES}
    starts: dict[str, float] = {}
    for name in STAGES:
        module = getattr(model, name)
        if module is None:
            continue

        def pre(_m, _i, name=name):
            _sync(device)
            starts[name] = time.perf_counter()

        def post(_m, _i, _o, name=name):
            _sync(device)
            stage_times[name].append(time.perf_counter() - starts[name])

        module.register_forward_pre_hook(pre)
        module.register_forward_hook(post)

    def run() -> None:
        if mode == "predict":
            with chosen.autocast():
                model.predict(sample)
        else:
            model.train()
            optimizer.zero_grad()
            with chosen.autocast():
                output = model(sample)
            _loss(sample, output, model.config).backward()
            optimizer.step()

    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    run()  # warm-up
    for times in stage_times.values():
        times.clear()
    totals, cpu_totals = [], []
    for _ in range(repeats):
        _sync(device)
        start, cpu_start = time.perf_counter(), time.process_time()
        run()
        _sync(device)
        totals.append(time.perf_counter() - start)
        cpu_totals.append(time.process_time() - cpu_start)
    rss_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    counter = FlopCounterMode(display=False)
    with counter:
        run()
    result = {
        "preset": preset,
        "mode": mode,
        "seconds": statistics.median(totals),
        "cpu_seconds": statistics.median(cpu_totals),  # all threads; wall ~ this / threads when idle
        "stage_ms": {k: 1e3 * statistics.median(v) for k, v in stage_times.items() if v},
        "flops": counter.get_total_flops(),
        "peak_rss_delta_mb": (rss_after - rss_before) / 1024,  # ru_maxrss is in KiB on Linux
        "cuda_peak_mb": torch.cuda.max_memory_allocated() / 2**20 if device.startswith("cuda") else None,
        "points_per_level": model.predict(sample).point_pyramid.lengths,
        "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "precision": chosen.name,
    }
    if profile:
        from torch.profiler import ProfilerActivity
        from torch.profiler import profile as torch_profile

        with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
            run()
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15), file=sys.stderr)
    return result


TARGETS = {  # issue 13: (what, target, unit)
    "train": ("synth-small training step", 0.120, "s"),
    "forward": ("paper-7scenes forward (no PnP)", 0.75, "s"),
    "share": ("paper-7scenes FLOP rate / bf16 matmul", 0.25, "share"),
    "eval": ("b23d eval per pair", 0.15, "s"),
}


def _subprocess(args: argparse.Namespace, *worker_args: str) -> dict | None:
    command = [sys.executable, __file__, *worker_args, "--device", args.device, "--precision", args.precision]
    command += ["--repeats", str(args.repeats), "--threads", str(torch.get_num_threads())]
    command += ["--profile"] if args.profile else []
    command += ["--eval-limit", str(args.eval_limit), "--eval-solver", args.eval_solver]
    done = subprocess.run(command, capture_output=True, text=True, check=False, cwd=ROOT)
    if done.returncode != 0:
        print(f"{' '.join(worker_args)}: failed\n{done.stderr[-3000:]}")
        return None
    if args.profile:
        print(done.stderr)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "auto"])
    parser.add_argument("--eval-data", type=Path, default=None, help="prepared root: also time b23d eval")
    parser.add_argument("--eval-checkpoint", type=Path, default=ROOT / "assets" / "trained.safetensors")
    parser.add_argument("--eval-limit", type=int, default=9, help="pairs of the eval measurement")
    parser.add_argument(
        "--eval-solver", default="", choices=["", "opencv-p3p", "poselib"], help="default: the checkpoint's"
    )
    parser.add_argument("--skip-paper", action="store_true", help="leave out the paper-7scenes forward")
    parser.add_argument("--profile", action="store_true", help="print the top ops of each measurement")
    parser.add_argument("--worker", nargs=2, metavar=("PRESET", "MODE"), help=argparse.SUPPRESS)
    parser.add_argument("--eval-worker", nargs=2, metavar=("CKPT", "DATA"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.worker:
        result = worker(*args.worker, args.device, args.repeats, args.profile, args.precision)
        print(json.dumps(result))
        return
    if args.eval_worker:
        result = eval_worker(
            *args.eval_worker, args.device, args.precision, args.eval_limit, args.eval_solver
        )
        print(json.dumps(result))
        return

    peak = matmul_flops_per_second(args.device)
    peak_bf16 = matmul_flops_per_second(args.device, dtype=torch.bfloat16)
    print(f"device {args.device}, {torch.get_num_threads()} threads, torch {torch.__version__}, "
          f"--precision {args.precision}")  # fmt: skip
    print(f"dense matmul 2048^2: float32 {peak / 1e9:.1f} GFLOP/s, bf16 {peak_bf16 / 1e9:.1f} GFLOP/s")
    jobs = [("synth-small", "predict"), ("synth-small", "train")]
    if not args.skip_paper:
        jobs.append(("paper-7scenes", "predict"))
    measured: dict[str, float] = {}
    cpu: dict[
        str, float
    ] = {}  # CPU time of all threads: what an idle machine's wall time would be, x threads
    for preset, mode in jobs:
        r = _subprocess(args, "--worker", preset, mode)
        if r is None:
            continue
        label = "eval forward (predict)" if mode == "predict" else "training step"
        achieved = r["flops"] / r["seconds"]
        print(
            f"\n{preset} {label} [{r['precision']}]: {r['seconds'] * 1e3:.0f} ms/pair, "
            f"{r['flops'] / 1e9:.2f} GFLOP, {achieved / 1e9:.2f} GFLOP/s = {achieved / peak:.1%} of fp32 "
            f"matmul, {achieved / peak_bf16:.1%} of bf16, peak RSS +{r['peak_rss_delta_mb']:.0f} MB"
            + (f", CUDA peak {r['cuda_peak_mb']:.0f} MB" if r["cuda_peak_mb"] is not None else "")
        )
        print(
            f"  CPU time {r['cpu_seconds'] * 1e3:.0f} ms (all threads), {r['params_m']:.2f} M parameters, "
            f"points per level {r['points_per_level']}"
        )
        stages = ", ".join(f"{k} {v:.0f}" for k, v in r["stage_ms"].items())
        print(f"  forward stages (ms): {stages}")
        if (preset, mode) == ("synth-small", "train"):
            measured["train"], cpu["train"] = r["seconds"], r["cpu_seconds"]
        if preset == "paper-7scenes":
            pose = r["stage_ms"].get("pose_estimator", 0.0) / 1e3
            forward = r["seconds"] - pose
            measured["forward"], cpu["forward"] = forward, r["cpu_seconds"] - pose
            measured["share"] = r["flops"] / forward / peak_bf16
            cpu["share"] = r["flops"] / (cpu["forward"] / torch.get_num_threads()) / peak_bf16
    if args.eval_data is not None:
        r = _subprocess(args, "--eval-worker", str(args.eval_checkpoint), str(args.eval_data))
        if r is not None:
            measured["eval"], cpu["eval"] = r["seconds"], r["cpu_seconds"]
            solver = args.eval_solver or "the checkpoint's solver"
            print(
                f"\nb23d eval {args.eval_checkpoint.name} on {args.eval_data} ({solver}): "
                f"{r['seconds']:.3f} s per pair (mean of {r['pairs']}, median {r['median']:.3f})"
            )

    threads = torch.get_num_threads()
    print(f"\ntargets ({threads} threads, --precision {args.precision}; wall, then from CPU time / threads):")
    for key, value in measured.items():
        what, target, unit = TARGETS[key]
        if unit == "share":
            ok = value >= target
            print(
                f"  {what:<40} {value:>8.1%}  target >= {target:.0%}   {'met' if ok else 'MISSED'}   "
                f"(CPU-time based {cpu[key]:.1%})"
            )
        else:
            ok = value <= target
            print(
                f"  {what:<40} {value:>7.3f} s  target <= {target:.3f} s  {value / target:.2f}x of target  "
                f"{'met' if ok else 'MISSED'}   (CPU time / threads {cpu[key] / threads:.3f} s)"
            )


if __name__ == "__main__":
    main()
