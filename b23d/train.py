"""The trainer behind ``b23d train``: training on one process or many (``torchrun``), resumable bit-for-bit.

Reproducibility: the epoch's sample order comes from a seeded ``DistributedSampler`` (one replica when
not distributed), the dataset's augmentation is seeded per (seed, epoch, index), and the checkpoint keeps
the model's RNG state (the uncertainty layer samples in training), so ``--resume`` after a kill continues
with the losses the uninterrupted run would have had.

Distributed: under ``torchrun`` the same command trains with DistributedDataParallel (gloo on CPU, nccl
on GPU); every rank sees its shard of the epoch; only rank 0 logs and writes checkpoints.

A run folder stays truthful across restarts: ``metrics.jsonl`` is cut back to the step a run continues
from (a killed run's steps after its last checkpoint are redone, not repeated); ``--resume`` refuses a
command whose seed or optimiser settings differ from those the run was started with (the checkpoint's
would silently stay in force); a fresh start into a folder that already holds checkpoints is refused.
``--keep-last N`` deletes all but the newest N checkpoints after each save, except those whose step is a
multiple of ``--keep-every K`` (kept for learning curves). Only files named ``step-<number>.pt`` are
checkpoints; anything else in ``checkpoints/`` is left alone.

This module is the trainer (:class:`Trainer`, :class:`TrainConfig`, :class:`OptimConfig`, :func:`run`);
the run folder's housekeeping is :mod:`b23d.run_folder`, the pairs with their loss targets built ahead
:mod:`b23d.train_data`, the command line :mod:`b23d.train_cli`. It imports those two and the rest of
``b23d`` below it (the data, losses and model when a :class:`Trainer` is built), never the command line.
"""

from __future__ import annotations

import functools
import importlib
import json
import math
import os
import random
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler

from b23d.checkpoint import (
    Checkpoint,
    CheckpointError,
    check_compatible,
    load_checkpoint,
    load_model_state,
)
from b23d.checkpoint_format import save_checkpoint
from b23d.config import ModelConfig, config_diff, get_config
from b23d.device import pick_device
from b23d.fileio import leftover_temporaries
from b23d.run_folder import latest_checkpoint, prune_checkpoints, stray_checkpoint_names, truncate_metrics
from b23d.train_data import PreparedPairs, prepare_targets, single_threaded_worker

# TrainConfig fields (dotted into ``optim``) that a resumed run takes from its checkpoint whatever the
# command says: the optimiser's state holds the learning-rate schedule, the data order follows the seed.
RESUME_FIXED = (
    "preset",
    "ablation",
    "seed",
    "optim.lr",
    "optim.weight_decay",
    "optim.lr_decay",
    "optim.grad_clip",
    "optim.warmup_steps",
    "optim.fine_lr_scale",
)


@dataclass(frozen=True)
class OptimConfig:
    """Optimiser and schedule. The reference: Adam 1e-4, weight decay 1e-6, x0.95 per epoch, 20 epochs."""

    lr: float = 1e-4
    weight_decay: float = 1e-6
    lr_decay: float = 0.95  # StepLR gamma, applied once per epoch
    epochs: int = 20
    grad_clip: float = 0.0  # 0: off (the reference does not clip)
    # Linear warm-up over the first N optimiser steps of a run (0: off, the reference): lr * (k + 1) / N
    # at the run's k-th step, then the per-epoch decay as before.
    warmup_steps: int = 0
    # lr multiplier of the fine heads (B23DNet.fine_head_parameters: the backbones' decoders below the
    # coarse level and their output projections, which only the fine features depend on); 1: one group.
    fine_lr_scale: float = 1.0


# Per-preset optimiser defaults; the paper presets keep the reference's. synth-small: the reference's lr and
# decay with gradient clipping at norm 10 (benchmarks/recipe_study.py, docs/RESULTS.md: from the collapsed
# step-8008 weights, 600 steps, val PIR 0.487 -> 0.522 with clipping, and with it fine IR 0.043 -> 0.061 on
# top of the loss changes in b23d.config; lr 5e-4 with warm-up lost PIR, 0.433, and fine IR). Its earlier
# lr 5e-4 was chosen for a from-scratch start, which these figures do not cover. Continuing a run past
# step 15.5k (the fifth sitting), --lr 3e-5 beat 1e-4: paired over the same 300 training pairs, in-patch
# recall +0.0053 +- 0.0011 and L_coarse -0.0023 +- 0.0002, and val PIR 0.596 against 0.531; the fine heads
# at 5x or 20x the lr (--fine-lr-scale) lost in-patch recall (-0.008, -0.022). The lr is left at 1e-4 for a
# run from scratch, which that study does not cover; the continuation passes --lr (docs/RESULTS.md). From
# step 20.5k (the sixth sitting), --lr 1e-5 beat 3e-5 by +0.0020 +- 0.0008 in-patch recall, and
# L_fine_patch at weight 4 added +0.0017 +- 0.0005 on top (--override loss__fine_patch_weight=4.0).
OPTIM_PRESETS: dict[str, OptimConfig] = {
    "paper-rgbdv2": OptimConfig(),
    "paper-7scenes": OptimConfig(),
    "synth-small": OptimConfig(lr=1e-4, lr_decay=0.95, epochs=100, grad_clip=10.0),
}


@dataclass
class TrainConfig:
    preset: str
    data: Path
    out: Path
    ablation: str = "full"
    max_steps: int | None = None
    resume: bool = False
    # Start a new run from another run's checkpoint (weights, optimiser, schedule, RNG, step), e.g. to
    # continue under another loss; only ``loss`` fields may differ. ``resume`` takes precedence once this
    # run has checkpoints of its own. A weights-only export (the assets' .safetensors) gives its weights
    # and step only: the optimiser, the schedule and the RNG start fresh (the schedule at this run's lr).
    init_from: Path | None = None
    seed: int = 0
    checkpoint_every: int = 500
    keep_last: int | None = None  # prune to the newest N checkpoints (None: keep all)
    keep_every: int | None = None  # ... but never one whose step is a multiple of this
    device: str = "auto"
    optim: OptimConfig = field(default_factory=OptimConfig)
    max_bad_steps: int = 20  # consecutive non-finite losses before training stops
    time_limit_minutes: float | None = None  # stop (with a final checkpoint) after this much wall time
    callbacks: tuple[str, ...] = ()  # "module:factory" specs, e.g. the viz package's Rerun logger
    progress: bool = True
    model_overrides: dict[str, Any] = field(default_factory=dict)
    # Compute (see _setup_compute / _training_pairs): autocast precision, intra-op threads per process
    # (None: torch's default), and DataLoader workers that load the next pair and build its loss targets
    # while the current step runs (0: in the training process, between steps). Measured on 2 cores
    # (benchmarks/bench_cores.py, docs/SPEED.md): a worker made synth-small's step 8 % slower, two
    # threads 1.4x faster on a quiet machine and 2x slower on a busy one; two DDP processes of one
    # thread (torchrun) 1.2x faster per pair, reliably.
    precision: str = "fp32"
    threads: int | None = None
    workers: int = 0


class TrainCallback(Protocol):
    """Hooks through which outside code (the viz package) observes training; every method is optional."""

    def on_start(self, trainer: Trainer) -> None: ...
    def on_step(self, trainer: Trainer, record: dict[str, float], output: Any, sample: Any) -> None: ...
    def on_checkpoint(self, trainer: Trainer, path: Path) -> None: ...
    def on_end(self, trainer: Trainer) -> None: ...


class TrainingError(RuntimeError):
    """Training cannot go on (persistent non-finite losses, an incompatible checkpoint, ...)."""


def _distributed_env() -> tuple[int, int, int]:
    return (
        int(os.environ.get("RANK", 0)),
        int(os.environ.get("WORLD_SIZE", 1)),
        int(os.environ.get("LOCAL_RANK", 0)),
    )


def _rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "python": list(random.getstate()[1]), "numpy": None}
    np_state = np.random.get_state()  # noqa: NPY002 - libraries may draw from the global stream
    state["numpy"] = {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2])}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate((3, tuple(int(x) for x in state["python"]), None))
    keys = state["numpy"]["keys"].numpy().astype(np.uint32)
    np.random.set_state(("MT19937", keys, state["numpy"]["pos"], 0, 0.0))  # noqa: NPY002
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _resume_conflicts(saved: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """``name: saved -> asked`` for every RESUME_FIXED field the command changes."""

    def get(config: dict[str, Any], dotted: str) -> Any:
        value: Any = config
        for key in dotted.split("."):
            value = value.get(key) if isinstance(value, dict) else None
        return value

    return [
        f"{name.split('.')[-1]} {get(saved, name)!r} -> {get(current, name)!r}"
        for name in RESUME_FIXED
        if get(saved, name) is not None and get(saved, name) != get(current, name)
    ]


def _load_callbacks(specs: tuple[str, ...], run_dir: Path) -> list[Any]:
    callbacks = []
    for spec in specs:
        module_name, _, attr = spec.partition(":")
        if not attr:
            raise ValueError(f"--callback {spec!r}: expected 'module:factory'")
        try:
            factory = getattr(importlib.import_module(module_name), attr)
        except (ImportError, AttributeError) as error:
            raise ValueError(f"--callback {spec!r}: cannot load ({error})") from None
        callbacks.append(factory(run_dir))
    return callbacks


class Trainer:
    """Owns the model, the optimiser, the data order and the checkpoints of one training run."""

    def __init__(self, config: TrainConfig) -> None:
        from b23d.data import PairDataset
        from b23d.losses.total import B23DLoss
        from b23d.model.b23dnet import B23DNet

        self.config = config
        self.rank, self.world_size, local_rank = _distributed_env()
        self.distributed = self.world_size > 1
        self.device = pick_device(config.device, local_rank)
        if self.distributed and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        self.is_main = self.rank == 0
        self.run_dir = Path(config.out)
        self._setup_compute()

        self.model_config: ModelConfig = get_config(config.preset, config.ablation, **config.model_overrides)
        torch.manual_seed(config.seed)
        random.seed(config.seed)
        np.random.seed(config.seed)  # noqa: NPY002 - seeds the global stream libraries may use
        self.model = self.precision.prepare(B23DNet(self.model_config).to(self.device))
        self.criterion = B23DLoss(self.model_config)
        self.optimizer = torch.optim.Adam(
            self._parameter_groups(), lr=config.optim.lr, weight_decay=config.optim.weight_decay
        )
        self._fine_group = len(self.optimizer.param_groups) == 2  # --fine-lr-scale: its lr is logged too
        self.scheduler = torch.optim.lr_scheduler.StepLR(
            self.optimizer, step_size=1, gamma=config.optim.lr_decay
        )
        self.dataset = PairDataset(
            config.data,
            "train",
            image_size=self.model_config.image_size,
            augment=True,
            max_points=self.model_config.point_backbone.max_points,
            seed=config.seed,
        )
        self.sampler = DistributedSampler(
            self.dataset, num_replicas=self.world_size, rank=self.rank, shuffle=True, seed=config.seed
        )
        self.step = 0
        self.epoch = 0
        self.start_step = 0  # where this run's warm-up counts from (a fresh start from --init-from)
        self.bad_steps_total = 0
        self._bad_streak = 0
        resumed = config.resume and self._resume()
        if config.init_from is not None and not resumed:
            self._init_from(Path(config.init_from))
        if not resumed and self.is_main:
            self._refuse_fresh_start_over_checkpoints()
        self.ddp_model: torch.nn.Module = self.model
        if self.distributed:
            self.ddp_model = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None
            )
        self.callbacks = _load_callbacks(config.callbacks, self.run_dir) if self.is_main else []

    # ----------------------------------------------------------------------------------------------
    def _resume(self) -> bool:
        """Load the newest checkpoint of this run; False when there is none."""
        path = latest_checkpoint(self.run_dir)
        if path is None:
            if self.is_main:
                start = f"--init-from {self.config.init_from}" if self.config.init_from else "scratch"
                print(f"--resume: no checkpoint in {self.run_dir / 'checkpoints'}; starting from {start}")
            return False
        checkpoint: Checkpoint = load_checkpoint(path, map_location=self.device)
        check_compatible(checkpoint, self.model_config)
        self._check_resume_settings(checkpoint)
        self._load_state(checkpoint)
        if self.is_main:
            print(f"resumed from {path} (step {self.step}, epoch {self.epoch})")
        return True

    def _check_resume_settings(self, checkpoint: Checkpoint) -> None:
        """Refuse a --resume whose seed / optimiser flags differ from the run's (they would not apply)."""
        saved = checkpoint.extra.get("train_config")
        if not isinstance(saved, dict):
            return  # written before the settings were stored
        current = json.loads(json.dumps(asdict(self.config), default=str))
        conflicts = _resume_conflicts(saved, current)
        if conflicts:
            raise CheckpointError(
                f"--resume: {self.run_dir} was trained with other settings than this command asks for ("
                + ", ".join(conflicts)
                + "); the run's own would stay in force: drop those flags, or train into another --out"
            )

    def _parameter_groups(self) -> list[dict[str, Any]]:
        """One Adam group, or two when ``optim.fine_lr_scale`` != 1: the rest, then the fine heads."""
        scale = self.config.optim.fine_lr_scale
        if not scale > 0:
            raise ValueError(f"--fine-lr-scale must be > 0, got {scale}")
        if scale == 1.0:
            return [{"params": list(self.model.parameters()), "lr_scale": 1.0}]
        fine = {id(p) for p in self.model.fine_head_parameters()}
        rest = [p for p in self.model.parameters() if id(p) not in fine]
        heads = [p for p in self.model.parameters() if id(p) in fine]
        lr = self.config.optim.lr
        return [
            {"params": rest, "lr": lr, "lr_scale": 1.0},
            {"params": heads, "lr": lr * scale, "lr_scale": scale},
        ]

    def _refuse_fresh_start_over_checkpoints(self) -> None:
        """A fresh start would interleave its checkpoints with an older run's; --resume is meant."""
        latest = latest_checkpoint(self.run_dir)
        if latest is not None:
            raise CheckpointError(
                f"--out {self.run_dir} already holds checkpoints (newest {latest.name}); pass --resume to "
                "continue that run, or choose another --out"
            )

    def _prepare_run_dir(self) -> None:
        """Rank 0, before the first step: metrics.jsonl holds exactly the steps before this one."""
        dropped = truncate_metrics(self.run_dir / "metrics.jsonl", self.step)
        if dropped:
            print(f"metrics.jsonl: dropped {dropped} records after step {self.step} (redone from here)")
        for path in stray_checkpoint_names(self.run_dir):
            print(f"ignored {path}: not a checkpoint name (step-<number>.pt)")
        # A kill during a save leaves its temporary file; only this run writes checkpoints here.
        for path in leftover_temporaries(self.run_dir / "checkpoints", "step-*.pt"):
            path.unlink(missing_ok=True)
            print(f"removed {path}: a checkpoint write that was cut off")

    def _init_from(self, path: Path) -> None:
        if not path.is_file():
            raise CheckpointError(f"--init-from {path}: no such checkpoint file")
        checkpoint: Checkpoint = load_checkpoint(path, map_location=self.device)
        differences = config_diff(checkpoint.config, self.model_config)
        other = [line for line in differences if not line.startswith("loss.")]
        if other:
            raise CheckpointError(
                f"--init-from {path}: only loss fields may differ; differs in " + "; ".join(other)
            )
        changed = "; ".join(differences) or "nothing"
        if checkpoint.is_compact:
            load_model_state(self.model, checkpoint)
            self.step = self.start_step = checkpoint.step
            self.epoch = checkpoint.step // max(len(self.sampler), 1)
            if self.is_main:
                print(
                    f"started from the weights of {path} (step {self.step}, epoch {self.epoch}) with a fresh "
                    f"optimiser and schedule (lr {self.config.optim.lr:g}); config changed: {changed}"
                )
            return
        self._load_state(checkpoint)
        if self.is_main:
            print(f"started from {path} (step {self.step}, epoch {self.epoch}); config changed: {changed}")

    def _load_state(self, checkpoint: Checkpoint) -> None:
        missing = [key for key in ("optimizer", "scheduler", "epoch") if key not in checkpoint.extra]
        if missing:
            kind = "a weights-only export" if checkpoint.is_compact else "not a training checkpoint"
            raise CheckpointError(
                f"{checkpoint.path}: {kind} (no {', '.join(missing)} state to continue from); "
                "start from a training checkpoint, <run>/checkpoints/step-<number>.pt"
            )
        load_model_state(self.model, checkpoint)
        saved_groups = len(checkpoint.extra["optimizer"].get("param_groups", ()))
        if saved_groups != len(self.optimizer.param_groups):
            raise CheckpointError(
                f"{checkpoint.path}: its optimiser has {saved_groups} parameter group(s), this run "
                f"{len(self.optimizer.param_groups)} (--fine-lr-scale changes the groups); start from its "
                "weights in a new --out instead (a .safetensors export, or --fine-lr-scale as saved)"
            )
        self.optimizer.load_state_dict(checkpoint.extra["optimizer"])
        self.scheduler.load_state_dict(checkpoint.extra["scheduler"])
        # Each rank restores its own RNG stream when one was saved for it.
        rng = checkpoint.extra.get("rng", {}).get(str(self.rank))
        if rng is not None:
            _set_rng_state(rng)
        self.step = checkpoint.step
        self.epoch = int(checkpoint.extra["epoch"])
        self.start_step = int(checkpoint.extra.get("start_step", 0))
        self.bad_steps_total = int(checkpoint.extra.get("bad_steps", 0))

    def save(self) -> Path | None:
        """Write ``checkpoints/step-XXXXXXX.pt`` (rank 0 only) with everything needed to resume."""
        rng = {str(self.rank): _rng_state()}
        if self.distributed:
            gathered: list[Any] = [None] * self.world_size
            dist.all_gather_object(gathered, rng)
            rng = {k: v for part in gathered for k, v in part.items()}
        if not self.is_main:
            return None
        path = self.run_dir / "checkpoints" / f"step-{self.step:07d}.pt"
        save_checkpoint(
            path,
            config=self.model_config,
            model_state=self.model.state_dict(),
            step=self.step,
            epoch=self.epoch,
            optimizer=self.optimizer.state_dict(),
            scheduler=self.scheduler.state_dict(),
            rng=rng,
            bad_steps=self.bad_steps_total,
            start_step=self.start_step,
            train_config=json.loads(json.dumps(asdict(self.config), default=str)),
        )
        prune_checkpoints(self.run_dir, self.config.keep_last, self.config.keep_every)
        for callback in self.callbacks:
            if hasattr(callback, "on_checkpoint"):
                callback.on_checkpoint(self, path)
        return path

    def _log(self, record: dict[str, float]) -> None:
        path = self.run_dir / "metrics.jsonl"
        with open(path, "a", encoding="utf-8") as handle:
            handle.write(json.dumps(record) + "\n")

    # ----------------------------------------------------------------------------------------------
    def _setup_compute(self) -> None:
        """Threads and precision of this process, before the model is built."""
        from b23d.allocator import tune_allocator
        from b23d.precision import resolve_precision

        tune_allocator()  # 7-12 % of a synth-small step was page faults on re-allocated tensors
        config = self.config
        if config.threads is not None:
            if config.threads < 1:
                raise ValueError(f"--threads must be positive, got {config.threads}")
            torch.set_num_threads(config.threads)
        if config.workers < 0:
            raise ValueError(f"--workers must be >= 0, got {config.workers}")
        self.precision = resolve_precision(
            config.precision, self.device, report=print if self.is_main else None
        )
        if self.is_main and config.progress:
            print(f"{self.precision.describe()}; {torch.get_num_threads()} threads, {config.workers} workers")

    def _training_pairs(self, indices: list[int]):
        """(index, sample, loss targets or None) for ``indices``, in order.

        With ``workers > 0`` a DataLoader worker loads each pair and builds its loss targets (point
        pyramid -> node patches -> ground truth, :func:`prepare_targets`) while the current step runs;
        samples are seeded per (seed, epoch, index), so the order and content match the in-process path.
        """
        if self.config.workers == 0:
            for index in indices:
                yield index, self.dataset[index], None
            return
        prepared = PreparedPairs(self.dataset, indices, functools.partial(prepare_targets, self.model_config))
        loader = DataLoader(
            prepared,
            batch_size=None,  # one pair per step, as the reference trains
            num_workers=self.config.workers,
            worker_init_fn=single_threaded_worker,
            prefetch_factor=2,
            # Its own generator: drawing the workers' base seed from the global one would shift the
            # model's RNG stream (the uncertainty sampling), and resumed runs would no longer match.
            generator=torch.Generator().manual_seed(self.config.seed),
        )
        yield from loader

    def train_step(self, sample, prepared=None) -> tuple[dict[str, float] | None, Any]:
        """One optimiser step on one pair; None when the loss was not finite (step skipped).

        ``prepared``: the pair's point pyramid and loss targets built ahead (:func:`prepare_targets`);
        both are built here when None.
        """
        self.ddp_model.train()
        start = time.perf_counter()
        sample = sample.to(self.device)
        pyramid, targets = prepared if prepared is not None else (None, None)
        if targets is not None:
            targets = tuple(t.to(self.device) for t in targets)
        with self.precision.autocast():
            output = self.ddp_model(sample, pyramid)
        terms = self.criterion(output, sample) if targets is None else self.criterion(output, sample, targets)
        total = terms.total
        finite = torch.isfinite(total)
        if self.distributed:  # every rank must skip together, or DDP's all-reduce would hang
            flag = finite.to(torch.float32).reshape(1)
            dist.all_reduce(flag, op=dist.ReduceOp.MIN)
            finite = flag[0] > 0
        if not bool(finite):
            return None, output
        self._warm_up()
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        if self.config.optim.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.optim.grad_clip)
        self.optimizer.step()
        record = {name: float(value) for name, value in terms.scalars().items()}
        for scale, (entropy, variance) in enumerate(
            zip(output.uhmm.entropies, output.uhmm.variance_maps, strict=True)
        ):
            record[f"entropy_{scale}"] = float(entropy.detach())
            if variance is not None:
                record[f"mean_variance_{scale}"] = float(variance.detach().mean())
        record["step_time"] = time.perf_counter() - start
        return record, output

    def _warm_up(self) -> None:
        """During the warm-up, set the lr of this step: the schedule's lr times (k + 1) / N."""
        warmup = self.config.optim.warmup_steps
        done = self.step - self.start_step  # optimiser steps this run has taken
        if warmup <= 0 or done > warmup:
            return
        scheduled = self.config.optim.lr * self.config.optim.lr_decay**self.scheduler.last_epoch
        for group in self.optimizer.param_groups:
            group["lr"] = scheduled * group.get("lr_scale", 1.0) * min(done + 1, warmup) / warmup

    def fit(self) -> Path | None:
        """Train until ``max_steps`` or the last epoch; returns the final checkpoint's path."""
        from tqdm import tqdm

        config = self.config
        if self.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            self._prepare_run_dir()
            (self.run_dir / "config.json").write_text(
                json.dumps(
                    {"train": asdict(config), "model": _model_dict(self.model_config)}, indent=2, default=str
                )
            )
        steps_per_epoch = len(self.sampler)
        total_steps = config.max_steps or steps_per_epoch * config.optim.epochs
        deadline = (
            math.inf
            if config.time_limit_minutes is None
            else time.monotonic() + 60 * config.time_limit_minutes
        )
        for callback in self.callbacks:
            if hasattr(callback, "on_start"):
                callback.on_start(self)
        bar = tqdm(
            total=total_steps,
            initial=self.step,
            disable=not (self.is_main and config.progress),
            desc="train",
            dynamic_ncols=True,
        )
        last_saved: Path | None = None
        saved_step = -1  # every rank tracks it: saving is collective (the RNG states are gathered)
        while self.step < total_steps and self.epoch < config.optim.epochs:
            self.sampler.set_epoch(self.epoch)
            if hasattr(self.dataset, "set_epoch"):
                self.dataset.set_epoch(self.epoch)
            order = list(self.sampler)
            done_in_epoch = self.step - self.epoch * steps_per_epoch  # > 0 only right after a resume
            for index, sample, prepared in self._training_pairs(order[max(done_in_epoch, 0) :]):
                record, output = self.train_step(sample, prepared)
                if record is None:
                    self._skip_bad_step(index)
                    continue
                self._bad_streak = 0
                self.step += 1
                record.update(
                    step=self.step,
                    epoch=self.epoch,
                    lr=self.optimizer.param_groups[0]["lr"],
                    **({"lr_fine": self.optimizer.param_groups[1]["lr"]} if self._fine_group else {}),
                    world_size=self.world_size,
                    bad_steps=self.bad_steps_total,
                )
                if self.is_main:
                    self._log(record)
                    bar.update(1)
                    bar.set_postfix(
                        {k: f"{record[k]:.3f}" for k in ("loss", "coarse", "fine") if k in record}
                    )
                    for callback in self.callbacks:
                        if hasattr(callback, "on_step"):
                            callback.on_step(self, record, output, sample)
                if self.step % config.checkpoint_every == 0:
                    last_saved, saved_step = self.save(), self.step
                if self.step >= total_steps or self._out_of_time(deadline):
                    break
            else:
                self.epoch += 1
                self.scheduler.step()
                continue
            break
        bar.close()
        if saved_step != self.step:
            last_saved = self.save()
        for callback in self.callbacks:
            if hasattr(callback, "on_end"):
                callback.on_end(self)
        return last_saved

    def _out_of_time(self, deadline: float) -> bool:
        """Whether the wall-time budget is spent; ranks agree (rank 0's clock decides)."""
        flag = torch.tensor([float(time.monotonic() >= deadline)], device=self.device)
        if self.distributed:
            dist.broadcast(flag, src=0)
        return bool(flag[0])

    def _skip_bad_step(self, index: int) -> None:
        self.bad_steps_total += 1
        self._bad_streak += 1
        sample_name = getattr(self.dataset, "describe", lambda i: f"pair {i}")(index)
        warnings.warn(f"non-finite loss at step {self.step + 1} ({sample_name}); step skipped", stacklevel=2)
        if self._bad_streak >= self.config.max_bad_steps:
            raise TrainingError(
                f"{self._bad_streak} consecutive non-finite losses (last at {sample_name}); stopping. "
                f"The last good checkpoint is in {self.run_dir / 'checkpoints'}"
            )


def _model_dict(config: ModelConfig) -> dict[str, Any]:
    from b23d.config import to_dict

    return to_dict(config)


def run(config: TrainConfig, on_trainer: Callable[[Trainer], None] | None = None) -> Path | None:
    """Python entry point used by tests and notebooks."""
    trainer = Trainer(config)
    if on_trainer is not None:
        on_trainer(trainer)
    return trainer.fit()


__all__ = [
    "OptimConfig",
    "TrainConfig",
    "Trainer",
    "TrainCallback",
    "TrainingError",
    "run",
]
