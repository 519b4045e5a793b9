"""Time, memory and FLOPs of the whole B2-3Dnet per pair, against this machine's dense-matmul FLOP/s.

Measures, each in a fresh subprocess so the peak-RSS delta belongs to one measurement:

- eval forward (``predict``: inference with PnP + RANSAC) for ``synth-small`` and ``paper-7scenes``;
- a training step (forward, loss, backward, Adam step) for ``synth-small``;
- per-stage forward times (hooks on the named submodules; the point pyramid is built outside them);
- FLOPs per pair (``torch.utils.flop_counter.FlopCounterMode``: matmuls and convolutions only, so
  KPConv's gathers and element-wise work are not counted) and the achieved fraction of the machine's
  ``torch.mm`` FLOP/s on 2048x2048 float32, measured in the same run.

Inputs are the synthetic plane scene of ``tests/test_model.py`` at each preset's image size and point
budget. The training step uses the project's total loss (:class:`b23d.losses.total.B23DLoss`, ground
truth built per step). Run it alone (wall times are only meaningful on an idle machine; CPU times are
printed too):

    .venv/bin/python benchmarks/bench_model.py [--device cuda] [--repeats 5] [--threads 1] [--profile]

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


def matmul_flops_per_second(device: str, size: int = 2048, repeats: int = 10) -> float:
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)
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


def worker(preset: str, mode: str, device: str, repeats: int, profile: bool) -> dict:
    sys.path.insert(0, str(ROOT))
    from b23d.model.b23dnet import build_model
    from tests.test_model import plane_pair

    torch.manual_seed(0)
    model = build_model(preset).to(device)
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
            model.predict(sample)
        else:
            model.train()
            optimizer.zero_grad()
            _loss(sample, model(sample), model.config).backward()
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
    }
    if profile:
        from torch.profiler import ProfilerActivity
        from torch.profiler import profile as torch_profile

        with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
            run()
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15), file=sys.stderr)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--profile", action="store_true", help="print the top ops of each measurement")
    parser.add_argument("--worker", nargs=2, metavar=("PRESET", "MODE"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.worker:
        print(json.dumps(worker(*args.worker, args.device, args.repeats, args.profile)))
        return

    peak = matmul_flops_per_second(args.device)
    print(f"device {args.device}, {torch.get_num_threads()} threads, torch {torch.__version__}")
    print(f"dense matmul 2048^2 float32: {peak / 1e9:.1f} GFLOP/s")
    jobs = [("synth-small", "predict", args.repeats), ("synth-small", "train", args.repeats)]
    jobs.append(("paper-7scenes", "predict", max(1, min(args.repeats, 2))))
    for preset, mode, repeats in jobs:
        command = [sys.executable, __file__, "--worker", preset, mode, "--device", args.device]
        command += ["--repeats", str(repeats)] + (["--profile"] if args.profile else [])
        command += ["--threads", str(torch.get_num_threads())]
        done = subprocess.run(command, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            print(f"{preset} {mode}: failed\n{done.stderr}")
            continue
        if args.profile:
            print(done.stderr)
        r = json.loads(done.stdout.strip().splitlines()[-1])
        label = "eval forward (predict)" if mode == "predict" else "training step"
        achieved = r["flops"] / r["seconds"]
        print(
            f"\n{preset} {label}: {r['seconds'] * 1e3:.0f} ms/pair, {r['flops'] / 1e9:.2f} GFLOP, "
            f"{achieved / 1e9:.2f} GFLOP/s = {achieved / peak:.1%} of matmul, "
            f"peak RSS +{r['peak_rss_delta_mb']:.0f} MB"
            + (f", CUDA peak {r['cuda_peak_mb']:.0f} MB" if r["cuda_peak_mb"] is not None else "")
        )
        print(
            f"  CPU time {r['cpu_seconds'] * 1e3:.0f} ms (all threads), {r['params_m']:.2f} M parameters, "
            f"points per level {r['points_per_level']}"
        )
        stages = ", ".join(f"{k} {v:.0f}" for k, v in r["stage_ms"].items())
        print(f"  forward stages (ms): {stages}")


if __name__ == "__main__":
    main()
