"""How often a perfect fine matcher could be an inlier: the share of overlapping pixels with a point in reach.

    .venv/bin/python benchmarks/fine_inlier_ceiling.py --data runs/synth-bench/prepared --split test
    .venv/bin/python benchmarks/fine_inlier_ceiling.py --data ... --max-points 0     # the whole fragments

For every ``--every``-th pair: each pixel with depth is back-projected (ground-truth depth and pose) and
its nearest fragment point found; pixels whose nearest point is within ``--overlap`` count as
overlapping, and of those the share within the IR radius (5 cm) is printed. The fragment is subsampled
as the network sees it (the preset's ``max_points``, the dataset's random draw) unless ``--max-points 0``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from b23d.config import get_config  # noqa: E402
from b23d.data import PairDataset  # noqa: E402
from b23d.geometry import apply_transform, backproject  # noqa: E402
from b23d.metrics import MetricThresholds  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="prepared root")
    parser.add_argument("--split", default="test")
    parser.add_argument("--preset", default="synth-small", help="image size and max_points from this preset")
    parser.add_argument("--max-points", type=int, help="override the preset's max_points (0: no subsampling)")
    parser.add_argument("--every", type=int, default=17, help="use every N-th pair")
    parser.add_argument(
        "--overlap", type=float, default=0.2, help="m: a pixel with a point this close overlaps"
    )
    args = parser.parse_args(argv)
    config = get_config(args.preset)
    max_points = config.point_backbone.max_points if args.max_points is None else args.max_points or None
    dataset = PairDataset(args.data, args.split, image_size=config.image_size, max_points=max_points)
    radius = MetricThresholds().inlier_radius
    shares, counts = [], []
    for index in range(0, len(dataset), args.every):
        sample = dataset[index]
        depth = sample.depth.numpy()
        rows, cols = np.nonzero(depth > 0)
        pixels = np.stack([cols, rows], axis=1).astype(np.float64)  # (P, 2) (u, v)
        camera_points = backproject(
            pixels, depth[rows, cols].astype(np.float64), sample.intrinsics.double().numpy()
        )
        points = apply_transform(
            sample.cloud_to_image.double().numpy(), sample.points.double().numpy()
        )  # (N, 3)
        distance, _ = cKDTree(points).query(camera_points)  # (P,) to the nearest point, camera frame
        overlapping = distance < args.overlap
        shares.append(float(np.mean(distance[overlapping] < radius)))
        counts.append(len(points))
    print(
        f"{args.data} {args.split}: {len(shares)} pairs, {np.mean(counts):.0f} points each; share of "
        f"overlapping pixels with a point within {100 * radius:.0f} cm: mean {np.mean(shares):.3f} "
        f"(min {np.min(shares):.3f}, max {np.max(shares):.3f})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
