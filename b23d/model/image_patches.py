"""The three-scale image patch layout shared by the model, the targets, the matcher and the viewers.

Scale ``s`` (0, 1, 2) tiles the image with square patches of ``patch_size * 2**s`` pixels: for a 480x640
image and 20 px patches that is 24x32, 12x16 and 6x8 patches (1008 tokens), as in 2D3D-MATR. Tokens are
numbered scale by scale, row-major inside a scale; this order is the column order of every score map.
Patch ``(r, c)`` of scale ``s`` covers pixel centres ``[c * P, (c + 1) * P) x [r * P, (r + 1) * P)`` with
``P = patch_size * 2**s`` (see :mod:`b23d.geometry` for the pixel convention).

As in 2D3D-MATR, a patch is represented by every ``pixel_stride``-th row and column of its pixels,
starting at its top-left pixel: (P / 2)^2 pixels at stride 2, i.e. 100 / 400 / 1600 per patch at
480x640, 25 / 100 / 400 at 240x320 (:meth:`ImagePatchLayout.token_pixels`). Fine matching, the patch
ground truth and the depth masks all use these pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch


@dataclass(frozen=True)
class ImagePatchLayout:
    height: int
    width: int
    patch_size: int = 20
    num_scales: int = 3
    pixel_stride: int = 2  # a patch's pixels: every pixel_stride-th row and column

    def __post_init__(self) -> None:
        if self.pixel_stride < 1 or self.patch_size % self.pixel_stride:
            raise ValueError(
                f"pixel_stride {self.pixel_stride} must be >= 1 and divide the patch size {self.patch_size}"
            )
        coarsest = self.patch_size * 2 ** (self.num_scales - 1)
        if self.height % coarsest or self.width % coarsest:
            raise ValueError(
                f"image size {self.height}x{self.width} must be a multiple of the coarsest patch "
                f"({coarsest} px = patch_size {self.patch_size} * 2^{self.num_scales - 1})"
            )

    def patch_pixels(self, scale: int) -> int:
        """Side length in pixels of a patch at ``scale``."""
        return self.patch_size * 2**scale

    @cached_property
    def grid_shapes(self) -> tuple[tuple[int, int], ...]:
        """(rows, cols) of the patch grid at each scale."""
        return tuple(
            (self.height // self.patch_pixels(s), self.width // self.patch_pixels(s))
            for s in range(self.num_scales)
        )

    @cached_property
    def offsets(self) -> tuple[int, ...]:
        """Index of each scale's first token; the last entry is the total token count."""
        counts = [rows * cols for rows, cols in self.grid_shapes]
        return tuple(int(x) for x in np.concatenate([[0], np.cumsum(counts)]))

    @property
    def num_tokens(self) -> int:
        return self.offsets[-1]

    @cached_property
    def token_scales(self) -> np.ndarray:
        """(T,) int64 scale of each token."""
        return np.concatenate(
            [np.full(self.offsets[s + 1] - self.offsets[s], s) for s in range(self.num_scales)]
        ).astype(np.int64)

    @cached_property
    def token_boxes(self) -> np.ndarray:
        """(T, 4) int64 ``[u0, v0, u1, v1)``: the pixel-centre range each token covers."""
        boxes = []
        for s, (rows, cols) in enumerate(self.grid_shapes):
            size = self.patch_pixels(s)
            r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
            u0, v0 = c.ravel() * size, r.ravel() * size
            boxes.append(np.stack([u0, v0, u0 + size, v0 + size], axis=-1))
        return np.concatenate(boxes).astype(np.int64)

    @cached_property
    def token_centers(self) -> np.ndarray:
        """(T, 2) float64 pixel coordinates of each token's centre."""
        boxes = self.token_boxes.astype(np.float64)
        return (boxes[:, :2] + boxes[:, 2:] - 1.0) / 2.0

    def pixel_to_token(self, uv: np.ndarray, scale: int) -> np.ndarray:
        """(N,) token index at ``scale`` for (N, 2) pixel coordinates; -1 outside the image."""
        size = self.patch_pixels(scale)
        rows, cols = self.grid_shapes[scale]
        pixel = np.floor(np.asarray(uv, dtype=np.float64) + 0.5).astype(np.int64)  # nearest pixel centre
        c, r = pixel[:, 0] // size, pixel[:, 1] // size
        inside = (pixel[:, 0] >= 0) & (pixel[:, 1] >= 0) & (c < cols) & (r < rows)
        return np.where(inside, self.offsets[scale] + r * cols + c, -1)

    def token_pixels(self, scale: int) -> np.ndarray:
        """(T_s, n_s) int64 flat pixel indices (``v * width + u``) representing each token of ``scale``:
        the stride grid from the patch's top-left pixel, row-major inside the patch."""
        return self._token_pixels[scale]

    @cached_property
    def _token_pixels(self) -> tuple[np.ndarray, ...]:
        tables = []
        for s in range(self.num_scales):
            offsets = np.arange(0, self.patch_pixels(s), self.pixel_stride)
            dv, du = np.meshgrid(offsets, offsets, indexing="ij")
            boxes = self.token_boxes[self.offsets[s] : self.offsets[s + 1]]
            u = boxes[:, 0, None] + du.reshape(1, -1)  # (T_s, n_s)
            v = boxes[:, 1, None] + dv.reshape(1, -1)
            tables.append((v * self.width + u).astype(np.int64))
        return tuple(tables)

    def token_pixel_indices(self, token: int) -> np.ndarray:
        """Flat (row-major, ``v * width + u``) indices of the pixels a token covers."""
        u0, v0, u1, v1 = self.token_boxes[token]
        v, u = np.mgrid[v0:v1, u0:u1]
        return (v * self.width + u).ravel()


def token_depth_masks(layout: ImagePatchLayout, depth: torch.Tensor | None) -> torch.Tensor:
    """(T,) bool: tokens with at least one depth-valid pixel among their stride pixels.

    2D3D-MATR leaves the other tokens out of coarse matching. A depth map with no valid pixel at all (or
    None) means the depth is unknown, e.g. a user's photo: then every token is usable.
    """
    device = depth.device if depth is not None else torch.device("cpu")
    if depth is None or not bool((depth > 0).any()):
        return torch.ones(layout.num_tokens, dtype=torch.bool, device=device)
    valid = (depth > 0).flatten()  # (H * W,)
    masks = [
        valid[torch.from_numpy(layout.token_pixels(s)).to(device)].any(dim=1)
        for s in range(layout.num_scales)
    ]
    return torch.cat(masks)
