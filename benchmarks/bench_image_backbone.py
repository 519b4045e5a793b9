"""Time the image backbone (ResNet-FPN) per base width, optionally against an older revision of it.

    .venv/bin/python benchmarks/bench_image_backbone.py [--bases 16 32 64] [--size 240 320]
        [--paper] [--bf16] [--baseline REV] [--repeats 5] [--threads 1] [--cpu-time]

For each base width: the eval forward (no grad) and a training step (train-mode forward + backward of a
loss on both outputs), best of N, plus the forward's GFLOP (convolutions, from
``torch.utils.flop_counter``: a figure that does not depend on how busy the machine is). ``--bf16``
adds the same under bfloat16 autocast with channels_last tensors. ``--paper`` adds the paper size
(480x640, base 128, forward only). ``--baseline REV`` also times ``b23d/model/image_backbone.py`` as it
was at git revision REV (the pre-2D3D-MATR design: ``channels=(b, 2b, 4b)``, half-resolution fine head),
built at the same widths with that revision's preset block counts and GroupNorm groups.
The fine output width equals the base width, as in the reference (128 / 128).
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from contextlib import nullcontext
from pathlib import Path

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from b23d.model.image_backbone import ImageBackbone

CLOCK = time.perf_counter
ROOT = Path(__file__).resolve().parents[1]


def _best_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = CLOCK()
        fn()
        times.append(CLOCK() - start)
    return min(times)  # the least disturbed run: the machine is shared


def _baseline_class(revision: str) -> type[nn.Module]:
    """ImageBackbone from ``b23d/model/image_backbone.py`` at ``revision`` (it imports only torch)."""
    try:
        source = subprocess.run(
            ["git", "show", f"{revision}:b23d/model/image_backbone.py"],
            cwd=ROOT,
            check=True,
            capture_output=True,
            text=True,
        ).stdout
    except subprocess.CalledProcessError as error:
        sys.exit(f"--baseline {revision}: {error.stderr.strip() or 'git show failed'}")
    path = Path(tempfile.mkdtemp()) / "baseline_image_backbone.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("baseline_image_backbone", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.ImageBackbone


def _build(kind: str, base: int, baseline: type[nn.Module] | None) -> nn.Module:
    torch.manual_seed(0)
    if kind == "new":
        return ImageBackbone(1, base, base)
    # The old presets: synth-small used 8 GroupNorm groups, the paper sizes 32; blocks (1, 2, 2).
    return baseline(1, (base, 2 * base, 4 * base), base, 8 if base < 128 else 32, (1, 2, 2))


def bench(
    kind: str,
    base: int,
    size: tuple[int, int],
    repeats: int,
    baseline: type[nn.Module] | None,
    bf16: bool,
    train: bool,
) -> str:
    model = _build(kind, base, baseline)
    image = torch.randn(1, 1, *size)
    grid = (size[0] // 20, size[1] // 20)  # the 20 px coarse patch grid
    context = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else nullcontext()
    if bf16:
        model = model.to(memory_format=torch.channels_last)
        image = image.to(memory_format=torch.channels_last)

    def forward() -> None:
        with torch.no_grad(), context:
            model(image, grid)

    def step() -> None:
        with context:
            coarse, fine = model(image, grid)
            loss = coarse.float().square().mean() + fine.float().square().mean()
        model.zero_grad(set_to_none=True)
        loss.backward()

    model.eval()
    t_forward = _best_time(forward, repeats)
    counter = FlopCounterMode(display=False)
    with counter:
        forward()
    params = sum(p.numel() for p in model.parameters()) / 1e6
    line = (
        f"{kind:3s} base {base:3d} {size[0]}x{size[1]} {'bf16+CL' if bf16 else 'fp32   '} "
        f"{params:6.2f} M params, {counter.get_total_flops() / 1e9:6.2f} GFLOP fwd | "
        f"eval forward {1e3 * t_forward:8.1f} ms"
    )
    if train:
        model.train()
        line += f" | train fwd+bwd {1e3 * _best_time(step, repeats):8.1f} ms"
    return line


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bases", nargs="+", type=int, default=[16, 32, 64])
    parser.add_argument("--size", nargs=2, type=int, default=[240, 320], metavar=("H", "W"))
    parser.add_argument("--paper", action="store_true", help="also 480x640 at base 128, forward only")
    parser.add_argument("--bf16", action="store_true", help="also bfloat16 autocast + channels_last")
    parser.add_argument("--baseline", metavar="REV", help="also time the backbone of this git revision")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--cpu-time", action="store_true", help="time with the process CPU clock")
    args = parser.parse_args()
    global CLOCK
    if args.cpu_time:
        CLOCK = time.process_time
    torch.set_num_threads(args.threads)
    baseline = _baseline_class(args.baseline) if args.baseline else None
    kinds = ["old", "new"] if baseline else ["new"]
    clock = "process CPU time" if args.cpu_time else "wall time"
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, best of {args.repeats}, {clock}")
    runs = [(base, tuple(args.size), False, True) for base in args.bases]
    if args.bf16:
        runs += [(base, tuple(args.size), True, True) for base in args.bases]
    if args.paper:
        runs.append((128, (480, 640), False, False))
    for base, size, bf16, train in runs:
        for kind in kinds:
            print(bench(kind, base, size, args.repeats, baseline, bf16, train), flush=True)


if __name__ == "__main__":
    main()
