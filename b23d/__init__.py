"""B2-3Dnet: image-to-point-cloud registration (AAAI 2025), faithful to the paper, CPU or GPU."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:
    from b23d.model.b23dnet import B23DNet


def build_model(preset: str = "synth-small", ablation: str = "full", **overrides: Any) -> B23DNet:
    """Build B2-3Dnet for a named preset and ablation (see :mod:`b23d.config`)."""
    from b23d.model.b23dnet import build_model as _build

    return _build(preset, ablation=ablation, **overrides)


__all__ = ["build_model", "__version__"]
