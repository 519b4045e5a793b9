"""The modality gap across checkpoints (the paper's Figure 1b): t-SNE and MMD of image vs point features.

``python -m viz gap --checkpoints CK... --data DIR [--pairs N] [--out FILE.rrd] [--json OUT]``

For each checkpoint, the transformer outputs f_i' (image patch tokens) and f_p' (point nodes), what AMAM's
domain classifier sees, are collected on a fixed set of pairs (``pairs`` indices spread evenly over the
split), pooled per modality and subsampled to at most ``max_per_modality`` each (fixed seed). On that
subsample:

- the MMD between the two sets (:mod:`viz.analysis.mmd`: Gaussian kernel, median-heuristic bandwidth on the
  pooled sample, unbiased estimator), the number the paper prints under each t-SNE plot;
- a 2D t-SNE embedding of both sets together (``init="pca"``, fixed ``random_state``, one thread:
  deterministic), coloured by modality.

Results are cached under ``cache_dir``, keyed by the SHA-256 of the checkpoint file's bytes plus the
data, pairs and settings: re-running with one more checkpoint only computes that one. The Rerun recording
of the results is :func:`viz.rerun.gap.record_gap`'s, the command line :mod:`viz.cli.gap`'s.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from b23d.fileio import atomic_write
from viz.analysis.mmd import mmd2_unbiased

CACHE_VERSION = 1
IMAGE_LABEL, POINT_LABEL = 1, 0  # AMAM's domain labels


@dataclass(frozen=True)
class GapSettings:
    split: str = "test"
    pairs: int = 8  # pairs whose features are pooled
    max_per_modality: int = 1000  # subsample per modality for the MMD and the t-SNE
    perplexity: float = 30.0  # t-SNE; lowered to (n - 1) / 3 for small samples
    seed: int = 0  # subsampling and t-SNE

    def __post_init__(self) -> None:
        if self.pairs < 1:
            raise ValueError(f"--pairs must be >= 1, got {self.pairs}")
        if self.max_per_modality < 2:
            raise ValueError(f"--max-per-modality must be >= 2, got {self.max_per_modality}")
        if not self.perplexity > 0:
            raise ValueError(f"--perplexity must be positive, got {self.perplexity}")


@dataclass
class GapResult:
    """The modality gap of one checkpoint."""

    checkpoint: str  # path as given
    label: str  # "run step N"
    step: int
    sha256: str  # of the checkpoint file
    pair_indices: list[int]
    mmd2: float  # unbiased MMD^2 estimate
    mmd: float  # sqrt(max(mmd2, 0))
    bandwidth: float  # Gaussian kernel sigma (median heuristic)
    num_image: int  # image tokens pooled over the pairs, before subsampling
    num_point: int  # point nodes pooled over the pairs
    embedding: np.ndarray  # (Ni' + Np', 2) float32 t-SNE, centred, max |coordinate| = 1
    modality: np.ndarray  # (Ni' + Np',) int64 IMAGE_LABEL / POINT_LABEL of each embedded point
    cached: bool = False  # read from the cache, not computed

    def summary(self) -> dict[str, Any]:
        """JSON-able scalars (everything but the embedding)."""
        skip = {"embedding", "modality", "cached"}
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in skip}


def pair_indices(num_pairs_in_split: int, pairs: int) -> list[int]:
    """``pairs`` indices spread evenly over a split of ``num_pairs_in_split`` (all when fewer)."""
    if num_pairs_in_split <= 0:
        raise ValueError("the split has no pairs")
    count = min(pairs, num_pairs_in_split)
    return sorted({int(round(x)) for x in np.linspace(0, num_pairs_in_split - 1, count)})


@torch.no_grad()
def collect_features(model: torch.nn.Module, samples) -> tuple[np.ndarray, np.ndarray]:
    """Pooled transformer outputs over ``samples``: image tokens (Ni, D) and point nodes (Np, D)."""
    from viz.trace.probe import Probe

    image, points = [], []
    with Probe(model, stop_after="transformer") as probe:
        for sample in samples:
            probe.run(sample)
            image_tokens, point_nodes = probe.captured["transformer"]  # (h*w, D), (M, D)
            image.append(image_tokens.float().cpu().numpy())
            points.append(point_nodes.float().cpu().numpy())
    return np.concatenate(image), np.concatenate(points)


def subsample_features(
    image: np.ndarray, points: np.ndarray, settings: GapSettings
) -> tuple[np.ndarray, np.ndarray]:
    """At most ``settings.max_per_modality`` rows of each, drawn with ``settings.seed`` (the MMD's input)."""
    rng = np.random.default_rng(settings.seed)

    def subsample(x: np.ndarray) -> np.ndarray:
        if len(x) <= settings.max_per_modality:
            return x
        return x[np.sort(rng.choice(len(x), settings.max_per_modality, replace=False))]

    return subsample(image), subsample(points)


def embed(image: np.ndarray, points: np.ndarray, settings: GapSettings) -> tuple[np.ndarray, np.ndarray, Any]:
    """Subsample both sets, then their MMD and joint t-SNE. Returns (embedding, modality, MMDResult)."""
    from sklearn.manifold import TSNE
    from threadpoolctl import threadpool_limits

    image, points = subsample_features(image, points, settings)
    mmd = mmd2_unbiased(image, points)
    both = np.concatenate([image, points]).astype(np.float64)
    perplexity = min(settings.perplexity, (len(both) - 1) / 3.0)
    tsne = TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=settings.seed)
    # One thread: Barnes-Hut's parallel gradient sums in a thread-dependent order (the embedding would
    # depend on the machine), and on a busy machine OpenMP threads are over 10x slower.
    with threadpool_limits(limits=1):
        embedding = tsne.fit_transform(both)
    embedding -= embedding.mean(axis=0)
    embedding /= max(float(np.abs(embedding).max()), 1e-12)  # t-SNE's scale is arbitrary
    modality = np.concatenate([np.full(len(image), IMAGE_LABEL), np.full(len(points), POINT_LABEL)])
    return embedding.astype(np.float32), modality.astype(np.int64), mmd


def analyse_checkpoint(
    path: str | Path,
    data: str | Path,
    settings: GapSettings = GapSettings(),
    *,
    cache_dir: str | Path | None = None,
    device: torch.device | str = "cpu",
) -> GapResult:
    """The modality gap of one checkpoint on ``settings.pairs`` pairs of ``data``'s split (cached)."""
    from b23d.checkpoint import file_digest
    from b23d.data import PairDataset
    from b23d.data.dataset import metadata_path
    from viz.trace.checkpoints import checkpoint_label, load_model_snapshot

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--checkpoints: {path} not found")
    metadata_digest = file_digest(metadata_path(Path(data), settings.split))

    def cache_file(checkpoint_digest: str) -> Path | None:
        key = hashlib.sha256(
            json.dumps(
                {
                    "version": CACHE_VERSION,
                    "checkpoint": checkpoint_digest,
                    "metadata": metadata_digest,
                    "data": str(Path(data).resolve()),
                    "settings": dataclasses.asdict(settings),
                },
                sort_keys=True,
            ).encode()
        ).hexdigest()
        return None if cache_dir is None else Path(cache_dir) / f"{key}.npz"

    hit = None if cache_dir is None else cache_file(file_digest(path))
    if hit is not None and hit.is_file():
        cached = _read_cache(hit)
        if cached is not None:
            label = checkpoint_label(path, cached.step)  # the same weights may sit in another run folder
            return dataclasses.replace(cached, checkpoint=str(path), label=label, cached=True)

    # The result is filed under the digest of the bytes the model came from, whatever the file holds now.
    model, checkpoint, digest = load_model_snapshot(path, device)
    config = model.config
    dataset = PairDataset(
        data, settings.split, image_size=config.image_size, max_points=config.point_backbone.max_points
    )
    indices = pair_indices(len(dataset), settings.pairs)
    image, points = collect_features(model, (dataset[i] for i in indices))
    embedding, modality, mmd = embed(image, points, settings)
    result = GapResult(
        checkpoint=str(path),
        label=checkpoint_label(path, checkpoint.step),
        step=checkpoint.step,
        sha256=digest,
        pair_indices=indices,
        mmd2=mmd.mmd2,
        mmd=mmd.mmd,
        bandwidth=mmd.bandwidth,
        num_image=len(image),
        num_point=len(points),
        embedding=embedding,
        modality=modality,
    )
    destination = cache_file(digest)
    if destination is not None:
        _write_cache(destination, result)
    return result


def analyse(
    checkpoints: list[str | Path],
    data: str | Path,
    settings: GapSettings = GapSettings(),
    *,
    cache_dir: str | Path | None = None,
    device: torch.device | str = "cpu",
) -> list[GapResult]:
    """:func:`analyse_checkpoint` for each checkpoint, in the order given."""
    return [analyse_checkpoint(c, data, settings, cache_dir=cache_dir, device=device) for c in checkpoints]


def write_json(results: list[GapResult], settings: GapSettings, path: str | Path) -> Path:
    """``{"settings": ..., "checkpoints": [{label, step, mmd, mmd2, bandwidth, sha256, ...}, ...]}``."""
    payload = {"settings": dataclasses.asdict(settings), "checkpoints": [r.summary() for r in results]}
    text = json.dumps(payload, indent=2) + "\n"
    atomic_write(Path(path), lambda tmp: tmp.write_text(text, encoding="utf-8"))
    return Path(path)


def _write_cache(path: Path, result: GapResult) -> None:
    header = json.dumps(result.summary())

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            np.savez(handle, embedding=result.embedding, modality=result.modality, header=np.array(header))

    atomic_write(path, write)


def _read_cache(path: Path) -> GapResult | None:
    """The cached result, or None when the file is unreadable (it is then recomputed)."""
    try:
        with np.load(path, allow_pickle=False) as archive:
            summary = json.loads(str(archive["header"]))
            return GapResult(**summary, embedding=archive["embedding"], modality=archive["modality"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/b23d/gap`` (``~/.cache/b23d/gap``)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "b23d" / "gap"


__all__ = [
    "GapResult",
    "GapSettings",
    "analyse",
    "analyse_checkpoint",
    "collect_features",
    "default_cache_dir",
    "embed",
    "pair_indices",
    "subsample_features",
    "write_json",
]
