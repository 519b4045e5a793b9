"""Procedural indoor RGB-D scenes written in the real 7-Scenes / RGB-D Scenes V2 raw layouts (``b23d synth``).

Rooms with textured walls, furniture and posters are ray cast on the CPU along smooth handheld
trajectories, with Kinect-like depth noise; see :class:`SynthConfig` and :func:`generate`.
"""

from __future__ import annotations

from b23d.data.synth.config import CameraIntrinsics, SceneSummary, SynthConfig, SynthSummary
from b23d.data.synth.generate import generate, rebuild_scene, scene_seed

__all__ = [
    "CameraIntrinsics",
    "SceneSummary",
    "SynthConfig",
    "SynthSummary",
    "generate",
    "rebuild_scene",
    "scene_seed",
]
