"""One view's choices and the logic that needs no browser: clicks to patches, a patch's matches.

Frames: the 3D scene is the fragment's (cloud) frame, which is a camera frame (x right, y down,
z forward); cameras sit at the inverse of their cloud -> camera transforms. A click on the image plane
or a frustum arrives as a world-space ray; :func:`ray_to_pixel` intersects it with the camera's image
plane and projects with the pinhole (:mod:`b23d.geometry`: integer pixel coordinates are centres).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from b23d.geometry import apply_transform, project

if TYPE_CHECKING:
    from viz.trace.trace import Trace

# How the fragment's points are coloured.
COLOR_BY_STAGE = "by stage"
COLOR_BY_HEIGHT = "height"
COLOR_BY_SCORE = "point-patch score"
COLOR_BY_UNCERTAINTY = "matched patch's uncertainty"
COLOR_MODES = (COLOR_BY_STAGE, COLOR_BY_HEIGHT, COLOR_BY_SCORE, COLOR_BY_UNCERTAINTY)

SIDE_BY_SIDE = "side by side"
TOGGLE = "toggle (same camera)"
COMPARE_LAYOUTS = (SIDE_BY_SIDE, TOGGLE)

BEST_NODES = 5  # point patches highlighted for a clicked image patch


@dataclass
class ViewState:
    """What one browser tab has chosen. Indices refer to the pair list and the checkpoint list."""

    pair: int = 0
    checkpoint: int = 0
    compare: int | None = None  # the second checkpoint, None: no comparison
    compare_layout: str = SIDE_BY_SIDE
    show_second: bool = False  # in the toggle layout: which of the two is shown
    stage: int = 0
    color_mode: str = COLOR_BY_STAGE
    scale: int = 0  # patch scale of the variance overlay and of clicks
    selected_token: int | None = None  # the clicked image patch (layout token index)

    @property
    def slots(self) -> tuple[int, ...]:
        """The checkpoints on screen: (checkpoint,) or (checkpoint, compare)."""
        return (self.checkpoint,) if self.compare is None else (self.checkpoint, self.compare)


def ray_to_pixel(
    origin: np.ndarray,
    direction: np.ndarray,
    cloud_to_camera: np.ndarray,
    intrinsics: np.ndarray,
    plane_distance: float,
) -> np.ndarray | None:
    """(2,) pixel where a cloud-frame ray meets the camera's image plane ``z = plane_distance``.

    ``origin`` and ``direction`` are (3,) in the cloud frame. None when the ray runs parallel to the
    plane or meets it behind its origin.
    """
    rotation = np.asarray(cloud_to_camera, dtype=np.float64)[:3, :3]
    o = apply_transform(np.asarray(cloud_to_camera, dtype=np.float64), np.asarray(origin, np.float64)[None])
    d = rotation @ np.asarray(direction, dtype=np.float64)
    if abs(d[2]) < 1e-12:
        return None
    s = (plane_distance - o[0, 2]) / d[2]
    if s < 0:
        return None
    uv, _ = project(o + s * d[None], np.asarray(intrinsics, dtype=np.float64))
    return uv[0]


def token_at(trace: Trace, uv: np.ndarray, scale: int) -> int | None:
    """The image token (layout index) at ``scale`` under pixel ``uv``; None outside the image."""
    token = int(trace.layout.pixel_to_token(np.asarray(uv, dtype=np.float64).reshape(1, 2), scale)[0])
    return None if token < 0 else token


@dataclass(frozen=True)
class PatchMatches:
    """What one image patch matches: its best point patches and its fine matches."""

    token: int
    scale: int
    nodes: np.ndarray  # (k,) int64 best valid point nodes, best first
    scores: np.ndarray  # (k,) float32 their final-score-map similarity
    coarse: np.ndarray  # (c,) int64 the token's coarse matches (indices into trace.output.coarse)
    fine: np.ndarray  # (f,) int64 fine matches found inside them (indices into trace.output.fine)


def patch_matches(trace: Trace, token: int, k: int = BEST_NODES) -> PatchMatches:
    """The ``k`` point nodes the final score map ranks highest for image ``token``, and its matches."""
    output = trace.output
    scores = output.uhmm.scores[token]  # (M,)
    valid = np.flatnonzero(trace.node_masks)
    order = valid[np.argsort(-scores[valid], kind="stable")][:k]
    coarse = np.flatnonzero(output.coarse.image_indices == token)
    fine = np.flatnonzero(np.isin(output.fine.coarse_indices, coarse))
    return PatchMatches(
        token=int(token),
        scale=int(trace.layout.token_scales[token]),
        nodes=order.astype(np.int64),
        scores=scores[order].astype(np.float32),
        coarse=coarse.astype(np.int64),
        fine=fine.astype(np.int64),
    )


def demo_summary(per_pair: Iterable[tuple[str, dict]]):
    """:func:`b23d.metrics.aggregate` of (scene name, ``trace.metrics``) pairs: per scene, then averaged."""
    from b23d.metrics import PairMetrics, aggregate

    return aggregate((scene, PairMetrics(**metrics)) for scene, metrics in per_pair)


__all__ = [
    "BEST_NODES",
    "COLOR_BY_HEIGHT",
    "COLOR_BY_SCORE",
    "COLOR_BY_STAGE",
    "COLOR_BY_UNCERTAINTY",
    "COLOR_MODES",
    "COMPARE_LAYOUTS",
    "SIDE_BY_SIDE",
    "TOGGLE",
    "ViewState",
    "PatchMatches",
    "demo_summary",
    "patch_matches",
    "ray_to_pixel",
    "token_at",
]
