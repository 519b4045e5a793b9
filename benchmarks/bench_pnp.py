"""Robust PnP solvers on cached correspondences: time per pair and registration recall, same run.

Step 1 (once per checkpoint and data): the checkpoint's fine matches of every pair of a prepared split,
without pose estimation, kept in ``--cache`` (one npz per pair: matches, intrinsics, ground truth, the
fragment's points). Step 2: every solver of :mod:`b23d.model.pose` at each threshold on the same matches,
interleaved pair by pair so that a busy machine slows all of them alike. Prints per solver and threshold
the median / mean time per pair, RR (macro over scenes, RMSE < 0.1 m, as ``b23d eval``) and the time
ratio to the reference (``opencv-p3p``) at the same threshold.

    .venv/bin/python benchmarks/bench_pnp.py --checkpoint assets/trained.safetensors \\
        --data PREPARED_ROOT --split test --cache /tmp/pnp-cache [--thresholds 4 8] [--limit N]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from b23d.metrics import registration_rmse
from b23d.model.pose import SOLVERS, PnPRansac

RMSE_THRESHOLD = 0.1  # metres: the paper's registration criterion


def cache_matches(checkpoint: Path, data: Path, split: str, cache: Path, limit: int | None) -> list[Path]:
    """One npz per pair of the checkpoint's fine matches (built only where missing)."""
    from b23d.checkpoint import file_digest, model_from_checkpoint
    from b23d.data import PairDataset

    folder = cache / f"{file_digest(checkpoint, 16)}-{split}"
    model, ckpt = model_from_checkpoint(checkpoint, "cpu", {"estimate_pose": False})
    dataset = PairDataset(
        data, split, image_size=ckpt.config.image_size, max_points=ckpt.config.point_backbone.max_points
    )
    count = len(dataset) if limit is None else min(limit, len(dataset))
    paths = []
    for index in range(count):
        path = folder / f"{index:05d}.npz"
        if not path.is_file():
            sample = dataset[index]
            output = model.predict(sample)
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(
                path,
                pixels=output.fine.pixels.numpy().astype(np.float64),
                points=output.fine.points.numpy().astype(np.float64),
                intrinsics=sample.intrinsics.numpy().astype(np.float64),
                truth=sample.cloud_to_image.numpy().astype(np.float64),
                cloud=sample.points.numpy(),
                scene=np.array(sample.scene_name),
            )
        paths.append(path)
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True, help="prepared data root")
    parser.add_argument("--split", default="test")
    parser.add_argument("--cache", type=Path, required=True, help="folder for the cached matches")
    parser.add_argument("--thresholds", type=float, nargs="+", default=[4.0, 8.0], metavar="PX")
    parser.add_argument("--limit", type=int, default=None, help="only the first N pairs")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    paths = cache_matches(args.checkpoint, args.data, args.split, args.cache, args.limit)
    pairs = []
    for path in paths:
        with np.load(path) as arrays:
            pairs.append({key: arrays[key] for key in arrays.files})
    sizes = [len(p["pixels"]) for p in pairs]
    print(
        f"{len(pairs)} pairs of {args.data} ({args.split}), {args.checkpoint.name}: "
        f"{statistics.median(sizes):.0f} matches per pair (median), {args.threads} thread(s)"
    )

    configs = [(solver, threshold) for threshold in args.thresholds for solver in SOLVERS]
    estimators = {c: PnPRansac(reprojection_error=c[1], solver=c[0]) for c in configs}
    times: dict[tuple[str, float], list[float]] = defaultdict(list)
    registered: dict[tuple[str, float], dict[str, list[bool]]] = defaultdict(lambda: defaultdict(list))
    failures: dict[tuple[str, float], int] = defaultdict(int)
    for pair in pairs:
        pixels, points = torch.from_numpy(pair["pixels"]), torch.from_numpy(pair["points"])
        intrinsics = torch.from_numpy(pair["intrinsics"])
        for config in configs:  # interleaved: contention hits every solver alike
            start = time.perf_counter()
            estimate = estimators[config](pixels, points, intrinsics)
            times[config].append(time.perf_counter() - start)
            ok = estimate.success
            if ok:
                rmse = registration_rmse(pair["cloud"], pair["truth"], estimate.transform.numpy())
                ok = rmse < RMSE_THRESHOLD
            else:
                failures[config] += 1
            registered[config][str(pair["scene"])].append(bool(ok))

    print(f"\n{'solver':<12} {'px':>4} {'median ms':>10} {'mean ms':>9} {'x ref':>7} {'RR':>7} {'failed':>7}")
    for config in configs:
        solver, threshold = config
        reference = statistics.mean(times[("opencv-p3p", threshold)])
        mean = statistics.mean(times[config])
        recall = statistics.mean(statistics.mean(v) for v in registered[config].values())
        print(
            f"{solver:<12} {threshold:>4g} {1e3 * statistics.median(times[config]):>10.1f} "
            f"{1e3 * mean:>9.1f} {mean / reference:>7.3f} "
            f"{recall:>7.1%} {failures[config]:>7d}"
        )


if __name__ == "__main__":
    main()
