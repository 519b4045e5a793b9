"""Where a training step's time goes: load, point pyramid + targets, forward, loss, backward + Adam.

One process, the trainer's own pieces (``PairDataset`` with augmentation,
:func:`b23d.train_data.prepare_targets`, ``B23DNet``, ``B23DLoss``, Adam), on a prepared root's split. Prints
the median of each phase over the timed steps and, with ``--profile``, torch.profiler's table of the ops that
cost most (``--shapes`` groups them by input shape, which is how the slow reductions of docs/SPEED.md were
found).

    .venv/bin/python benchmarks/profile_step.py --data PREPARED_ROOT [--split train] [--threads 1]
        [--steps 8] [--precision fp32] [--profile] [--shapes]

For the wall time of a real ``b23d train`` (data loading, process layouts, a baseline checkout) use
``benchmarks/bench_cores.py``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

PHASES = ("load", "prepare", "forward", "loss", "backward+step")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, required=True, help="prepared root")
    parser.add_argument("--split", default="train")
    parser.add_argument("--preset", default="synth-small")
    parser.add_argument("--ablation", default="full")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=8, help="timed steps (after 3 untimed ones)")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "auto"])
    parser.add_argument("--profile", action="store_true", help="torch.profiler table of 3 more steps")
    parser.add_argument("--shapes", action="store_true", help="with --profile: group by input shape")
    parser.add_argument("--rows", type=int, default=40)
    parser.add_argument(
        "--allocator",
        default="tuned",
        choices=["tuned", "default"],
        help="b23d.allocator.tune_allocator or not",
    )
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    from b23d.allocator import tune_allocator
    from b23d.config import get_config
    from b23d.data import PairDataset
    from b23d.losses.total import B23DLoss
    from b23d.model.b23dnet import B23DNet
    from b23d.precision import resolve_precision
    from b23d.train_data import prepare_targets

    if args.allocator == "tuned":
        tune_allocator()
    config = get_config(args.preset, args.ablation)
    torch.manual_seed(0)
    precision = resolve_precision(args.precision, torch.device("cpu"))
    model = precision.prepare(B23DNet(config))
    criterion = B23DLoss(config)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    dataset = PairDataset(
        args.data, args.split, image_size=config.image_size, augment=True,
        max_points=config.point_backbone.max_points, seed=0,
    )  # fmt: skip
    model.train()

    def step(index: int) -> tuple[float, ...]:
        marks = [time.perf_counter()]
        sample = dataset[index % len(dataset)]
        marks.append(time.perf_counter())
        prepared = prepare_targets(config, sample)
        pyramid, targets = prepared if prepared is not None else (None, None)
        marks.append(time.perf_counter())
        with precision.autocast():
            output = model(sample, pyramid)
        marks.append(time.perf_counter())
        terms = criterion(output, sample) if targets is None else criterion(output, sample, targets)
        marks.append(time.perf_counter())
        optimizer.zero_grad(set_to_none=True)
        terms.total.backward()
        optimizer.step()
        marks.append(time.perf_counter())
        return tuple(b - a for a, b in zip(marks, marks[1:], strict=False))

    for index in range(3):
        step(index)
    rows = [step(index) for index in range(3, 3 + args.steps)]
    print(f"{args.preset} {args.ablation}, {args.threads} thread(s), {precision.describe()}, "
          f"{args.allocator} allocator, {args.steps} steps")  # fmt: skip
    for name, column in zip(PHASES, zip(*rows, strict=True), strict=True):
        print(f"  {name:<14} {1e3 * statistics.median(column):8.1f} ms")
    print(f"  {'step':<14} {1e3 * statistics.median(sum(row) for row in rows):8.1f} ms (median of sums)")

    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU], record_shapes=args.shapes) as prof:
            for index in range(3):
                step(index)
        table = prof.key_averages(group_by_input_shape=args.shapes).table(
            sort_by="self_cpu_time_total", row_limit=args.rows, max_name_column_width=48
        )
        print(table)


if __name__ == "__main__":
    main()
