"""The trace: everything one probed run of B2-3Dnet shows, as NumPy arrays that replay without the model.

A :class:`Trace` is what :class:`viz.probe.Probe` turns a forward pass into and what the Rerun recorder
and the viser app draw. It saves to one ``.npz`` file (arrays only, read back with
``allow_pickle=False``, so loading a trace from someone else runs no code) plus a JSON header for the
scalars. Shapes: ``H, W`` image; ``h_s, w_s`` patch grid of scale ``s``; ``T`` image tokens of all
scales in :class:`b23d.model.image_patches.ImagePatchLayout` order; ``N0`` points the network saw;
``M`` point nodes; ``D`` feature width; ``K`` coarse and ``F`` fine matches.
"""

from __future__ import annotations

import dataclasses
import json
import typing
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from b23d.fileio import atomic_write
from b23d.model.image_patches import ImagePatchLayout

FORMAT = "b23d-trace"
FORMAT_VERSION = 1
_HEADER = "__header__"


@dataclass
class TraceInfo:
    """Which pair and which weights the trace shows."""

    name: str  # "pair 003 (synth-00 seq-02/color_001)"
    scene_name: str
    image_file: str
    cloud_file: str
    pair_index: int  # position in the split's metadata, -1 unknown
    checkpoint: str  # label of the weights ("full step 4000", "untrained")
    step: int  # training step of the weights, -1 unknown
    patch_size: int  # of the finest image patches (the layout's)
    num_scales: int
    training: bool = False  # the model ran in training mode (AMAM on, patch features sampled)


@dataclass
class PairInputs:
    image: np.ndarray  # (H, W) float32 mean-subtracted grayscale, as the network saw it
    depth: np.ndarray  # (H, W) float32 metres, 0 = invalid
    points: np.ndarray  # (N0, 3) float32 fragment points the network saw, cloud frame
    intrinsics: np.ndarray  # (3, 3) float64
    gt_pose: np.ndarray  # (4, 4) float64 ground-truth cloud -> camera
    rgb: np.ndarray | None = None  # (H, W, 3) uint8 colour picture, for display


@dataclass
class PointPatchesTrace:
    nodes: np.ndarray  # (M, 3) float32 coarse nodes (last pyramid level), cloud frame
    node_masks: np.ndarray  # (M,) bool nodes with enough points to be matched
    point_to_node: np.ndarray  # (N0,) int64 node of each point's patch, -1 in no patch


@dataclass
class BackboneTrace:
    """Fine backbone features as colours: one PCA fitted on both modalities, so that matching features
    get similar colours and a modality gap shows as a colour shift."""

    image_colors: np.ndarray  # (H, W, 3) uint8
    point_colors: np.ndarray  # (N0, 3) uint8


@dataclass
class UHMMTrace:
    means: list[np.ndarray | None]  # S x (D, h_s, w_s) float32 patch Gaussian means; None: no uncertainty
    variances: list[np.ndarray | None]  # S x (D, h_s, w_s) float32 diagonal variances
    variance_maps: list[np.ndarray | None]  # S x (h_s, w_s) float32 channel-mean variance per patch
    entropies: np.ndarray  # (S,) float32 per-scale entropy q^(x)
    initial_scores: np.ndarray  # (K, T, M) float32 initial score maps (f_p1, f_p2, f_p3)
    scores: np.ndarray  # (T, M) float32 final score map


@dataclass
class FeaturesTrace:
    """The transformer outputs f_i', f_p': what AMAM sees and what the modality gap is measured on."""

    image: np.ndarray  # (h_0 * w_0, D) float32 finest-grid image tokens, row-major
    points: np.ndarray  # (M, D) float32 node features
    domain_logits: np.ndarray | None = None  # (h_0 w_0 + M, 2) AMAM logits, training mode only


@dataclass
class CoarseTrace:
    image_indices: np.ndarray  # (K,) int64 image token (all scales, layout order)
    node_indices: np.ndarray  # (K,) int64 point node
    scores: np.ndarray  # (K,) float32 final-score-map similarity
    scales: np.ndarray  # (K,) int64 scale of the image token
    correct: np.ndarray  # (K,) bool ground truth: the pair overlaps (viz.correctness)
    overlaps: np.ndarray  # (K,) float32 ground-truth overlap of the pair


@dataclass
class FineTrace:
    pixels: np.ndarray  # (F, 2) float32 (u, v), integer = pixel centre
    points: np.ndarray  # (F, 3) float32 cloud frame
    point_indices: np.ndarray  # (F,) int64 into PairInputs.points
    scores: np.ndarray  # (F,) float32 fine-feature cosine similarity
    coarse_indices: np.ndarray  # (F,) int64 the coarse match each came from
    scales: np.ndarray  # (F,) int64
    correct: np.ndarray  # (F,) bool ground truth: an IR inlier (viz.correctness)


@dataclass
class PoseTrace:
    inliers: np.ndarray  # (F,) bool RANSAC inliers among the fine matches
    success: bool
    transform: np.ndarray | None = None  # (4, 4) float64 estimated cloud -> camera; None: failed / not run


@dataclass
class Trace:
    info: TraceInfo
    inputs: PairInputs
    patches: PointPatchesTrace
    backbone: BackboneTrace
    uhmm: UHMMTrace
    features: FeaturesTrace
    coarse: CoarseTrace
    fine: FineTrace
    pose: PoseTrace
    # b23d.metrics.PairMetrics as a dict: inlier_ratio, rmse, registered, rre, rte, patch_inlier_ratio, ...
    metrics: dict[str, Any] = field(default_factory=dict)

    @property
    def layout(self) -> ImagePatchLayout:
        height, width = self.inputs.image.shape
        return ImagePatchLayout(height, width, self.info.patch_size, self.info.num_scales)

    def save(self, path: str | Path) -> Path:
        """Write the trace to ``path`` (``.npz``) atomically."""
        arrays: dict[str, np.ndarray] = {}
        header: dict[str, Any] = {"format": FORMAT, "version": FORMAT_VERSION}
        _flatten(self, "", arrays, header)
        arrays[_HEADER] = np.array(json.dumps(header))

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as handle:
                np.savez_compressed(handle, **arrays)

        atomic_write(Path(path), write)
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> Trace:
        """Read a trace written by :meth:`save`; ValueError naming the file when it is not one."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: trace not found")
        try:
            with np.load(path, allow_pickle=False) as archive:
                arrays = {name: archive[name] for name in archive.files}
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as error:
            raise ValueError(f"{path}: not a readable trace ({error})") from None
        try:
            header = json.loads(str(arrays.pop(_HEADER)))
        except (KeyError, json.JSONDecodeError):
            raise ValueError(f"{path}: not a b23d trace (no header)") from None
        if header.get("format") != FORMAT or header.get("version") != FORMAT_VERSION:
            raise ValueError(
                f"{path}: trace format {header.get('format')!r} v{header.get('version')}, "
                f"expected {FORMAT!r} v{FORMAT_VERSION}"
            )
        try:
            return _unflatten(cls, "", arrays, header)
        except KeyError as error:
            raise ValueError(f"{path}: trace is missing {error.args[0]!r}") from None


# ----------------------------------------------------------------------------- (de)serialisation
# Arrays go into the archive under dotted field paths ("coarse.scores", "uhmm.means.0"); everything else
# (strings, numbers, dicts) into the JSON header. A None array is simply absent.


def _flatten(obj: Any, prefix: str, arrays: dict[str, np.ndarray], header: dict[str, Any]) -> None:
    for f in dataclasses.fields(obj):
        key, value = prefix + f.name, getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            _flatten(value, key + ".", arrays, header)
        elif isinstance(value, np.ndarray):
            arrays[key] = value
        elif isinstance(value, list):
            header[key] = len(value)
            for i, item in enumerate(value):
                if item is not None:
                    arrays[f"{key}.{i}"] = np.asarray(item)
        elif value is not None:
            header[key] = value


def _unflatten(cls: type, prefix: str, arrays: dict[str, np.ndarray], header: dict[str, Any]) -> Any:
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        key, hint = prefix + f.name, hints[f.name]
        if dataclasses.is_dataclass(hint):
            kwargs[f.name] = _unflatten(hint, key + ".", arrays, header)
        elif typing.get_origin(hint) is list:
            kwargs[f.name] = [arrays.get(f"{key}.{i}") for i in range(header[key])]
        elif _is_array(hint):
            if key in arrays:
                kwargs[f.name] = arrays[key]
            elif type(None) in typing.get_args(hint):
                kwargs[f.name] = None
            else:
                raise KeyError(key)
        elif key in header:
            kwargs[f.name] = header[key]
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise KeyError(key)
    return cls(**kwargs)


def _is_array(hint: Any) -> bool:
    return hint is np.ndarray or np.ndarray in typing.get_args(hint)


__all__ = [
    "BackboneTrace",
    "CoarseTrace",
    "FeaturesTrace",
    "FineTrace",
    "PairInputs",
    "PointPatchesTrace",
    "PoseTrace",
    "Trace",
    "TraceInfo",
    "UHMMTrace",
]
