"""In-patch fine recall by the local geometry of the ground-truth point: is the fine stage geometry-starved?

    .venv/bin/python benchmarks/fine_recall_by_geometry.py --data runs/synth-bench/prepared --split val \\
        --checkpoints assets/trained.safetensors assets/BL.safetensors [--pair-every 2] [--radius 0.25]

The point branch sees coordinates only (its input feature is a constant), so on a plane every point's
neighbourhood looks the same and its fine feature can only say where it sits through structure (an edge, a
corner, an object) within the receptive field. This measures that: for every ground-truth correspondence
with a positive in its patch (eval mode, the checkpoint's own settings; the choice test-time fine matching
makes, :func:`b23d.learning_curve.patch_choices`), the *surface variation* of its point's neighbourhood,
lambda_min / (lambda_1 + lambda_2 + lambda_3) of the covariance of the cloud's points within ``--radius``
(0 on a plane, 1/3 for isotropic scatter), then the in-patch recall and its chance level per bin.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from b23d.checkpoint import model_from_checkpoint  # noqa: E402
from b23d.data import PairDataset  # noqa: E402
from b23d.learning_curve import patch_choices  # noqa: E402
from b23d.losses.targets import build_fine_targets, build_patch_candidates  # noqa: E402

BINS = (0.0, 0.005, 0.02, 0.05, 0.1, 1.0)  # surface variation


def surface_variation(points: np.ndarray, queries: np.ndarray, radius: float) -> np.ndarray:
    """(Q,) lambda_min / trace of the covariance of ``points`` within ``radius`` of each query (nan: < 4)."""
    tree = cKDTree(points)
    out = np.full(len(queries), np.nan)
    for i, neighbours in enumerate(tree.query_ball_point(queries, radius)):
        if len(neighbours) < 4:
            continue
        local = points[neighbours] - points[neighbours].mean(axis=0)
        eigen = np.linalg.eigvalsh(local.T @ local)  # ascending
        out[i] = eigen[0] / max(eigen.sum(), 1e-12)
    return out


def measure(checkpoint: Path, data: Path, split: str, every: int, radius: float) -> dict[str, np.ndarray]:
    model, ckpt = model_from_checkpoint(checkpoint)
    config = ckpt.config
    dataset = PairDataset(
        data, split, image_size=config.image_size, max_points=config.point_backbone.max_points
    )
    variation, hits, chance = [], [], []
    for index in range(0, len(dataset), every):
        sample = dataset[index]
        output = model.predict(sample)
        fine = build_fine_targets(sample, output.points, radius_3d=config.loss.fine_positive_radius_3d)
        candidates = build_patch_candidates(sample, output.points, output.point_patches, fine)
        pixel_features = output.backbone.image_fine[0].flatten(1).T  # (H*W, C)
        choices = patch_choices(pixel_features, output.backbone.point_fine, fine, candidates, config.loss)
        if choices is None:
            continue
        points = output.points.double().cpu().numpy()  # (N, 3)
        queries = points[fine.point_indices[choices.rows].cpu().numpy()]  # (R, 3)
        variation.append(surface_variation(points, queries, radius))
        hits.append(choices.hits.cpu().numpy())
        chance.append(choices.chance.cpu().numpy())
    return {
        "variation": np.concatenate(variation),
        "hits": np.concatenate(hits),
        "chance": np.concatenate(chance),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, required=True, help="prepared root")
    parser.add_argument("--split", default="val")
    parser.add_argument("--checkpoints", type=Path, nargs="+", required=True)
    parser.add_argument("--pair-every", type=int, default=2)
    parser.add_argument("--radius", type=float, default=0.25, help="neighbourhood radius (m)")
    args = parser.parse_args(argv)
    torch.set_grad_enabled(False)
    header = "| checkpoint | surface variation | share of correspondences | in-patch recall | chance |"
    print(header)
    print("|" + " --- |" * 5)
    for checkpoint in args.checkpoints:
        result = measure(checkpoint, args.data, args.split, args.pair_every, args.radius)
        variation = np.nan_to_num(result["variation"], nan=-1.0)
        for low, high in zip(BINS[:-1], BINS[1:], strict=True):
            inside = (variation >= low) & (variation < high)
            if not inside.any():
                continue
            print(
                f"| {checkpoint.name} | {low:g}-{high:g} | {inside.mean():.3f} | "
                f"{result['hits'][inside].mean():.3f} | {result['chance'][inside].mean():.3f} |"
            )
        print(
            f"| {checkpoint.name} | all ({len(variation)}) | 1 | {result['hits'].mean():.3f} | "
            f"{result['chance'].mean():.3f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
