"""How fast the fine features change with distance, per modality: can they tell neighbours apart?

    .venv/bin/python benchmarks/fine_feature_smoothness.py --data runs/synth-bench/prepared --split val \\
        --checkpoints assets/trained.safetensors assets/BL.safetensors [--pair-every 4]

Fine matching has to pick, within a patch, the point within 3.75 cm / 4 px of a pixel's true
correspondence, so the features of points a few centimetres apart (and of pixels a few pixels apart) must
differ by more than the noise between the two modalities. For every ``--pair-every``-th pair (eval mode,
the checkpoint's own settings) this prints the mean cosine of the L2-normalised fine features of:

- point pairs, binned by 3D distance (every pair of the cloud's points within 0.4 m of each other, up to
  ``--anchors`` anchor points a pair);
- pixel pairs, binned by image distance (random pairs up to 64 px apart);

and the median centimetres one pixel spans at the pair's median point depth, to put the two on one scale.
A cosine near 1 across a bin means the features cannot separate points (pixels) that far apart.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from b23d.checkpoint import model_from_checkpoint  # noqa: E402
from b23d.data import PairDataset  # noqa: E402
from b23d.geometry import apply_transform  # noqa: E402

POINT_BINS = (0.0, 0.025, 0.05, 0.1, 0.2, 0.4)  # metres
PIXEL_BINS = (0, 2, 4, 8, 16, 32, 64)  # pixels


def point_cosines(points: np.ndarray, features: torch.Tensor, anchors: int, rng) -> list[np.ndarray]:
    """Per :data:`POINT_BINS` bin, the cosines of the pairs (anchor, point within 0.4 m)."""
    tree = cKDTree(points)
    chosen = rng.choice(len(points), size=min(anchors, len(points)), replace=False)
    near = tree.query_ball_point(points[chosen], POINT_BINS[-1])
    rows = np.concatenate([np.full(len(n), a) for a, n in zip(chosen, near, strict=True)])
    cols = np.concatenate([np.asarray(n, dtype=np.int64) for n in near])
    keep = rows != cols
    rows, cols = rows[keep], cols[keep]
    distance = np.linalg.norm(points[rows] - points[cols], axis=1)
    cosine = (features[rows] * features[cols]).sum(1).numpy()
    return [
        cosine[(distance > lo) & (distance <= hi)]
        for lo, hi in zip(POINT_BINS[:-1], POINT_BINS[1:], strict=True)
    ]


def pixel_cosines(features: torch.Tensor, count: int, generator: torch.Generator) -> list[np.ndarray]:
    """Per :data:`PIXEL_BINS` bin, the cosines of ``count`` random pixel pairs; ``features`` (C, H, W)."""
    _, height, width = features.shape
    ya, xa = (
        torch.randint(height, (count,), generator=generator),
        torch.randint(width, (count,), generator=generator),
    )
    angle = torch.rand(count, generator=generator) * 2 * np.pi
    radius = torch.rand(count, generator=generator) * PIXEL_BINS[-1]
    yb = (ya + radius * torch.sin(angle)).round().long().clamp(0, height - 1)
    xb = (xa + radius * torch.cos(angle)).round().long().clamp(0, width - 1)
    distance = ((ya - yb).square() + (xa - xb).square()).float().sqrt().numpy()
    cosine = (features[:, ya, xa] * features[:, yb, xb]).sum(0).numpy()
    return [
        cosine[(distance > lo) & (distance <= hi)]
        for lo, hi in zip(PIXEL_BINS[:-1], PIXEL_BINS[1:], strict=True)
    ]


def measure(checkpoint: Path, args: argparse.Namespace) -> tuple[list[float], list[float], float]:
    model, ckpt = model_from_checkpoint(checkpoint)
    config = ckpt.config
    dataset = PairDataset(
        args.data, args.split, image_size=config.image_size, max_points=config.point_backbone.max_points
    )
    rng, generator = np.random.default_rng(args.seed), torch.Generator().manual_seed(args.seed)
    points_by_bin: list[list[np.ndarray]] = [[] for _ in POINT_BINS[1:]]
    pixels_by_bin: list[list[np.ndarray]] = [[] for _ in PIXEL_BINS[1:]]
    cm_per_pixel = []
    for index in range(0, len(dataset), args.pair_every):
        sample = dataset[index]
        output = model.predict(sample)
        point_features = F.normalize(output.backbone.point_fine.float(), dim=1)  # (N, C)
        pixel_features = F.normalize(output.backbone.image_fine[0].float(), dim=0)  # (C, H, W)
        points = output.points.numpy().astype(np.float64)
        for bin_, cosines in zip(
            points_by_bin, point_cosines(points, point_features, args.anchors, rng), strict=True
        ):
            bin_.append(cosines)
        for bin_, cosines in zip(
            pixels_by_bin, pixel_cosines(pixel_features, args.pixel_pairs, generator), strict=True
        ):
            bin_.append(cosines)
        depth = apply_transform(sample.cloud_to_image, output.points)[:, 2]
        cm_per_pixel.append(100 * float(depth.median()) / float(sample.intrinsics[0, 0]))
    means = [[float(np.concatenate(b).mean()) for b in bins] for bins in (points_by_bin, pixels_by_bin)]
    return means[0], means[1], float(np.median(cm_per_pixel))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, required=True, help="prepared root")
    parser.add_argument("--split", default="val")
    parser.add_argument("--checkpoints", type=Path, nargs="+", required=True)
    parser.add_argument("--pair-every", type=int, default=4)
    parser.add_argument("--anchors", type=int, default=500, help="anchor points a pair")
    parser.add_argument("--pixel-pairs", type=int, default=40000, help="random pixel pairs a pair")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = [(str(checkpoint), *measure(checkpoint, args)) for checkpoint in args.checkpoints]
    print(f"mean cosine of the fine features, {args.split}, every {args.pair_every}th pair")
    for label, bins, unit, column in (("points", POINT_BINS, 100, 1), ("pixels", PIXEL_BINS, 1, 2)):
        heads = [
            f"{lo * unit:g}-{hi * unit:g} {'cm' if unit == 100 else 'px'}"
            for lo, hi in zip(bins[:-1], bins[1:], strict=True)
        ]
        print()
        print(f"| {label} | " + " | ".join(heads) + (" | cm per px |" if label == "pixels" else " |"))
        print("|---" * (len(heads) + 1 + (label == "pixels")) + "|")
        for row in rows:
            cells = " | ".join(f"{c:.3f}" for c in row[column])
            print(f"| {row[0]} | {cells}" + (f" | {row[3]:.2f} |" if label == "pixels" else " |"))


if __name__ == "__main__":
    main()
