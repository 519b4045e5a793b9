"""``b23d eval``: a checkpoint on a prepared split, measured as the paper measures (see b23d.metrics).

Per pair: eval-mode inference, the ground-truth patch overlaps for the patch inlier ratio, and the
paper's metrics; then per-scene means and their macro average. With ``--cache DIR`` every pair's
correspondences, pose and RANSAC inliers are kept as one ``.npz`` under ``DIR/<checkpoint digest>/``, so
the viewers and later audits reuse them without the model.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from b23d.checkpoint import CheckpointError, file_digest, model_from_checkpoint
from b23d.config import parse_overrides
from b23d.device import pick_device
from b23d.fileio import atomic_write
from b23d.metrics import MetricsSummary, PairMetrics, aggregate, evaluate_output, format_table
from b23d.options import add_device_argument, add_override_argument
from b23d.precision import add_precision_argument


@dataclass
class EvaluationResult:
    summary: MetricsSummary
    pairs: list[tuple[str, PairMetrics]]
    checkpoint: str
    split: str
    pose_failures: list[str] = field(default_factory=list)  # per pair: why its pose failed ("" if not)
    seconds: list[float] = field(default_factory=list)  # per pair: inference + pose + metrics
    precision: str = "fp32"

    def to_dict(self) -> dict[str, Any]:
        """The JSON written by ``--json``: ``{"scenes", "mean", "checkpoint", "split", "precision",
        "pairs"}``; each pair with its metrics, ``pose_failure`` and ``seconds``."""
        pairs = [
            {"scene": scene, **_finite(asdict(m)), "pose_failure": failure, "seconds": round(seconds, 4)}
            for (scene, m), failure, seconds in zip(self.pairs, self.pose_failures, self.seconds, strict=True)
        ]
        return {
            **self.summary.to_dict(),
            "checkpoint": self.checkpoint,
            "split": self.split,
            "precision": self.precision,
            "pairs": pairs,
        }


def _finite(values: dict[str, Any]) -> dict[str, Any]:
    # JSON has no NaN / inf: undefined values (RRE of a failed pair) become null.
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in values.items()}


def _cache_arrays(output, metrics: PairMetrics) -> dict[str, np.ndarray]:
    inliers = output.pose_estimate.inliers if output.pose_estimate is not None else None
    return {
        "fine_pixels": output.fine.pixels.cpu().numpy().astype(np.float32),
        "fine_points": output.fine.points.cpu().numpy().astype(np.float32),
        "fine_scores": output.fine.scores.cpu().numpy().astype(np.float32),
        "coarse_image_indices": output.coarse.image_indices.cpu().numpy(),
        "coarse_node_indices": output.coarse.node_indices.cpu().numpy(),
        "coarse_scores": output.coarse.scores.cpu().numpy().astype(np.float32),
        "inliers": (np.zeros(0, bool) if inliers is None else inliers.cpu().numpy().astype(bool)),
        "pose": (np.full((4, 4), np.nan) if output.pose is None else output.pose.cpu().numpy()),
        "pose_failure": np.array(_pose_failure(output)),
        "metrics": np.array(json.dumps(_finite(asdict(metrics)))),
    }


def _pose_failure(output) -> str:
    estimate = output.pose_estimate
    if estimate is None:
        return "pose estimation off (estimate_pose=False)"
    return estimate.failure


def _float32_features(output):
    # bf16 autocast leaves features in bf16; the metrics and the cache read them as float32.
    from b23d.model.container import map_tensors

    return map_tensors(output, lambda t: t.float() if t.dtype in (torch.bfloat16, torch.float16) else t)


def evaluate(
    checkpoint: str | Path,
    data: str | Path,
    split: str = "test",
    *,
    device: str = "cpu",
    cache: str | Path | None = None,
    limit: int | None = None,
    progress: bool = True,
    overrides: dict[str, Any] | None = None,
    precision: str = "fp32",
) -> EvaluationResult:
    """Evaluate ``checkpoint`` on ``split`` of the prepared root ``data``.

    ``precision``: ``fp32``, ``bf16`` or ``auto`` (:func:`b23d.precision.resolve_precision`); bf16 runs
    the network under autocast, pose estimation and metrics in float64 / float32 as always.
    """
    from tqdm import tqdm

    from b23d.allocator import tune_allocator
    from b23d.data import PairDataset
    from b23d.losses.targets import output_patch_targets
    from b23d.precision import resolve_precision

    tune_allocator()
    if cache is not None:
        check_cache_folder(Path(cache))  # before the model loads: a bad --cache fails at once, by name
    model, ckpt = model_from_checkpoint(checkpoint, device, overrides)
    resolved = resolve_precision(precision, device)
    resolved.prepare(model)
    config = ckpt.config
    dataset = PairDataset(
        data, split, image_size=config.image_size, max_points=config.point_backbone.max_points
    )
    if len(dataset) == 0:
        raise ValueError(f"{data}: split {split!r} has no pairs")
    # The checkpoint's content, the data set's (its root and the split's metadata) and the overrides: two
    # data roots sharing one --cache would otherwise mix their NNNNN.npz files.
    cache_key = f"{file_digest(checkpoint, 16)}-{_data_key(dataset)}" + (
        f"-{_overrides_key(overrides)}" if overrides else ""
    )
    cache_dir = Path(cache) / cache_key if cache is not None else None
    count = len(dataset) if limit is None else min(limit, len(dataset))
    per_pair: list[tuple[str, PairMetrics]] = []
    failures: list[str] = []
    seconds: list[float] = []
    for index in tqdm(range(count), desc=f"eval {split}", disable=not progress, dynamic_ncols=True):
        sample = dataset[index]
        start = time.perf_counter()
        with resolved.autocast():
            output = model.predict(sample)
        output = _float32_features(output)
        patch_targets = output_patch_targets(sample, output, config.loss)
        metrics = evaluate_output(sample, output.cpu(), patch_targets=patch_targets.cpu())
        seconds.append(time.perf_counter() - start)
        per_pair.append((sample.scene_name, metrics))
        failures.append(_pose_failure(output))
        if cache_dir is not None:
            path = cache_dir / split / f"{index:05d}.npz"
            arrays = _cache_arrays(output, metrics)
            atomic_write(path, lambda tmp, arrays=arrays: _save_npz(tmp, arrays))
    return EvaluationResult(
        aggregate(per_pair), per_pair, str(checkpoint), split, failures, seconds, resolved.name
    )


def check_cache_folder(cache: Path) -> None:
    """ValueError naming ``--cache`` when it is not a folder that can be written (created if missing)."""
    import tempfile

    if cache.exists() and not cache.is_dir():
        raise ValueError(f"--cache {cache}: not a folder")
    try:
        cache.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=cache):
            pass
    except OSError as error:
        raise ValueError(f"--cache {cache}: cannot write there ({error.strerror or error})") from None


def _data_key(dataset) -> str:
    import hashlib

    digest = hashlib.sha256(str(dataset.root.resolve()).encode())
    digest.update(Path(dataset.metadata_file).read_bytes())
    return digest.hexdigest()[:8]


def _overrides_key(overrides: dict[str, Any]) -> str:
    import hashlib

    return hashlib.sha256(json.dumps(overrides, sort_keys=True).encode()).hexdigest()[:8]


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint", required=True, type=Path, help=".pt training checkpoint or .safetensors"
    )
    parser.add_argument("--data", required=True, type=Path, help="prepared data root (metadata/, data/)")
    parser.add_argument("--split", default="test", choices=["train", "val", "test"])
    parser.add_argument("--json", type=Path, default=None, metavar="OUT", help="write the results as JSON")
    parser.add_argument("--cache", type=Path, default=None, metavar="DIR", help="keep one npz per pair")
    add_device_argument(parser, default="cpu")
    parser.add_argument("--limit", type=int, default=None, help="evaluate only the first N pairs")
    add_override_argument(parser, "change an inference setting, e.g. matching__fine_min_similarity=0.5")
    parser.add_argument("--no-progress", action="store_true")
    add_precision_argument(parser)
    parser.add_argument("--threads", type=int, default=None, help="intra-op threads (default: torch's)")


def main(args: argparse.Namespace) -> int:
    if args.limit is not None and args.limit <= 0:
        raise ValueError(f"--limit must be positive, got {args.limit}")
    if args.threads is not None:
        if args.threads <= 0:
            raise ValueError(f"--threads must be positive, got {args.threads}")
        torch.set_num_threads(args.threads)
    try:
        result = evaluate(
            args.checkpoint,
            args.data,
            args.split,
            device=pick_device(args.device),
            cache=args.cache,
            limit=args.limit,
            progress=not args.no_progress,
            overrides=parse_overrides(args.override),
            precision=args.precision,
        )
    except CheckpointError as error:
        raise ValueError(str(error)) from None
    per_pair = sum(result.seconds) / max(len(result.seconds), 1)
    print(
        f"{args.checkpoint} on {args.data} ({args.split}, {len(result.pairs)} pairs, {result.precision}, "
        f"{per_pair:.3f} s per pair)"
    )
    print(format_table({Path(args.checkpoint).stem: result.summary}))
    if args.json is not None:
        text = json.dumps(result.to_dict(), indent=2)
        atomic_write(args.json, lambda tmp: tmp.write_text(text))
        print(f"wrote {args.json}")
    return 0
