"""Ground-truth patch pairs and pixel-point correspondences, computed from a sample's ground truth.

Computed *outside* the model's forward (the network never sees ground truth). Everything runs on CPU
NumPy copies; the results are tensors on the points' device.

Pixel-point rule (2D3D-MATR): pixel ``x`` (with valid depth) and point ``p`` correspond when the pixel
back-projected with its depth lies within ``radius_3d`` (3.75 cm) of ``p`` moved into the camera frame
AND ``p`` projects within ``radius_2d`` (8 px) of the pixel centre (:mod:`b23d.geometry` convention).

Patch-pair overlap of image token ``i`` (any scale) and point patch ``j``::

    image_ratio = |{x in i, valid depth : some p in j corresponds to x}| / |{x in i, valid depth}|
    point_ratio = |{p in j : some x in i corresponds to p}| / |{p in j}|
    overlap     = min(image_ratio, point_ratio)

These are the two directional ratios of 2D3D-MATR's ground truth, whose loss takes their min for the
positives. Two differences, both deliberate: 2D3D-MATR tests each pixel (point) only against its nearest
point (pixel) in 3D inside the candidate patch; we ask whether *any* member corresponds, which is the rule
as stated and costs nothing extra here. As in 2D3D-MATR, pixels are sampled on a stride grid
(``pixel_stride`` 2: pixels with even ``u`` and ``v``) for the patch ratios; a token's "pixels" are its
grid pixels. Fine correspondences use full resolution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch

from b23d.data.sample import PairSample
from b23d.geometry import apply_transform, backproject, project
from b23d.model.container import TensorContainer
from b23d.model.image_patches import ImagePatchLayout

if TYPE_CHECKING:
    from b23d.config import LossConfig
    from b23d.model.outputs import B23DOutput


class PointPatchesLike(Protocol):
    """What the targets need of :class:`b23d.model.point_patches.PointPatches`."""

    knn_indices: torch.Tensor  # (M, K) int64 into the points, padded with N
    knn_masks: torch.Tensor  # (M, K) bool
    node_masks: torch.Tensor  # (M,) bool


@dataclass
class PatchTargets(TensorContainer):
    """Sparse ground-truth patch pairs: every (image token, point node) pair with overlap > 0."""

    image_indices: torch.Tensor  # (P,) int64 image token (all scales, layout order)
    node_indices: torch.Tensor  # (P,) int64 point node
    overlaps: torch.Tensor  # (P,) float32 min(image_ratio, point_ratio), in (0, 1]
    image_ratios: torch.Tensor  # (P,) float32 share of the token's valid-depth pixels covered by the node
    point_ratios: torch.Tensor  # (P,) float32 share of the node's points covered by the token
    num_tokens: int  # T
    num_nodes: int  # M

    def __len__(self) -> int:
        return int(self.image_indices.shape[0])

    @property
    def max_overlaps(self) -> torch.Tensor:
        """(P,) max(image_ratio, point_ratio)."""
        return torch.maximum(self.image_ratios, self.point_ratios)

    def dense(self, values: torch.Tensor | None = None) -> torch.Tensor:
        """(T, M) matrix holding ``values`` (default: :attr:`overlaps`) at the pairs, 0 elsewhere."""
        values = self.overlaps if values is None else values
        matrix = values.new_zeros(self.num_tokens, self.num_nodes)
        matrix[self.image_indices, self.node_indices] = values
        return matrix


@dataclass
class FineTargets(TensorContainer):
    """Ground-truth pixel-point correspondences at full resolution, for the fine loss.

    One per point that is visible: its projection's nearest pixel has valid depth whose back-projection
    lies within ``radius_3d`` of the point (the 2D distance is then at most 0.71 px).
    """

    pixels: torch.Tensor  # (C, 2) int64 (u, v) pixel
    point_indices: torch.Tensor  # (C,) int64 into the points
    pixel_points: torch.Tensor  # (C, 3) float32 the pixel back-projected with its depth (camera frame)
    point_points: torch.Tensor  # (C, 3) float32 the point in the camera frame
    point_pixels: torch.Tensor  # (C, 2) float32 the point's projection
    image_width: int

    def __len__(self) -> int:
        return int(self.point_indices.shape[0])

    @property
    def flat_pixels(self) -> torch.Tensor:
        """(C,) int64 row-major pixel index ``v * W + u``."""
        return self.pixels[:, 1] * self.image_width + self.pixels[:, 0]

    def select(self, index: torch.Tensor) -> FineTargets:
        """The correspondences at ``index`` ((S,) int64), in that order."""
        index = index.to(self.pixels.device)
        return FineTargets(
            pixels=self.pixels[index],
            point_indices=self.point_indices[index],
            pixel_points=self.pixel_points[index],
            point_points=self.point_points[index],
            point_pixels=self.point_pixels[index],
            image_width=self.image_width,
        )


@dataclass
class PatchCandidates(TensorContainer):
    """For each fine correspondence, the points of its point's patch (node): the set test-time fine
    matching (:mod:`b23d.model.fine_matching`) weighs the correspondence's pixel against."""

    point_indices: torch.Tensor  # (C, K) int64 candidate points, padded with N
    masks: torch.Tensor  # (C, K) bool, True for real candidates
    dist_3d: torch.Tensor  # (C, K) float32 candidate (camera frame) to the pixel's back-projection, metres
    dist_2d: torch.Tensor  # (C, K) float32 candidate's projection to the pixel, px (inf behind the camera)

    def __len__(self) -> int:
        return int(self.point_indices.shape[0])


def _numpy(x: torch.Tensor | np.ndarray, dtype: type) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def _camera_points(sample: PairSample, points: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points in the camera frame (N, 3), their projections (N, 2) and depths (N,), float64."""
    transform = _numpy(sample.cloud_to_image, np.float64)
    intrinsics = _numpy(sample.intrinsics, np.float64)
    camera = apply_transform(transform, _numpy(points, np.float64))
    uv, z = project(camera, intrinsics)
    return camera, uv, z


def _point_to_node(patches: PointPatchesLike, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """(N,) node of each point (-1: in no valid patch) and (M,) point count of each valid patch."""
    knn_indices = _numpy(patches.knn_indices, np.int64)
    knn_masks = _numpy(patches.knn_masks, bool)
    node_masks = _numpy(patches.node_masks, bool)
    if (
        knn_indices.ndim != 2
        or knn_indices.shape != knn_masks.shape
        or node_masks.shape != knn_indices[:, 0].shape
    ):
        raise ValueError(
            f"point patches: knn_indices {knn_indices.shape}, knn_masks {knn_masks.shape} and node_masks "
            f"{node_masks.shape} must be (M, K), (M, K) and (M,)"
        )
    members = knn_masks & node_masks[:, None] & (knn_indices < num_points)
    node, slot = np.nonzero(members)
    point = knn_indices[node, slot]
    point_node = np.full(num_points, -1, dtype=np.int64)
    point_node[point] = node
    if np.count_nonzero(point_node >= 0) != point.size:
        raise ValueError(
            "point patches: a point belongs to several patches; expected a point-to-node partition"
        )
    return point_node, members.sum(axis=1)


def build_patch_targets(
    sample: PairSample,
    points: torch.Tensor,
    patches: PointPatchesLike,
    layout: ImagePatchLayout,
    *,
    radius_3d: float = 0.0375,
    radius_2d: float = 8.0,
    pixel_stride: int = 2,
) -> PatchTargets:
    """Overlap of every image token with every point patch (see the module docstring).

    Args:
        sample: the pair (depth, intrinsics and ground-truth ``cloud_to_image`` are used).
        points: (N, 3) cloud-frame points the patches index (``B23DOutput.points``).
        patches: the point-to-node partition of ``points`` (M nodes, at most K points each).
        layout: the image's three-scale patch tiling (T tokens).
        pixel_stride: sample pixels every ``pixel_stride`` px for the ratios (must divide the patch size).

    Returns:
        :class:`PatchTargets` with every pair of overlap > 0, sorted by (token, node).
    """
    sample.require_ground_truth("build_patch_targets")
    depth = _numpy(sample.depth, np.float64)
    height, width = depth.shape
    if (height, width) != (layout.height, layout.width):
        raise ValueError(
            f"sample depth is {height}x{width} but the patch layout is {layout.height}x{layout.width}"
        )
    if pixel_stride < 1 or layout.patch_size % pixel_stride:
        raise ValueError(
            f"pixel_stride {pixel_stride} must be >= 1 and divide the patch size {layout.patch_size}"
        )
    # Grid cells a point's 2D disc can reach each way; the disc must span fewer cells than the finest
    # patch, so that each point touches at most 2x2 tokens per scale (step 4 relies on it).
    reach = math.ceil(radius_2d / pixel_stride)
    if 2 * reach >= layout.patch_size // pixel_stride:
        raise ValueError(
            f"radius_2d {radius_2d} px is too large for {layout.patch_size} px patches at pixel_stride "
            f"{pixel_stride} (needs 2 * ceil(radius_2d / stride) < patch_size / stride)"
        )

    num_nodes = int(patches.knn_indices.shape[0])
    num_points = int(points.shape[0])
    point_node, node_sizes = _point_to_node(patches, num_points)
    camera, uv, z = _camera_points(sample, points)
    intrinsics = _numpy(sample.intrinsics, np.float64)

    # 1. Pixel grid with depth, back-projected to the camera frame.
    s = pixel_stride
    grid_h, grid_w = height // s, width // s
    grid_depth = depth[::s, ::s][:grid_h, :grid_w]  # (gh, gw)
    grid_valid = (np.isfinite(grid_depth) & (grid_depth > 0)).ravel()  # (G,)
    grid_uv = np.stack(np.meshgrid(np.arange(grid_w) * s, np.arange(grid_h) * s), -1).reshape(-1, 2)
    grid_points = backproject(grid_uv.astype(np.float64), np.nan_to_num(grid_depth.ravel()), intrinsics)
    grid_points = grid_points.astype(np.float32)  # (G, 3)

    # 2. Candidate points: in a valid patch, in front of the camera, projecting near the image.
    near = (
        (point_node >= 0)
        & (z > 1e-6)
        & (uv[:, 0] > -radius_2d)
        & (uv[:, 0] < width - 1 + radius_2d)
        & (uv[:, 1] > -radius_2d)
        & (uv[:, 1] < height - 1 + radius_2d)
    )
    candidates = np.flatnonzero(near)  # (Nc,)
    cell = uv[candidates] / s  # (Nc, 2) projection in grid units
    base = np.floor(cell).astype(np.int64)
    frac = (cell - base).astype(np.float32)

    # 3. Stencil of grid offsets whose nearest possible distance is inside the 2D radius.
    offsets = np.arange(-reach, reach + 1)
    nearest = np.maximum(np.maximum(-offsets, offsets - 1), 0)
    ox, oy = np.meshgrid(offsets, offsets)
    keep = (nearest[ox + reach] ** 2 + nearest[oy + reach] ** 2) * s * s < radius_2d**2
    ox, oy = ox[keep], oy[keep]  # (S,)

    cx = base[:, :1] + ox  # (Nc, S) grid column
    cy = base[:, 1:] + oy  # (Nc, S) grid row
    inside = (cx >= 0) & (cx < grid_w) & (cy >= 0) & (cy < grid_h)
    flat = np.where(inside, cy * grid_w + cx, 0)  # (Nc, S)
    dist_2d = ((ox - frac[:, :1]) ** 2 + (oy - frac[:, 1:]) ** 2) * (s * s)  # (Nc, S) squared px
    diff = grid_points[flat] - camera[candidates, None, :].astype(np.float32)  # (Nc, S, 3)
    corresponds = (
        inside
        & grid_valid[flat]
        & (dist_2d < radius_2d**2)
        & (np.einsum("nsc,nsc->ns", diff, diff) < radius_3d**2)
    )  # (Nc, S)
    cand_node = point_node[candidates]  # (Nc,)

    # 4. Point side: the tokens of each scale in which a point has a corresponding pixel. A point's
    # stencil spans at most 2x2 tokens, so a 4-bit mask per point and scale records them.
    num_pairs = layout.num_tokens * num_nodes
    point_keys = []
    valid_pixels = np.zeros(layout.num_tokens, dtype=np.int64)
    for scale in range(layout.num_scales):
        cells = layout.patch_pixels(scale) // s
        cols = layout.grid_shapes[scale][1]
        col_lo = (base[:, 0] - reach) // cells  # (Nc,)
        row_lo = (base[:, 1] - reach) // cells
        code = (cx // cells - col_lo[:, None]) + 2 * (cy // cells - row_lo[:, None])  # (Nc, S) in 0..3
        bits = np.bitwise_or.reduce(np.where(corresponds, 1 << code, 0), axis=1)  # (Nc,)
        for k in range(4):
            hit = ((bits >> k) & 1) == 1
            token = layout.offsets[scale] + (row_lo[hit] + k // 2) * cols + col_lo[hit] + k % 2
            point_keys.append(token * num_nodes + cand_node[hit])

        grid_token = (
            layout.offsets[scale]
            + (np.arange(grid_h)[:, None] // cells) * cols
            + (np.arange(grid_w)[None, :] // cells)
        )
        valid_pixels += np.bincount(grid_token.ravel()[grid_valid], minlength=layout.num_tokens)

    # 5. Pixel side: distinct (grid pixel, node) pairs, deduplicated with a bitmap over the nodes hit.
    entry_point, entry_slot = np.nonzero(corresponds)
    entry_pixel = flat[entry_point, entry_slot]
    hit_nodes = cand_node[entry_point]
    used = np.bincount(hit_nodes, minlength=num_nodes) > 0  # (M,) nodes with any pair
    active = np.flatnonzero(used)  # (A,)
    entry_node = (np.cumsum(used) - 1)[hit_nodes]  # rank among the active nodes
    bitmap = np.zeros(active.size * grid_h * grid_w, dtype=bool)
    bitmap[entry_node * (grid_h * grid_w) + entry_pixel] = True
    pair = np.flatnonzero(bitmap)
    pair_node = active[pair // (grid_h * grid_w)]
    pair_pixel = pair % (grid_h * grid_w)
    pair_row, pair_col = pair_pixel // grid_w, pair_pixel % grid_w
    pixel_keys = []
    for scale in range(layout.num_scales):
        cells = layout.patch_pixels(scale) // s
        cols = layout.grid_shapes[scale][1]
        token = layout.offsets[scale] + (pair_row // cells) * cols + pair_col // cells
        pixel_keys.append(token * num_nodes + pair_node)
    shape = (layout.num_tokens, num_nodes)
    point_hits = np.bincount(np.concatenate(point_keys), minlength=num_pairs).reshape(shape)
    pixel_hits = np.bincount(np.concatenate(pixel_keys), minlength=num_pairs).reshape(shape)

    # 6. Ratios; pairs where both are positive.
    token_index, node_index = np.nonzero((point_hits > 0) & (pixel_hits > 0))
    image_ratio = pixel_hits[token_index, node_index] / valid_pixels[token_index]
    point_ratio = point_hits[token_index, node_index] / node_sizes[node_index]

    device = points.device
    as_long = lambda a: torch.as_tensor(a, dtype=torch.long, device=device)  # noqa: E731
    as_float = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)  # noqa: E731
    return PatchTargets(
        image_indices=as_long(token_index),
        node_indices=as_long(node_index),
        overlaps=as_float(np.minimum(image_ratio, point_ratio)),
        image_ratios=as_float(image_ratio),
        point_ratios=as_float(point_ratio),
        num_tokens=layout.num_tokens,
        num_nodes=num_nodes,
    )


def output_patch_targets(
    sample: PairSample, output: B23DOutput, loss: LossConfig, *, pixel_stride: int | None = None
) -> PatchTargets:
    """:func:`build_patch_targets` of the points and patches the network saw (``output``) with the loss's
    overlap radii: the one call the loss, the evaluation and the viewers share."""
    return build_patch_targets(
        sample.to(output.points.device),
        output.points,
        output.point_patches,
        output.layout,
        radius_3d=loss.overlap_radius_3d,
        radius_2d=loss.overlap_radius_2d,
        pixel_stride=output.layout.pixel_stride if pixel_stride is None else pixel_stride,
    )


def build_fine_targets(sample: PairSample, points: torch.Tensor, *, radius_3d: float = 0.0375) -> FineTargets:
    """Full-resolution ground-truth correspondences of the (N, 3) cloud-frame ``points`` (one per visible
    point, see :class:`FineTargets`)."""
    sample.require_ground_truth("build_fine_targets")
    depth = _numpy(sample.depth, np.float64)
    height, width = depth.shape
    intrinsics = _numpy(sample.intrinsics, np.float64)
    camera, uv, z = _camera_points(sample, points)
    pixel = np.floor(uv + 0.5).astype(np.int64)  # nearest pixel centre
    inside = (
        (z > 1e-6) & (pixel[:, 0] >= 0) & (pixel[:, 0] < width) & (pixel[:, 1] >= 0) & (pixel[:, 1] < height)
    )
    index = np.flatnonzero(inside)
    pixel, uv, camera = pixel[index], uv[index], camera[index]
    d = depth[pixel[:, 1], pixel[:, 0]]
    lifted = backproject(pixel.astype(np.float64), np.nan_to_num(d), intrinsics)
    keep = np.isfinite(d) & (d > 0) & (np.linalg.norm(lifted - camera, axis=1) < radius_3d)

    device = points.device
    return FineTargets(
        pixels=torch.as_tensor(pixel[keep], dtype=torch.long, device=device),
        point_indices=torch.as_tensor(index[keep], dtype=torch.long, device=device),
        pixel_points=torch.as_tensor(lifted[keep], dtype=torch.float32, device=device),
        point_points=torch.as_tensor(camera[keep], dtype=torch.float32, device=device),
        point_pixels=torch.as_tensor(uv[keep], dtype=torch.float32, device=device),
        image_width=width,
    )


def build_patch_candidates(
    sample: PairSample, points: torch.Tensor, patches: PointPatchesLike, fine: FineTargets
) -> PatchCandidates:
    """Candidates of every correspondence in ``fine``: the members of its point's patch (a point in no
    valid patch has none), with their 3D and 2D distances to the correspondence's pixel.

    Args:
        sample: the pair (intrinsics and ground-truth ``cloud_to_image``).
        points: (N, 3) cloud-frame points that ``patches`` and ``fine`` index.
        patches: the point-to-node partition of ``points``.
        fine: the pair's ground-truth correspondences (:func:`build_fine_targets`).
    """
    sample.require_ground_truth("build_patch_candidates")
    num_points = int(points.shape[0])
    point_node, _ = _point_to_node(patches, num_points)
    knn_indices = _numpy(patches.knn_indices, np.int64)
    knn_masks = _numpy(patches.knn_masks, bool) & (knn_indices < num_points)
    nodes = point_node[_numpy(fine.point_indices, np.int64)]  # (C,) -1: no patch
    candidates = knn_indices[nodes.clip(min=0)]  # (C, K)
    masks = knn_masks[nodes.clip(min=0)] & (nodes >= 0)[:, None]
    camera, uv, z = _camera_points(sample, points)
    uv = np.where((z > 1e-6)[:, None], uv, np.inf)
    safe = np.where(masks, candidates, 0)
    dist_3d = np.linalg.norm(camera[safe] - _numpy(fine.pixel_points, np.float64)[:, None], axis=-1)
    dist_2d = np.linalg.norm(uv[safe] - _numpy(fine.pixels, np.float64)[:, None], axis=-1)

    device = points.device
    return PatchCandidates(
        point_indices=torch.as_tensor(candidates, dtype=torch.long, device=device),
        masks=torch.as_tensor(masks, device=device),
        dist_3d=torch.as_tensor(dist_3d, dtype=torch.float32, device=device),
        dist_2d=torch.as_tensor(dist_2d, dtype=torch.float32, device=device),
    )


__all__ = [
    "FineTargets",
    "PatchCandidates",
    "PatchTargets",
    "PointPatchesLike",
    "build_fine_targets",
    "build_patch_candidates",
    "build_patch_targets",
]
