"""Stage names, defined once: the network's stages the probe hooks, and the stages the viewers show.

:data:`MODEL_STAGES` are B2-3Dnet's named submodules in the order they run (the model's own list, what a
forward hook or ``Probe(stop_after=...)`` names). :data:`VIEW_STAGES` are the eight steps the Rerun
recording's ``stage`` timeline and the app's stage slider walk through, one per index constant below.
"""

from __future__ import annotations

VIEW_STAGES = (
    "inputs",
    "backbone features",
    "variance maps",
    "score maps",
    "coarse matches",
    "fine matches",
    "RANSAC inliers",
    "pose and metrics",
)
INPUTS, FEATURES, VARIANCE, SCORES, COARSE, FINE, INLIERS, POSE = range(len(VIEW_STAGES))

# What the viewers say where a model has one variance for a whole pyramid level instead of one per patch
# (variant "released", b23d.model.released_uhmm): there is no per-patch map to draw.
PER_LEVEL_VARIANCE = "one variance per level (released code)"

# The short names under the app's stage slider.
VIEW_MARKS = ("in", "feat", "var", "score", "coarse", "fine", "inl", "pose")

# What the app says beside the slider about each stage.
VIEW_TEXT = (
    "The picture on the ground-truth frustum (green) and the fragment.",
    "Fine backbone features as colours: one PCA of image and point features together.",
    "Per-patch variance at the chosen scale over the picture, with the patch grid; points take the "
    "variance of the image patch their node is best matched to.",
    "Each finest patch's best final similarity over the picture; points: their node's best similarity.",
    "Coarse patch matches: boxes on the picture, lines from the patch to the node; green = overlapping "
    "under the ground truth, red = not.",
    "Fine pixel-point matches; green = within 5 cm under the ground truth (IR inliers).",
    "RANSAC inliers among the fine matches.",
    "The estimated camera (magenta) beside the ground truth (green); metrics in the Metrics tab.",
)


def __getattr__(name: str):
    # MODEL_STAGES is the model's own list; read lazily, so that the app imports this module (and prints
    # its URL) without importing torch.
    if name == "MODEL_STAGES":
        from b23d.model.b23dnet import STAGE_MODULES

        return STAGE_MODULES
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "COARSE",
    "FEATURES",
    "FINE",
    "INLIERS",
    "INPUTS",
    "MODEL_STAGES",  # noqa: F822 - provided by __getattr__
    "PER_LEVEL_VARIANCE",
    "POSE",
    "SCORES",
    "VARIANCE",
    "VIEW_MARKS",
    "VIEW_STAGES",
    "VIEW_TEXT",
]
