"""The 2D3D-MATR golden fixture in tests/data/reference_2d3dmatr/ (see its FIXTURE.md and PROVENANCE.md).

Plain loaders: dicts of numpy arrays / tensors, nothing of ours is built here. ``compare`` states the
fixture's tolerances once: float32 keys within ``1e-4 * max|golden|``, float16-stored keys within that
plus the storage rounding ``2^-11 * |golden|``.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1] / "data" / "reference_2d3dmatr"
RELATIVE_TOLERANCE = 1e-4  # of max|golden|, for float32 keys
FLOAT16_STORAGE = 2.0**-11  # relative rounding of keys stored as float16


@cache
def reference_config() -> dict:
    """config.json: the reduced config, the values fixed in the reference code, derived values."""
    return json.loads((ROOT / "config.json").read_text())


@cache
def _weights() -> dict:
    return torch.load(ROOT / "weights.pth", map_location="cpu", weights_only=True)


def load_reference_weights(prefix: str = "") -> dict[str, torch.Tensor]:
    """The reference state dict (389 tensors, reference names); with ``prefix`` only those keys, stripped."""
    state = _weights()["model"]
    return {k[len(prefix) :]: v.clone() for k, v in state.items() if k.startswith(prefix)}


@cache
def _npz(name: str) -> dict[str, np.ndarray]:
    with np.load(ROOT / name, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def load_pair() -> dict[str, np.ndarray]:
    """pair.npz: the preprocessed inputs and the reference point pyramid."""
    return dict(_npz("pair.npz"))


def load_outputs() -> dict[str, np.ndarray]:
    """outputs.npz: the reference forward pass, stage by stage."""
    return dict(_npz("outputs.npz"))


def float16_keys() -> frozenset[str]:
    return frozenset(reference_config()["golden_run"]["float16_keys"])


def compare(key: str, ours: torch.Tensor | np.ndarray, golden: np.ndarray) -> tuple[float, float]:
    """Assert ``ours`` matches the golden array ``key`` within the fixture's tolerance.

    Returns (max abs error, max abs error / max|golden|) for reporting.
    """
    ours = ours.detach().cpu().numpy() if isinstance(ours, torch.Tensor) else np.asarray(ours)
    golden32 = golden.astype(np.float32)
    assert ours.shape == golden32.shape, f"{key}: shape {ours.shape} != golden {golden32.shape}"
    error = np.abs(ours.astype(np.float32) - golden32)
    scale = float(np.abs(golden32).max()) or 1.0
    bound = RELATIVE_TOLERANCE * scale
    if key in float16_keys() or golden.dtype == np.float16:
        bound = bound + FLOAT16_STORAGE * np.abs(golden32)
    worst = float(error.max()) if error.size else 0.0
    assert np.all(error <= bound), f"{key}: max abs error {worst:.3g} (relative {worst / scale:.3g})"
    return worst, worst / scale


def golden_config(preset: str = "paper-rgbdv2", ablation: str = "BL", **overrides):
    """Our config of the fixture's reduced reference model: the paper preset whose matching settings the
    fixture's experiment folder uses (RGB-D V2: the reference's folder names are swapped), at the
    fixture's widths, image size and point count."""
    from b23d.config import get_config

    derived = reference_config()["derived"]
    fields = {
        "image_size": (240, 320),
        "uhmm__patch_size": 10,  # the fixed 24x32 coarse grid at 240x320
        "image_backbone__base_channels": 16,
        "image_backbone__output_channels": 16,
        "point_backbone__init_channels": 32,
        "point_backbone__widths": (64, 128, 256, 512),
        "point_backbone__output_channels": 16,
        "point_backbone__max_points": 8000,
        "point_backbone__neighbor_limits": tuple(derived["neighbor_limits_used"]),
        "transformer__hidden": 64,
    }
    return get_config(preset, ablation, **(fields | overrides))


def reference_pyramid():
    """The fixture's point pyramid (the reference's level order) as our :class:`PointPyramid`."""
    from b23d.model.point_pyramid import PointPyramid

    pair = load_pair()

    def levels(name: str, count: int) -> list[torch.Tensor]:
        return [torch.from_numpy(pair[f"pyramid.{name}.{i}"]) for i in range(count)]

    return PointPyramid(
        points=levels("points", 4),
        neighbors=levels("neighbors", 4),
        subsampling=levels("subsampling", 3),
        upsampling=levels("upsampling", 3),
        voxel_size=0.05,
        search_radius=0.0625,
    )


def reference_sample():
    """The fixture's pair as our :class:`PairSample` (inputs exactly as the reference fed them)."""
    from b23d.data.sample import PairSample

    pair = load_pair()
    return PairSample(
        image=torch.from_numpy(pair["image"][0]),
        depth=torch.from_numpy(pair["depth_m"][0]),
        points=torch.from_numpy(pair["points"]),
        intrinsics=torch.from_numpy(pair["intrinsics"]),
        cloud_to_image=torch.from_numpy(pair["transform"]),
        scene_name=str(pair["scene_name"]),
        image_file=str(pair["image_file"]),
        depth_file=str(pair["depth_file"]),
        cloud_file=str(pair["cloud_file"]),
        overlap=float(pair["overlap"]),
        index=int(pair["index"]),
    )
