"""How far off are the fine matches, and would a looser RANSAC threshold register them?

    .venv/bin/python benchmarks/fine_match_errors.py --checkpoint assets/trained.safetensors \\
        --data runs/synth-bench/prepared --split val [--every 1] [--thresholds 4 8 16 32]

For every ``--every``-th pair of the split, the checkpoint's eval forward runs once with the fine threshold
off; the matches its own threshold keeps (``0.5 (1 + cos) > fine_min_similarity``) are a subset of these.
For both sets it prints the share of matches whose reprojection under the ground-truth pose lies within
2, 4, 8, 16 and 32 px of the matched pixel (and the median), then the registration recall (RMSE < 0.1 m,
micro over the pairs) of the checkpoint's PnP solver at each RANSAC threshold in ``--thresholds`` (px).
A set of near misses would register at a looser threshold; matches that are simply wrong would not.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from b23d.checkpoint import load_checkpoint, model_from_checkpoint  # noqa: E402
from b23d.data import PairDataset  # noqa: E402
from b23d.metrics import MetricThresholds, pose_errors  # noqa: E402
from b23d.model.pose import PnPRansac  # noqa: E402

WITHIN_PX = (2, 4, 8, 16, 32)


def reprojection_errors(sample, pixels: torch.Tensor, points: torch.Tensor) -> np.ndarray:
    """(F,) px between each matched pixel and its point projected with the ground-truth pose."""
    transform, intrinsics = sample.cloud_to_image.double(), sample.intrinsics.double()
    camera = points.double() @ transform[:3, :3].T + transform[:3, 3]  # (F, 3)
    projected = camera @ intrinsics.T
    uv = projected[:, :2] / projected[:, 2:3].clamp_min(1e-9)
    return (uv - pixels.double()).norm(dim=1).numpy()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True, help="prepared root")
    parser.add_argument("--split", default="val")
    parser.add_argument("--every", type=int, default=1, help="every N-th pair of the split")
    parser.add_argument("--thresholds", type=float, nargs="+", default=[4.0, 8.0, 16.0, 32.0])
    args = parser.parse_args(argv)
    torch.set_grad_enabled(False)
    own_threshold = load_checkpoint(args.checkpoint).config.matching.fine_min_similarity
    model, ckpt = model_from_checkpoint(args.checkpoint, "cpu", {"matching__fine_min_similarity": 0.0})
    config = ckpt.config
    solvers = {t: PnPRansac.from_config(replace(config.pose, reprojection_error=t)) for t in args.thresholds}
    dataset = PairDataset(
        args.data, args.split, image_size=config.image_size, max_points=config.point_backbone.max_points
    )
    registration = MetricThresholds().registration_rmse
    errors: dict[str, list[np.ndarray]] = {"own threshold": [], "no threshold": []}
    registered = {(name, t): 0 for name in errors for t in args.thresholds}
    pairs = 0
    for index in range(0, len(dataset), args.every):
        sample = dataset[index]
        fine = model.predict(sample).fine
        kept = 0.5 * (1.0 + fine.scores) > own_threshold  # (F,) what the checkpoint's own setting keeps
        pairs += 1
        for name, mask in (("own threshold", kept), ("no threshold", torch.ones_like(kept))):
            pixels, points = fine.pixels[mask], fine.points[mask]
            errors[name].append(reprojection_errors(sample, pixels, points))
            for threshold in args.thresholds:
                if len(pixels) < config.pose.min_correspondences:
                    continue
                estimate = solvers[threshold](pixels.float(), points.float(), sample.intrinsics.float())
                if estimate.success:
                    transform = estimate.transform.double().numpy()
                    rmse = pose_errors(sample.points.numpy(), sample.cloud_to_image.numpy(), transform)[0]
                    registered[(name, threshold)] += int(rmse < registration)
    print(f"{args.checkpoint} on {pairs} {args.split} pairs (own fine threshold {own_threshold:g})")
    header = " | ".join(f"<= {px} px" for px in WITHIN_PX)
    print(f"| matches | count | median px | {header} |")
    print("|" + " --- |" * (3 + len(WITHIN_PX)))
    for name, parts in errors.items():
        values = np.concatenate(parts) if parts else np.zeros(0)
        shares = " | ".join(f"{(values <= px).mean():.1%}" if len(values) else "-" for px in WITHIN_PX)
        median = f"{np.median(values):.1f}" if len(values) else "-"
        print(f"| {name} | {len(values)} | {median} | {shares} |")
    print()
    print("| matches | " + " | ".join(f"RR at {t:g} px" for t in args.thresholds) + " |")
    print("|" + " --- |" * (1 + len(args.thresholds)))
    for name in errors:
        cells = " | ".join(f"{registered[(name, t)] / max(pairs, 1):.1%}" for t in args.thresholds)
        print(f"| {name} | {cells} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
