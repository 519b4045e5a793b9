"""Data: raw readers, ``b23d prepare``, the prepared-pair dataset and the typed sample.

``PairDataset``, ``PairSample`` and ``collate_single`` are imported on first use, so importing a
light submodule (``b23d.data.synth``, ``b23d.data.safe_pickle``) does not pull in torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from b23d.data.dataset import PairDataset
    from b23d.data.manifest import MetadataError
    from b23d.data.sample import PairSample, collate_single

_LAZY = {
    "MetadataError": "b23d.data.manifest",
    "PairDataset": "b23d.data.dataset",
    "PairSample": "b23d.data.sample",
    "collate_single": "b23d.data.sample",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'b23d.data' has no attribute {name!r}")


__all__ = ["MetadataError", "PairDataset", "PairSample", "collate_single"]
