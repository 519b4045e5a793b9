"""Fine-feature recall of checkpoints, over the whole image (the paper's L_fine) and inside the patch.

    .venv/bin/python benchmarks/fine_recall.py --data runs/synth-bench/prepared --split val \\
        --checkpoints runs/synth-bench/full/checkpoints/step-0011949.pt ...

For every ``--every``-th pair of the split, in training mode without gradients (the losses need the
training-time outputs; no augmentation): the share of L_fine's 256 sampled pixels whose most similar
sampled point is a positive (``fine_recall``, what the paper's loss trains), and the share whose most
similar point *of its ground-truth point's patch* is a positive (``fine_patch_recall``, the choice
test-time fine matching makes), next to that choice's chance level (positives / candidates).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from b23d.checkpoint import model_from_checkpoint  # noqa: E402
from b23d.data import PairDataset  # noqa: E402
from b23d.losses.targets import build_patch_candidates  # noqa: E402
from b23d.losses.total import B23DLoss  # noqa: E402


def measure(checkpoint: Path, data: Path, split: str, every: int) -> dict[str, float]:
    model, _ = model_from_checkpoint(checkpoint)
    config = model.config
    dataset = PairDataset(
        data, split, image_size=config.image_size, max_points=config.point_backbone.max_points
    )
    criterion = B23DLoss(config)
    recall, patch_recall, chance = [], [], []
    model.train()  # L_sig and L_d need the training outputs; nothing is updated
    for index in range(0, len(dataset), every):
        sample = dataset[index]
        generator = torch.Generator().manual_seed(index)
        with torch.no_grad():
            output = model(sample)
            patch_targets, fine_targets = criterion.targets(output, sample)
            terms = criterion(output, sample, (patch_targets, fine_targets), generator)
        candidates = build_patch_candidates(sample, output.points, output.point_patches, fine_targets)
        loss = config.loss
        positive = (
            candidates.masks
            & (candidates.dist_3d < loss.fine_positive_radius_3d)
            & (candidates.dist_2d < loss.fine_positive_radius_2d)
        )
        rows = positive.any(dim=1)
        if bool(rows.any()):
            ratio = positive[rows].sum(1) / candidates.masks[rows].sum(1)
            chance.append(float(ratio.float().mean()))
        recall.append(terms.fine_recall)
        patch_recall.append(terms.fine_patch_recall)
    return {
        "pairs": len(recall),
        "fine_recall": float(np.nanmean(recall)),
        "fine_patch_recall": float(np.nanmean(patch_recall)),
        "patch_chance": float(np.mean(chance)) if chance else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoints", type=Path, nargs="+", required=True)
    parser.add_argument("--data", type=Path, required=True, help="prepared root")
    parser.add_argument("--split", default="val")
    parser.add_argument("--every", type=int, default=2, help="use every N-th pair")
    args = parser.parse_args(argv)
    torch.manual_seed(0)  # the uncertainty layer samples in training mode
    print(f"{'checkpoint':60s} pairs  fine_recall  fine_patch_recall  patch_chance")
    for checkpoint in args.checkpoints:
        row = measure(checkpoint, args.data, args.split, args.every)
        print(
            f"{str(checkpoint):60s} {row['pairs']:5d}  {row['fine_recall']:11.3f}  "
            f"{row['fine_patch_recall']:17.3f}  {row['patch_chance']:12.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
