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
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from b23d.checkpoint import model_from_checkpoint  # noqa: E402
from b23d.data import PairDataset  # noqa: E402
from b23d.losses.targets import build_patch_candidates  # noqa: E402
from b23d.losses.total import B23DLoss  # noqa: E402

BINS_CM = (0.0, 3.75, 7.5, 10.0, 15.0, 20.0, 40.0)  # 3D distance bins of the similarity profiles
PROFILES = ("pixel-point", "point-point", "pixel-pixel")


def _add_profiles(output, fine_targets, candidates, bin_sums, bin_counts) -> None:
    """Accumulate cosine similarity by 3D distance: a pixel and its patch's points, its point and the
    same points, and pixels among the first 512 correspondences (by their back-projections)."""
    pixel_feats = F.normalize(output.backbone.image_fine[0].flatten(1).T[fine_targets.flat_pixels], dim=-1)
    point_feats = F.normalize(output.backbone.point_fine, dim=-1)  # (N, C)
    index = candidates.point_indices.clamp_max(len(point_feats) - 1)  # (C, K)
    own = fine_targets.point_indices  # (C,)
    some = torch.arange(min(len(own), 512))
    pairs = {
        "pixel-point": (
            torch.einsum("cd,ckd->ck", pixel_feats, point_feats[index]),
            candidates.dist_3d,
            candidates.masks,
        ),
        "point-point": (
            torch.einsum("cd,ckd->ck", point_feats[own], point_feats[index]),
            (output.points[index] - output.points[own][:, None]).norm(dim=-1),
            candidates.masks & (index != own[:, None]),
        ),
        "pixel-pixel": (
            pixel_feats[some] @ pixel_feats[some].T,
            torch.cdist(fine_targets.pixel_points[some], fine_targets.pixel_points[some]),
            ~torch.eye(len(some), dtype=torch.bool),
        ),
    }
    edges = torch.tensor(BINS_CM) / 100.0
    count = len(BINS_CM) - 1
    for kind, (similarity, distance, valid) in pairs.items():
        which = torch.bucketize(distance, edges, right=True) - 1  # bin index; -1 or count: outside
        inside = valid & (which >= 0) & (which < count)
        bin_sums[kind] += torch.bincount(which[inside], similarity[inside].double(), minlength=count)
        bin_counts[kind] += torch.bincount(which[inside], minlength=count).double()


def measure(checkpoint: Path, data: Path, split: str, every: int) -> dict[str, Any]:
    model, _ = model_from_checkpoint(checkpoint)
    config = model.config
    dataset = PairDataset(
        data, split, image_size=config.image_size, max_points=config.point_backbone.max_points
    )
    criterion = B23DLoss(config)
    recall, patch_recall, chance = [], [], []
    bin_sums = {kind: torch.zeros(len(BINS_CM) - 1, dtype=torch.float64) for kind in PROFILES}
    bin_counts = {kind: torch.zeros(len(BINS_CM) - 1, dtype=torch.float64) for kind in PROFILES}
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
        _add_profiles(output, fine_targets, candidates, bin_sums, bin_counts)
        recall.append(terms.fine_recall)
        patch_recall.append(terms.fine_patch_recall)
    return {
        "pairs": len(recall),
        "fine_recall": float(np.nanmean(recall)),
        "fine_patch_recall": float(np.nanmean(patch_recall)),
        "patch_chance": float(np.mean(chance)) if chance else float("nan"),
        "profile": {kind: (bin_sums[kind] / bin_counts[kind].clamp_min(1)).tolist() for kind in PROFILES},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoints", type=Path, nargs="+", required=True)
    parser.add_argument("--data", type=Path, required=True, help="prepared root")
    parser.add_argument("--split", default="val")
    parser.add_argument("--every", type=int, default=2, help="use every N-th pair")
    args = parser.parse_args(argv)
    torch.manual_seed(0)  # the uncertainty layer samples in training mode
    rows = {
        checkpoint: measure(checkpoint, args.data, args.split, args.every) for checkpoint in args.checkpoints
    }
    print(f"{'checkpoint':60s} pairs  fine_recall  fine_patch_recall  patch_chance")
    for checkpoint, row in rows.items():
        print(
            f"{str(checkpoint):60s} {row['pairs']:5d}  {row['fine_recall']:11.3f}  "
            f"{row['fine_patch_recall']:17.3f}  {row['patch_chance']:12.3f}"
        )
    bins = [f"{a:g}-{b:g} cm" for a, b in zip(BINS_CM[:-1], BINS_CM[1:], strict=True)]
    bins = [f"{a:g}-{b:g} cm" for a, b in zip(BINS_CM[:-1], BINS_CM[1:], strict=True)]
    print("\nmean cosine similarity by 3D distance (pixel-point: a pixel and its patch's points)")
    print(f"{'checkpoint':60s} {'features':12s}" + "".join(f"{name:>12s}" for name in bins))
    for checkpoint, row in rows.items():
        for kind, profile in row["profile"].items():
            print(f"{str(checkpoint):60s} {kind:12s}" + "".join(f"{value:12.3f}" for value in profile))
    return 0


if __name__ == "__main__":
    sys.exit(main())
