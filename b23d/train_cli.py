"""``b23d train``: the command line of :mod:`b23d.train` (arguments -> :class:`~b23d.train.TrainConfig`).

Every flag is checked before the trainer starts, so a mistake is one line, not a traceback; the trainer
itself, its run folder and its data are :mod:`b23d.train`, :mod:`b23d.run_folder` and
:mod:`b23d.train_data`. Imports :mod:`b23d.train` and the option helpers; nothing imports this module but
the ``b23d`` dispatcher (:mod:`b23d.cli`, by name).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch.distributed as dist

from b23d.checkpoint import CheckpointError
from b23d.config import parse_overrides
from b23d.options import add_device_argument, add_override_argument
from b23d.train import OPTIM_PRESETS, OptimConfig, TrainConfig, Trainer


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", required=True, help="model preset (b23d.config.PRESETS)")
    parser.add_argument("--data", required=True, type=Path, help="prepared data root (metadata/, data/)")
    parser.add_argument("--out", required=True, type=Path, help="run folder: metrics.jsonl, checkpoints/")
    parser.add_argument("--ablation", default="full", choices=["BL", "M1", "M2", "M3", "full"])
    parser.add_argument("--max-steps", type=int, default=None, help="stop after this many optimiser steps")
    parser.add_argument(
        "--time-limit",
        type=float,
        default=None,
        metavar="MINUTES",
        help="stop after this much wall time, with a final checkpoint",
    )
    parser.add_argument("--epochs", type=int, default=None, help="override the preset's number of epochs")
    parser.add_argument("--lr", type=float, default=None, help="override the preset's learning rate")
    parser.add_argument("--lr-decay", type=float, default=None, help="override the preset's per-epoch decay")
    parser.add_argument(
        "--warmup", type=int, default=None, metavar="STEPS", help="linear lr warm-up over this many steps"
    )
    parser.add_argument("--grad-clip", type=float, default=None, help="gradient norm clip (0: off)")
    parser.add_argument(
        "--fine-lr-scale",
        type=float,
        default=None,
        metavar="K",
        help="lr multiplier of the fine heads, the backbone decoders only the fine features use (1: off)",
    )
    parser.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    parser.add_argument(
        "--init-from",
        type=Path,
        default=None,
        metavar="CK",
        help="start from another run's checkpoint (state and step); only loss fields may differ",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint-every", type=int, default=500, metavar="N")
    parser.add_argument(
        "--keep-last",
        type=int,
        default=None,
        metavar="N",
        help="after each checkpoint delete all but the newest N (default: keep all)",
    )
    parser.add_argument(
        "--keep-every",
        type=int,
        default=None,
        metavar="K",
        help="with --keep-last, also keep every checkpoint whose step is a multiple of K",
    )
    add_device_argument(parser)
    parser.add_argument(
        "--callback",
        action="append",
        default=[],
        metavar="MODULE:FACTORY",
        help="observer called during training, e.g. viz.rerun.train_log:RerunTrainLogger",
    )
    add_override_argument(parser, "change one model config field, e.g. loss__overlap_radius_2d=4")
    parser.add_argument("--no-progress", action="store_true")
    add_compute_arguments(parser)


def add_compute_arguments(parser: argparse.ArgumentParser) -> None:
    """``--precision``, ``--threads`` and ``--workers`` (see TrainConfig)."""
    from b23d.precision import add_precision_argument

    add_precision_argument(parser)
    parser.add_argument(
        "--threads", type=int, default=None, help="intra-op threads per process (default: torch's)"
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=TrainConfig.workers,
        help="DataLoader workers preparing the next pair during the step (0: in-process)",
    )


def main(args: argparse.Namespace) -> int:
    from dataclasses import replace

    optim = OPTIM_PRESETS.get(args.preset, OptimConfig())
    if args.epochs is not None:
        optim = replace(optim, epochs=args.epochs)
    # flag -> (argparse name, OptimConfig field)
    optim_flags = {
        "--lr": ("lr", "lr"),
        "--lr-decay": ("lr_decay", "lr_decay"),
        "--warmup": ("warmup", "warmup_steps"),
        "--grad-clip": ("grad_clip", "grad_clip"),
        "--fine-lr-scale": ("fine_lr_scale", "fine_lr_scale"),
    }
    for flag, (dest, name) in optim_flags.items():
        value = getattr(args, dest)
        if value is None:
            continue
        if value < 0 or (flag in ("--lr", "--fine-lr-scale") and value == 0):
            kind = "positive" if flag in ("--lr", "--fine-lr-scale") else "non-negative"
            raise ValueError(f"{flag} must be {kind}, got {value}")
        optim = replace(optim, **{name: value})
    for name, value in (
        ("--max-steps", args.max_steps),
        ("--checkpoint-every", args.checkpoint_every),
        ("--keep-last", args.keep_last),
        ("--keep-every", args.keep_every),
    ):
        if value is not None and value <= 0:
            raise ValueError(f"{name} must be positive, got {value}")
    if args.keep_every is not None and args.keep_last is None:
        raise ValueError("--keep-every needs --keep-last (without it every checkpoint is kept)")
    config = TrainConfig(
        preset=args.preset,
        data=args.data,
        out=args.out,
        ablation=args.ablation,
        max_steps=args.max_steps,
        time_limit_minutes=args.time_limit,
        resume=args.resume,
        init_from=args.init_from,
        seed=args.seed,
        checkpoint_every=args.checkpoint_every,
        keep_last=args.keep_last,
        keep_every=args.keep_every,
        device=args.device,
        optim=optim,
        callbacks=tuple(args.callback),
        progress=not args.no_progress,
        model_overrides=parse_overrides(args.override),
        precision=args.precision,
        threads=args.threads,
        workers=args.workers,
    )
    try:
        trainer = Trainer(config)
        final = trainer.fit()
    except CheckpointError as error:
        raise ValueError(str(error)) from None
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    if final is not None:
        print(f"final checkpoint: {final}")
    return 0


__all__ = ["add_arguments", "add_compute_arguments", "main"]
