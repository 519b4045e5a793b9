"""Reading back what a Rerun recording logged, for the recording tests."""

from __future__ import annotations

import numpy as np


def at_stage(rows: list[dict], stage: int) -> dict:
    """The components logged at ``stage`` (partial updates merged)."""
    merged: dict = {}
    for row in rows:
        if row.get("stage") == stage:
            merged.update({k: v for k, v in row.items() if v is not None})
    return merged


def rgb(packed: list[int]) -> np.ndarray:
    """Rerun's 0xRRGGBBAA colours -> (N, 3) uint8."""
    packed = np.asarray(packed, dtype=np.uint64)
    return np.stack([(packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255], axis=1).astype(
        np.uint8
    )
