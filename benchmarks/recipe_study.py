"""Which training recipe leaves the fine-feature collapse: variants trained side by side, measured on val.

Every variant is a real ``b23d train`` of synth-small (full) from the same seed, on the train split, for
``--steps`` optimiser steps, two at a time with one thread each (this machine's two cores). Each of
its checkpoints (every ``--every`` steps) is then measured on the val split (every ``--pair-every``-th
pair, eval mode, the checkpoint's own settings):

- the collapse meter (:mod:`b23d.collapse`): mean cosine of pixel-pixel, point-point and pixel-point
  fine features over random pairs, and pixel-point over ground-truth correspondences;
- fine recall in the patch: the share of ground-truth pixels whose most similar point of their point's
  patch is a positive (what test-time fine matching faces), next to its chance level;
- PIR, fine IR and RR (:mod:`b23d.metrics`, macro over scenes).

    .venv/bin/python benchmarks/recipe_study.py --data runs/synth-bench/prepared --out runs/recipes \\
        [--init-from assets/trained.safetensors] [--steps 800] [--every 400] [--variants a f ...]

Checkpoints are saved at multiples of ``--every`` (absolute steps) and at the end. ``--time-limit MIN``
stops each variant's training after MIN minutes, with a checkpoint. ``--init-from`` starts every variant
from the same weights (a weights-only export starts a fresh optimiser, see ``b23d train --init-from``);
without it they train from scratch. A variant whose run folder already holds a checkpoint at or past the
last step is not retrained (a rerun with ``--steps`` no more than each variant reached only measures),
and each checkpoint's measurement is cached as JSON beside it, so a rerun only does what is missing.
Prints one table; ``--json`` writes it.

``--baseline NAME`` adds a second table, from the runs' own ``metrics.jsonl``: every other variant minus
NAME, step by step on the training pairs past the first ``--every`` steps (mean +- standard error). The
variants see the same pair at the same step, so this paired difference resolves changes of a few
thousandths in in-patch recall that the val split's checkpoint-to-checkpoint noise hides. ``--window W``
repeats it for every W steps: from scratch, the variants' difference drifts as they train.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from b23d.run_folder import checkpoint_files  # noqa: E402


@dataclass(frozen=True)
class Variant:
    """One recipe: ``b23d train`` flags and model overrides on top of the reference recipe."""

    name: str
    description: str
    flags: tuple[str, ...] = ()
    overrides: tuple[str, ...] = ()


# The reference recipe (2D3D-MATR: Adam 1e-4, x0.95 per epoch, no warm-up, no clipping) and departures.
REFERENCE = ("--lr", "1e-4", "--lr-decay", "0.95", "--grad-clip", "0", "--warmup", "0")
CLIP = (*REFERENCE[:4], "--grad-clip", "10", "--warmup", "0")
WARMUP = ("--lr", "5e-4", "--lr-decay", "0.9", "--grad-clip", "0", "--warmup", "200")
ACTIVE_NEGATIVES = ("loss__fine__negative_margin=2.0", "loss__fine__negative_optimal=2.0")
HARD_NEGATIVES = ("loss__fine_patch_weight=1.0",)
MORE_SAMPLES = ("loss__fine_num_correspondences=2048",)
# The fourth sitting's levers on top of the chosen recipe (b + e + f, synth-small's since the third).
FINE_LR = ("--fine-lr-scale", "5")
FINE_LR_HIGH = ("--fine-lr-scale", "20")
PATCH_HEAVY = ("loss__fine_patch_weight=4.0",)
FINE_LR_LOW = ("--fine-lr-scale", "0.2")
LOW_LR = ("--lr", "3e-5", *CLIP[2:])
LOWER_LR = ("--lr", "1e-5", *CLIP[2:])
# A sharper circle loss on the fine features (both L_fine and L_fine_patch): in-patch neighbours sit at
# cosines of 0.99 (benchmarks/fine_feature_smoothness.py), so at log-scale 24 their logits barely differ.
SHARP_48 = ("loss__fine__log_scale=48.0",)
SHARP_96 = ("loss__fine__log_scale=96.0",)
# The sixth sitting's lever: the reference's point scale (level-1 voxels 0.05 m, level-0 radius 0.0625 m)
# with a fifth stage, so the nodes stay 0.4 m wide. Changes tensor shapes: from scratch only. Limits:
# calibrate_neighbor_limits_on_root on the generated benchmark's train split.
FINE_PYRAMID = (
    "point_backbone__num_stages=5",
    "point_backbone__voxel_size=0.05",
    "point_backbone__init_radius=0.0625",
    "point_backbone__init_sigma=0.05",
    "point_backbone__widths=[64,64,128,256,512]",
    "point_backbone__neighbor_limits=[9,25,36,36,34]",
)
VARIANTS = {
    v.name: v
    for v in (
        Variant("a", "reference recipe", REFERENCE),
        Variant("b", "in-patch hard negatives (fine_patch_weight 1)", REFERENCE, HARD_NEGATIVES),
        Variant("c", "2048 sampled correspondences", REFERENCE, MORE_SAMPLES),
        Variant("d", "warm-up 200 steps to lr 5e-4, x0.9 per epoch", WARMUP),
        Variant("e", "gradient clipping at norm 10", CLIP),
        Variant("f", "fine negative margin / optimum 2.0 (active at init)", REFERENCE, ACTIVE_NEGATIVES),
        Variant("bf", "b + f", REFERENCE, (*HARD_NEGATIVES, *ACTIVE_NEGATIVES)),
        Variant("bc", "b + c", REFERENCE, (*HARD_NEGATIVES, *MORE_SAMPLES)),
        Variant("bd", "b + d", WARMUP, HARD_NEGATIVES),
        Variant("df", "d + f", WARMUP, ACTIVE_NEGATIVES),
        Variant("bdf", "b + d + f", WARMUP, (*HARD_NEGATIVES, *ACTIVE_NEGATIVES)),
        Variant("bcf", "b + c + f", REFERENCE, (*HARD_NEGATIVES, *MORE_SAMPLES, *ACTIVE_NEGATIVES)),
        Variant("ef", "e + f", CLIP, ACTIVE_NEGATIVES),
        Variant("bef", "b + e + f", CLIP, (*HARD_NEGATIVES, *ACTIVE_NEGATIVES)),
        Variant(
            "g", "b + e + f, fine heads at 5x the lr", (*CLIP, *FINE_LR), (*HARD_NEGATIVES, *ACTIVE_NEGATIVES)
        ),
        Variant(
            "g20",
            "b + e + f, fine heads at 20x the lr",
            (*CLIP, *FINE_LR_HIGH),
            (*HARD_NEGATIVES, *ACTIVE_NEGATIVES),
        ),
        Variant("p", "b + e + f, L_fine_patch at weight 4", CLIP, (*PATCH_HEAVY, *ACTIVE_NEGATIVES)),
        Variant("gp", "g + p", (*CLIP, *FINE_LR), (*PATCH_HEAVY, *ACTIVE_NEGATIVES)),
        Variant(
            "q",
            "b + e + f, fine heads at 0.2x the lr",
            (*CLIP, *FINE_LR_LOW),
            (*HARD_NEGATIVES, *ACTIVE_NEGATIVES),
        ),
        Variant("l", "b + e + f at lr 3e-5", LOW_LR, (*HARD_NEGATIVES, *ACTIVE_NEGATIVES)),
        Variant("lp", "l + p", LOW_LR, (*PATCH_HEAVY, *ACTIVE_NEGATIVES)),
        Variant("l1", "b + e + f at lr 1e-5", LOWER_LR, (*HARD_NEGATIVES, *ACTIVE_NEGATIVES)),
        Variant("l1p", "l1 + p", LOWER_LR, (*PATCH_HEAVY, *ACTIVE_NEGATIVES)),
        Variant(
            "l1q",
            "l1, fine heads at 0.2x the lr",
            (*LOWER_LR, *FINE_LR_LOW),
            (*HARD_NEGATIVES, *ACTIVE_NEGATIVES),
        ),
        Variant("ls48", "l, fine log-scale 48", LOW_LR, (*HARD_NEGATIVES, *ACTIVE_NEGATIVES, *SHARP_48)),
        Variant("ls96", "l, fine log-scale 96", LOW_LR, (*HARD_NEGATIVES, *ACTIVE_NEGATIVES, *SHARP_96)),
        Variant(
            "v5",
            "b + e + f, 5 point stages at the reference's scale (0.05 m voxels, 0.0625 m radius)",
            CLIP,
            (*HARD_NEGATIVES, *ACTIVE_NEGATIVES, *FINE_PYRAMID),
        ),
    )
}


def train_command(variant: Variant, args: argparse.Namespace, out: Path) -> list[str]:
    command = [sys.executable, "-m", "b23d.cli", "train", "--preset", "synth-small", "--ablation", "full"]
    command += ["--data", str(args.data), "--out", str(out), "--seed", "0", "--threads", "1"]
    command += ["--max-steps", str(args.start_step + args.steps), "--checkpoint-every", str(args.every)]
    command += ["--no-progress", *variant.flags]
    if args.time_limit is not None:
        command += ["--time-limit", str(args.time_limit)]
    if args.init_from is not None:
        command += ["--init-from", str(args.init_from)]
    for override in variant.overrides:
        command += ["--override", override]
    if (out / "checkpoints").is_dir() and any((out / "checkpoints").glob("step-*.pt")):
        command.append("--resume")
    return command


def train(variant: Variant, args: argparse.Namespace) -> Path:
    out = args.out / variant.name
    if any(step >= args.start_step + args.steps for step, _ in checkpoint_files(out)):
        return out
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    with open(out / "train.log", "a", encoding="utf-8") as log:
        log.write(" ".join(train_command(variant, args, out)) + "\n")
        log.flush()
        done = subprocess.run(train_command(variant, args, out), cwd=ROOT, env=env, stdout=log, stderr=log)
    if done.returncode != 0:
        raise RuntimeError(f"variant {variant.name}: b23d train failed, see {out / 'train.log'}")
    return out


PAIRED_TERMS = ("fine_patch_recall", "fine_recall", "fine_patch", "fine", "coarse")


def paired_differences(
    run: Path, baseline: Path, after: int, until: float = math.inf
) -> dict[str, tuple[float, float, int]]:
    """Per logged term, the mean and standard error of ``run`` minus ``baseline`` over the training steps
    in (``after``, ``until``] that both logged. Variants start from the same weights and seed, so step k
    trains on the same pair in both runs: the per-step difference cancels the pair's own difficulty,
    which the val split's 21 pairs cannot."""

    def records(folder: Path) -> dict[int, dict[str, Any]]:
        rows = (json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines() if line)
        return {row["step"]: row for row in rows}

    mine, theirs = records(run), records(baseline)
    steps = sorted(step for step in mine.keys() & theirs.keys() if after < step <= until)
    out = {}
    for term in PAIRED_TERMS:
        diffs = [mine[k][term] - theirs[k][term] for k in steps if term in mine[k] and term in theirs[k]]
        diffs = [d for d in diffs if math.isfinite(d)]
        if len(diffs) < 2:
            continue
        mean = sum(diffs) / len(diffs)
        spread = math.sqrt(sum((d - mean) ** 2 for d in diffs) / (len(diffs) - 1))
        out[term] = (mean, spread / math.sqrt(len(diffs)), len(diffs))
    return out


def measure(
    checkpoint: Path, data: Path, split: str, pair_every: int, cache: Path | None = None
) -> dict[str, Any]:
    """:func:`b23d.learning_curve.measure_checkpoint`'s row, cached in ``cache`` (default: beside the
    checkpoint)."""
    cache = cache or checkpoint.with_suffix(f".curve-{split}-{pair_every}.json")
    if cache.is_file():
        return json.loads(cache.read_text())
    import torch

    from b23d.learning_curve import measure_checkpoint

    torch.set_num_threads(1)
    row = measure_checkpoint(checkpoint, data, split, pair_every).to_dict()
    cache.write_text(json.dumps(row))
    return row


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, required=True, help="prepared root (train and val splits)")
    parser.add_argument("--out", type=Path, required=True, help="one run folder per variant under here")
    parser.add_argument(
        "--variants", nargs="+", default=["a", "b", "c", "d", "e", "f"], choices=list(VARIANTS)
    )
    parser.add_argument(
        "--init-from", type=Path, default=None, help="every variant starts from these weights"
    )
    parser.add_argument("--steps", type=int, default=800, help="optimiser steps per variant")
    parser.add_argument("--every", type=int, default=400, help="checkpoint (and measure) every N steps")
    parser.add_argument(
        "--time-limit",
        type=float,
        default=None,
        metavar="MIN",
        help="each variant's b23d train stops after MIN minutes (checkpointed); what it saved is measured",
    )
    parser.add_argument("--split", default="val")
    parser.add_argument("--pair-every", type=int, default=2, help="measure every N-th pair of the split")
    parser.add_argument("--parallel", type=int, default=2, help="variants trained at once (one thread each)")
    parser.add_argument(
        "--baseline",
        default=None,
        help="a variant (trained under --out) to pair every other one with, step by step, on the training "
        "pairs past the first --every steps",
    )
    parser.add_argument(
        "--window",
        type=int,
        default=None,
        help="with --baseline: also pair every W steps apart (from scratch the difference drifts)",
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    args.data, args.out = args.data.resolve(), args.out.resolve()
    args.start_step = 0
    if args.init_from is not None:
        from b23d.checkpoint import load_checkpoint

        args.init_from = args.init_from.resolve()
        args.start_step = load_checkpoint(args.init_from).step
    start = time.monotonic()
    variants = [VARIANTS[name] for name in args.variants]
    with ThreadPoolExecutor(args.parallel) as pool:
        runs = dict(zip(args.variants, pool.map(lambda v: train(v, args), variants), strict=True))
    print(f"trained {len(runs)} variants in {(time.monotonic() - start) / 60:.1f} min", flush=True)

    jobs: list[tuple[str, Path, Path | None]] = []
    if args.init_from is not None:  # its figures are kept in --out, not beside the (committed) weights
        jobs.append(("init", args.init_from, args.out / f"init.curve-{args.split}-{args.pair_every}.json"))
    for name, out in runs.items():
        # Every checkpoint of the run: saved at multiples of --every, and the last one.
        jobs += [(name, path, None) for step, path in checkpoint_files(out) if step > args.start_step]
    with ThreadPoolExecutor(args.parallel) as pool:
        rows = list(
            pool.map(
                lambda job: (job[0], measure(job[1], args.data, args.split, args.pair_every, job[2])), jobs
            )
        )

    columns = ["step", "pairs", "cos_pixel_pixel", "cos_point_point", "cos_pixel_point", "cos_pixel_point_gt",
               "cos_gap", "patch_recall", "patch_chance", "pir", "ir", "rr"]  # fmt: skip
    names = {"init": "start", **{name: VARIANTS[name].description for name in runs}}
    print(f"\nsplit {args.split}, every {args.pair_every}th pair; cosines: random pairs unless _gt")
    print(f"{'variant':<6} " + " ".join(f"{c.replace('cos_', ''):>15}" for c in columns))
    for name, row in rows:
        print(f"{name:<6} " + " ".join(f"{_fmt(row[c]):>15}" for c in columns))
    print()
    for name in names:
        print(f"{name:<6} {names[name]}")
    paired: dict[str, Any] = {}
    windows: dict[str, dict[str, Any]] = {}
    if args.baseline is not None:
        baseline = args.out / args.baseline
        after = args.start_step + args.every
        print(f"\ntraining pairs, steps > {after}: variant minus {args.baseline}, mean +- standard error")
        print(f"{'variant':<6} " + " ".join(f"{term:>22}" for term in PAIRED_TERMS))
        for name, out in runs.items():
            if out == baseline:
                continue
            paired[name] = paired_differences(out, baseline, after)
            cells = [paired[name].get(term) for term in PAIRED_TERMS]
            print(f"{name:<6} " + " ".join(f"{_pm(cell):>22}" for cell in cells))
        if args.window is not None:
            print(f"\nthe same, every {args.window} steps")
            print(f"{'variant':<6} {'steps':>13} " + " ".join(f"{term:>22}" for term in PAIRED_TERMS))
            last = args.start_step + args.steps
            for name, out in runs.items():
                if out == baseline:
                    continue
                for low in range(args.start_step, last, args.window):
                    high = min(low + args.window, last)
                    window = paired_differences(out, baseline, low, high)
                    cells = [window.get(term) for term in PAIRED_TERMS]
                    if any(cells):
                        steps = f"{low + 1}-{high}"
                        windows.setdefault(name, {})[steps] = window
                        print(f"{name:<6} {steps:>13} " + " ".join(f"{_pm(cell):>22}" for cell in cells))
    if args.json is not None:
        args.json.write_text(
            json.dumps(
                {
                    "variants": names,
                    "rows": [{"variant": n, **r} for n, r in rows],
                    "paired": paired,
                    "paired_windows": windows,
                },
                indent=1,
            )
        )


def _pm(cell: tuple[float, float, int] | None) -> str:
    return "-" if cell is None else f"{cell[0]:+.4f} +- {cell[1]:.4f}"


def _fmt(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return str(value) if isinstance(value, int) else f"{value:.3f}"


if __name__ == "__main__":
    main()
