"""The clicked image patch of one view, and what it matches in each checkpoint on screen."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from viz.app.state import PatchMatches, patch_matches, token_at

if TYPE_CHECKING:
    from viz.app.scene import TraceGeometry


class Selection:
    """A clicked spot kept as a fraction of the image, so that a compared checkpoint with another image
    size picks the same place; None when nothing is selected."""

    def __init__(self) -> None:
        self.fraction: np.ndarray | None = None  # (2,) in [0, 1): (u + 0.5) / W, (v + 0.5) / H

    def select(self, uv: np.ndarray | None, geometry: TraceGeometry | None) -> None:
        """Select pixel ``uv`` of ``geometry``'s image (None clears)."""
        if uv is None or geometry is None:
            self.fraction = None
            return
        layout = geometry.trace.layout
        self.fraction = (np.asarray(uv, dtype=np.float64) + 0.5) / (layout.width, layout.height)

    def matches(self, geometry: TraceGeometry, scale: int) -> PatchMatches | None:
        """The selected patch at ``scale`` in ``geometry``'s trace and its matches; None: no selection."""
        if self.fraction is None:
            return None
        layout = geometry.trace.layout
        uv = self.fraction * (layout.width, layout.height) - 0.5
        token = token_at(geometry.trace, uv, min(scale, layout.num_scales - 1))
        return None if token is None else patch_matches(geometry.trace, token)


__all__ = ["Selection"]
