"""Shared fixtures: a tiny generated-and-prepared dataset, built once per test session.

``tiny_prepared`` is a 7-Scenes-layout prepared root (metadata/, data/) from two generated scenes at
160x120, noise-free depth: enough pairs for the train, val and test splits, in a few seconds.
``tiny_model_overrides`` shrink ``synth-small`` so a training step takes well under a second here.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest


def pytest_configure(config) -> None:
    # The tests run tiny models, for which torch's inter-op threads cost more than they give (and on a
    # busy 2-core machine, busy-waiting threads make a step several times slower).
    if "OMP_NUM_THREADS" not in os.environ:
        import torch

        torch.set_num_threads(1)


TINY_MODEL_OVERRIDES = {
    "image_size": (120, 160),
    "uhmm__patch_size": 10,  # patch grids 12x16, 6x8, 3x4 on a 120x160 image
    "point_backbone__max_points": 3000,
    # pixel radii scaled with the image (the reference's 8 / 12 px are for 640x480)
    "loss__overlap_radius_2d": 4.0,
    "loss__fine_positive_radius_2d": 4.0,
    "loss__fine_negative_radius_2d": 6.0,
    "pose__reprojection_error": 4.0,
}


@pytest.fixture(scope="session")
def tiny_raw(tmp_path_factory) -> Path:
    from b23d.data.synth import SynthConfig, generate

    raw = tmp_path_factory.mktemp("tiny_raw")
    generate(
        SynthConfig(
            layout="7scenes",
            out=raw,
            scenes=2,
            frames=50,
            seed=3,
            width=160,
            height=120,
            depth_noise="none",
            progress=False,
        )
    )
    generate(
        SynthConfig(
            layout="7scenes",
            out=raw,
            scenes=1,
            frames=50,
            seed=4,
            width=160,
            height=120,
            depth_noise="none",
            role="val",
            scene_prefix="val",
            progress=False,
        )
    )
    return raw


@pytest.fixture(scope="session")
def tiny_prepared(tiny_raw, tmp_path_factory) -> Path:
    from b23d.data.prepare import PrepareConfig, prepare_dataset

    out = tmp_path_factory.mktemp("tiny_prepared")
    prepare_dataset(PrepareConfig(dataset="7scenes", raw=tiny_raw, out=out, progress=False))
    return out


@pytest.fixture(scope="session")
def tiny_model_overrides() -> dict:
    return dict(TINY_MODEL_OVERRIDES)
