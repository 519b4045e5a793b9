"""Maximum Mean Discrepancy between two feature sets: the modality-gap number of the paper's Figure 1b.

Choices (the paper names MMD but not its estimator):

- Gaussian kernel ``k(x, y) = exp(-||x - y||^2 / (2 sigma^2))``: characteristic, so MMD = 0 only when
  the two distributions are equal.
- Bandwidth ``sigma`` by the median heuristic on the *pooled* sample (Gretton et al. 2012): the median
  of all pairwise distances between distinct points of ``X u Y``. It adapts to the features' scale, so
  checkpoints whose features grow or shrink stay comparable; pass ``bandwidth`` to fix it instead.
- The unbiased U-statistic ``MMD^2_u`` (Gretton et al. 2012, eq. 3): within-set sums leave out the
  diagonal. It is unbiased and can be slightly negative for two samples of one distribution; ``mmd``
  reports ``sqrt(max(MMD^2_u, 0))``.

With fixed bandwidth, two Gaussians ``N(mu1, s^2 I_d)`` and ``N(mu2, s^2 I_d)`` have the closed form
``MMD^2 = 2 c (1 - exp(-||mu1 - mu2||^2 / (2 (sigma^2 + 2 s^2))))`` with ``c = (sigma^2 /
(sigma^2 + 2 s^2))^(d / 2)`` (:func:`gaussian_mmd2`), which the tests check the estimator against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.distance import cdist, pdist


@dataclass(frozen=True)
class MMDResult:
    mmd2: float  # unbiased estimate of MMD^2 (may be slightly negative)
    bandwidth: float  # sigma of the Gaussian kernel used
    num_x: int
    num_y: int

    @property
    def mmd(self) -> float:
        """sqrt(max(MMD^2_u, 0))."""
        return float(np.sqrt(max(self.mmd2, 0.0)))


def median_bandwidth(x: np.ndarray, y: np.ndarray, max_points: int = 4000) -> float:
    """Median pairwise Euclidean distance between distinct points of the pooled sample (N, D) u (M, D).

    Above ``max_points`` pooled points the median is taken over a fixed-seed subsample of that size
    (the pairwise distances grow quadratically; the median barely moves).
    """
    pooled = np.concatenate([x, y]).astype(np.float64)
    if len(pooled) > max_points:
        pooled = pooled[np.random.default_rng(0).choice(len(pooled), max_points, replace=False)]
    distances = pdist(pooled)
    median = float(np.median(distances)) if distances.size else 0.0
    if not median > 0:
        raise ValueError("median_bandwidth: all points coincide; the median heuristic is undefined")
    return median


def mmd2_unbiased(x: np.ndarray, y: np.ndarray, bandwidth: float | None = None) -> MMDResult:
    """Unbiased MMD^2 between samples ``x`` (N, D) and ``y`` (M, D) with a Gaussian kernel.

    Args:
        x, y: the two samples, at least 2 rows each and the same width.
        bandwidth: kernel sigma; None = median heuristic on the pooled sample.
    """
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"mmd2_unbiased: expected (N, D) and (M, D) samples, got {x.shape} and {y.shape}")
    n, m = len(x), len(y)
    if n < 2 or m < 2:
        raise ValueError(f"mmd2_unbiased: need at least 2 samples per set, got {n} and {m}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("mmd2_unbiased: samples contain NaN or infinite values")
    sigma = median_bandwidth(x, y) if bandwidth is None else float(bandwidth)
    if not sigma > 0:
        raise ValueError(f"mmd2_unbiased: bandwidth must be positive, got {bandwidth}")
    gamma = 1.0 / (2.0 * sigma * sigma)
    # pdist holds each unordered pair once: the off-diagonal sum is twice its kernel sum.
    k_xx = 2.0 * np.exp(-gamma * pdist(x, "sqeuclidean")).sum() / (n * (n - 1))
    k_yy = 2.0 * np.exp(-gamma * pdist(y, "sqeuclidean")).sum() / (m * (m - 1))
    k_xy = np.exp(-gamma * cdist(x, y, "sqeuclidean")).mean()
    return MMDResult(float(k_xx + k_yy - 2.0 * k_xy), sigma, n, m)


def gaussian_mmd2(mean_x: np.ndarray, mean_y: np.ndarray, std: float, bandwidth: float) -> float:
    """Population MMD^2 between N(mean_x, std^2 I) and N(mean_y, std^2 I) under the Gaussian kernel."""
    mean_x, mean_y = np.asarray(mean_x, dtype=np.float64), np.asarray(mean_y, dtype=np.float64)
    dim = mean_x.size
    spread = bandwidth**2 + 2.0 * std**2  # X - X' ~ N(0, 2 std^2 I) adds to the kernel's sigma^2
    scale = (bandwidth**2 / spread) ** (dim / 2.0)
    return float(2.0 * scale * (1.0 - np.exp(-np.sum((mean_x - mean_y) ** 2) / (2.0 * spread))))


__all__ = ["MMDResult", "gaussian_mmd2", "median_bandwidth", "mmd2_unbiased"]
