"""Colours shared by the Rerun recorder and the viser app, so that both tell the same story."""

from __future__ import annotations

import numpy as np

CORRECT = np.array([40, 200, 90], dtype=np.uint8)  # a ground-truth-correct match
WRONG = np.array([235, 50, 50], dtype=np.uint8)  # a wrong one
IMAGE = np.array([255, 150, 30], dtype=np.uint8)  # image features (modality plots)
POINT = np.array([40, 120, 255], dtype=np.uint8)  # point features
NEUTRAL = np.array([150, 150, 150], dtype=np.uint8)  # points without a value to show
GT_CAMERA = np.array([40, 200, 90], dtype=np.uint8)
EST_CAMERA = np.array([255, 0, 200], dtype=np.uint8)

# Figure 1a's uncertainty scale: green (low variance) -> yellow -> red (high).
_RAMP_STOPS = np.array([0.0, 0.5, 1.0])
_RAMP_COLORS = np.array([[30, 190, 60], [250, 220, 30], [220, 30, 30]], dtype=np.float64)
# Match scores without ground truth: deep blue (low) -> magenta -> yellow (high), far from the
# green / red of correctness so that the two can never be read for each other.
_SCORE_COLORS = np.array([[40, 30, 160], [210, 60, 150], [250, 230, 40]], dtype=np.float64)


def correctness_colors(correct: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: :data:`CORRECT` where ``correct`` (N,) is true, :data:`WRONG` elsewhere."""
    return np.where(np.asarray(correct, dtype=bool)[:, None], CORRECT, WRONG).astype(np.uint8)


def normalize(values: np.ndarray, low: float | None = None, high: float | None = None) -> np.ndarray:
    """``values`` mapped linearly to [0, 1] (clipped) from [low, high], default their min and max.

    A constant input (high == low) maps to 0, the "certain" end of the scale.
    """
    values = np.asarray(values, dtype=np.float64)
    finite = values[np.isfinite(values)]
    low = (float(finite.min()) if finite.size else 0.0) if low is None else low
    high = (float(finite.max()) if finite.size else 1.0) if high is None else high
    if not high > low:
        return np.zeros_like(values)
    return np.clip((values - low) / (high - low), 0.0, 1.0)


def uncertainty_colors(t: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 green -> yellow -> red for ``t`` in [0, 1] (NaN -> :data:`NEUTRAL`)."""
    t = np.asarray(t, dtype=np.float64)
    channels = [np.interp(np.nan_to_num(t), _RAMP_STOPS, _RAMP_COLORS[:, c]) for c in range(3)]
    colors = np.rint(np.stack(channels, axis=-1)).astype(np.uint8)
    colors[np.isnan(t)] = NEUTRAL
    return colors


def score_colors(t: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 blue -> magenta -> yellow for match scores ``t`` in [0, 1] (:func:`normalize` them);
    what matches are coloured by when there is no ground truth to call them correct or wrong."""
    t = np.clip(np.nan_to_num(np.asarray(t, dtype=np.float64)), 0.0, 1.0)
    channels = [np.interp(t, _RAMP_STOPS, _SCORE_COLORS[:, c]) for c in range(3)]
    return np.rint(np.stack(channels, axis=-1)).astype(np.uint8)


def similarity_colors(t: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 dark blue -> white for ``t`` in [0, 1]: high similarity is bright."""
    t = np.clip(np.nan_to_num(np.asarray(t, dtype=np.float64)), 0.0, 1.0)[..., None]
    low, high = np.array([20.0, 30.0, 90.0]), np.array([255.0, 255.0, 255.0])
    return np.rint(low + t * (high - low)).astype(np.uint8)


__all__ = [
    "CORRECT",
    "EST_CAMERA",
    "GT_CAMERA",
    "IMAGE",
    "NEUTRAL",
    "POINT",
    "WRONG",
    "correctness_colors",
    "normalize",
    "score_colors",
    "uncertainty_colors",
    "similarity_colors",
]
