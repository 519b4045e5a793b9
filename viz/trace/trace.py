"""The trace: one probed run of B2-3Dnet as NumPy arrays, replayable without the model.

A :class:`Trace` holds the model's own input and output dataclasses (:class:`b23d.data.sample.PairSample`,
:class:`b23d.model.outputs.B23DOutput` with every part, :class:`b23d.model.uhmm.UHMMOutput` included)
with each tensor turned into a NumPy array by :func:`to_numpy`, so a viewer reads ``trace.output.coarse.
scores`` exactly as the losses read ``output.coarse.scores``. Next to them sits only what the viewers add:
ground-truth correctness of the matches (:class:`GroundTruth`), the feature PCA colours
(:class:`FeatureColors`) and the pair's metrics.

A user's own pair may lack ground truth (:func:`b23d.data.user_pair.read_user_pair`): without the depth
and the ground-truth pose ``truth`` is None and the viewers colour matches by their score
(:meth:`Trace.match_colors`); with the pose alone the pose errors are known but correctness is not.
``metrics`` then holds only what can be computed (no value is made up for the rest).

On disk a trace is one ``.npz`` (arrays only, read back with ``allow_pickle=False``, so loading someone
else's trace runs no code). The conversion and the file walk the dataclass fields recursively: a field
the model gains is carried without a change here. Each node's kind and, for dataclasses, its class and
field names go into a JSON header; loading rebuilds only dataclasses of the ``b23d`` modules and of this
one, and refuses, in one line, a file of another format version or whose classes no longer match. The
header names this module's classes ``viz.trace:<Class>`` (:data:`FORMAT_MODULE`, where the module stood
when the format was made), so files are the same bytes whichever package holds it.

Imports :mod:`b23d` and :mod:`viz.trace.colors` only.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import sys
import zipfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch

from b23d.data.sample import PairSample
from b23d.fileio import atomic_write
from b23d.model.container import map_tensors
from b23d.model.image_patches import ImagePatchLayout
from b23d.model.outputs import B23DOutput
from viz.trace import colors
from viz.trace.stages import PER_LEVEL_VARIANCE

FORMAT = "b23d-trace"
FORMAT_VERSION = 2  # 2: the model's own output dataclasses (1: mirror classes, refused)
_HEADER = "__header__"
FORMAT_MODULE = "viz.trace"  # the module name the header gives this module's dataclasses


@dataclass
class TraceInfo:
    """Which pair and which weights the trace shows."""

    name: str  # "pair 003 (synth-00 seq-02/color_001)"
    checkpoint: str  # label of the weights ("full step 4000", "untrained")
    step: int  # training step of the weights, -1 unknown
    training: bool = False  # the model ran in training mode (AMAM on, patch features sampled)


@dataclass
class GroundTruth:
    """Correctness of the matches under the ground truth (:mod:`viz.trace.correctness`), never the model's."""

    coarse_correct: np.ndarray  # (K,) bool the matched patches overlap
    coarse_overlaps: np.ndarray  # (K,) float32 their ground-truth overlap
    fine_correct: np.ndarray  # (F,) bool an IR inlier
    # Every ground-truth patch pair (overlap above the PIR's threshold), so that any (token, node) can be
    # judged, not only the matched ones; None in traces saved before they were kept.
    patch_tokens: np.ndarray | None = None  # (P,) int64 image token
    patch_nodes: np.ndarray | None = None  # (P,) int64 point node

    def patch_pair(self, token: int, nodes: np.ndarray) -> np.ndarray | None:
        """(k,) bool: whether image ``token`` and each of ``nodes`` overlap under the ground truth; None
        when the trace does not hold the pairs."""
        if self.patch_tokens is None or self.patch_nodes is None:
            return None
        return np.isin(np.asarray(nodes), self.patch_nodes[self.patch_tokens == int(token)])


@dataclass
class FeatureColors:
    """Fine backbone features as colours: one PCA fitted on both modalities, so that matching features
    get similar colours and a modality gap shows as a colour shift."""

    image: np.ndarray  # (H, W, 3) uint8
    points: np.ndarray  # (N0, 3) uint8


@dataclass
class Trace:
    info: TraceInfo
    sample: PairSample  # the model's input, tensors as arrays
    output: B23DOutput  # the model's output, tensors as arrays
    truth: GroundTruth | None  # None: the pair has no depth + ground-truth pose to judge matches by
    colors: FeatureColors
    # b23d.metrics.PairMetrics as a dict: inlier_ratio, rmse, registered, rre, rte, patch_inlier_ratio, ...
    # Without ground truth only the keys that can be computed (num_correspondences, pose_success; with the
    # pose alone also rmse, registered, rre, rte); the others are absent or None.
    metrics: dict[str, Any] = field(default_factory=dict)

    # Shortcuts the viewers share (derived, not stored).
    @property
    def layout(self) -> ImagePatchLayout:
        return self.output.layout

    @property
    def points(self) -> np.ndarray:
        """(N0, 3) float32 the points the network saw, cloud frame."""
        return self.output.points

    @property
    def nodes(self) -> np.ndarray:
        """(M, 3) float32 point nodes (last pyramid level)."""
        return self.output.point_pyramid.points[-1]

    @property
    def node_masks(self) -> np.ndarray:
        """(M,) bool nodes with enough points to be matched."""
        return self.output.point_patches.node_masks

    @property
    def has_ground_truth(self) -> bool:
        """Whether the matches can be judged: the pair's depth and ground-truth pose are both known."""
        return self.truth is not None

    @property
    def gt_pose(self) -> np.ndarray | None:
        """(4, 4) float64 ground-truth cloud -> camera transform, None when unknown."""
        pose = self.sample.cloud_to_image
        return None if pose is None else np.asarray(pose, dtype=np.float64)

    @property
    def view_pose(self) -> np.ndarray | None:
        """(4, 4) float64 the camera the picture is drawn at: the ground truth, else the estimate, else
        None (no camera is known: the picture has no place in 3D)."""
        if self.gt_pose is not None:
            return self.gt_pose
        pose = self.output.pose
        return None if pose is None else np.asarray(pose, dtype=np.float64)

    def match_colors(self, kind: str) -> np.ndarray:
        """(n, 3) uint8 colours of the ``"coarse"`` or ``"fine"`` matches: green correct / red wrong under
        the ground truth, or without it each match's score, normalised over this pair's matches of that
        kind (:func:`viz.trace.colors.score_colors`)."""
        if kind not in ("coarse", "fine"):
            raise ValueError(f"match kind must be 'coarse' or 'fine', got {kind!r}")
        if self.truth is not None:
            correct = self.truth.coarse_correct if kind == "coarse" else self.truth.fine_correct
            return colors.correctness_colors(correct)
        scores = getattr(self.output, kind).scores
        return colors.score_colors(colors.normalize(scores)).reshape(-1, 3)

    def match_legend(self, kind: str) -> str:
        """One sentence saying what :meth:`match_colors` shows, and why."""
        if self.truth is not None:
            if kind == "coarse":
                return "green = the patches overlap under the ground truth, red = they do not"
            return "green = within 5 cm under the ground truth (IR inliers), red = not"
        scores = np.asarray(getattr(self.output, kind).scores, dtype=np.float64)
        span = f" ({scores.min():.3f} blue .. {scores.max():.3f} yellow)" if scores.size else ""
        why = "no depth" if self.gt_pose is not None else "no ground truth"
        return (
            f"coloured by match score{span}, not by correctness: this pair has {why}, so no match can be "
            "called correct or wrong"
        )

    @cached_property
    def point_to_node(self) -> np.ndarray:
        """(N0,) int64 node of each point's patch, -1 for points in no patch (beyond a patch's cap)."""
        patches = self.output.point_patches
        result = np.full(len(self.points), -1, dtype=np.int64)
        slots = np.broadcast_to(np.arange(len(patches.knn_indices))[:, None], patches.knn_indices.shape)
        result[patches.knn_indices[patches.knn_masks]] = slots[patches.knn_masks]
        return result

    @property
    def ransac_inliers(self) -> np.ndarray:
        """(F,) bool RANSAC inliers among the fine matches (none when the pose step did not run)."""
        estimate = self.output.pose_estimate
        if estimate is None:
            return np.zeros(len(self.output.fine.pixels), dtype=bool)
        return np.asarray(estimate.inliers, dtype=bool)

    def variance_kind(self, scale: int) -> str:
        """How the model models uncertainty at ``scale``: "per patch" (a (h_s, w_s) map), "per level" (one
        Gaussian for the whole level: the released code's, :data:`PER_LEVEL_VARIANCE`) or "none"."""
        variance = self.output.uhmm.variance_maps[scale]
        if variance is None:
            return "none"
        one_patch = tuple(self.layout.grid_shapes[scale]) == (1, 1)
        return "per level" if np.size(variance) == 1 and not one_patch else "per patch"

    def patch_variance(self, scale: int) -> np.ndarray | None:
        """(h_s, w_s) per-patch channel-mean variance at ``scale``; None without a per-patch map."""
        return self.output.uhmm.variance_maps[scale] if self.variance_kind(scale) == "per patch" else None

    def level_variance_text(self, scale: int) -> str:
        """One line on ``scale``'s variance for a viewer that has no per-patch map to draw there."""
        kind = self.variance_kind(scale)
        if kind == "per level":
            return f"{PER_LEVEL_VARIANCE}: {float(np.ravel(self.output.uhmm.variance_maps[scale])[0]):.4g}"
        return "no uncertainty layer" if kind == "none" else "per-patch variance"

    def node_variance(self) -> np.ndarray:
        """(M,) per-scale normalised variance in [0, 1] of the image patch each node's best coarse match
        points to; NaN for nodes without a match (or whose patch's scale has no per-patch variance)."""
        layout, coarse = self.layout, self.output.coarse
        maps = [self.patch_variance(s) for s in range(layout.num_scales)]
        normalised = [None if v is None else colors.normalize(v).ravel() for v in maps]
        values = np.full(len(self.nodes), np.nan)
        # Matches are sorted by decreasing score: walking them backwards leaves each node's best one.
        best_first = zip(coarse.image_indices, coarse.node_indices, coarse.scales, strict=True)
        for token, node, scale in reversed(list(best_first)):
            if normalised[scale] is not None:
                values[node] = normalised[scale][token - layout.offsets[scale]]
        return values

    def point_variance_colors(self) -> np.ndarray:
        """(N0, 3) uint8: the Figure 1a colour of :meth:`node_variance` of each point's node (grey: none)."""
        values = np.append(self.node_variance(), np.nan)  # index -1 (no patch) -> NaN -> neutral
        return colors.uncertainty_colors(values[self.point_to_node])

    @property
    def picture(self) -> np.ndarray:
        """(H, W, 3) uint8 colour picture, or the network's grayscale input stretched to 0-255."""
        if self.sample.rgb is not None:
            return self.sample.rgb
        gray = np.rint(colors.normalize(self.sample.image) * 255.0).astype(np.uint8)
        return np.repeat(gray[..., None], 3, axis=2)

    def save(self, path: str | Path) -> Path:
        """Write the trace to ``path`` (``.npz``) atomically."""
        arrays: dict[str, np.ndarray] = {}
        nodes: dict[str, Any] = {}
        _flatten(self, "", arrays, nodes)
        header = {"format": FORMAT, "version": FORMAT_VERSION, "nodes": nodes}
        arrays[_HEADER] = np.array(json.dumps(header))

        def write(tmp: Path) -> None:
            # Float features barely compress (deflating them tripled the save time for a quarter of the
            # size); indices, masks and the header do, by an order of magnitude.
            with zipfile.ZipFile(tmp, "w") as archive:
                for name, array in arrays.items():
                    info = zipfile.ZipInfo(f"{name}.npy")
                    info.compress_type = (
                        zipfile.ZIP_STORED if array.dtype.kind in "fc" else zipfile.ZIP_DEFLATED
                    )
                    with archive.open(info, "w", force_zip64=True) as handle:
                        np.lib.format.write_array(handle, np.asanyarray(array), allow_pickle=False)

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
                arrays = {name.removesuffix(".npy"): archive[name] for name in archive.files}
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as error:
            raise ValueError(f"{path}: not a readable trace ({error})") from None
        try:
            header = json.loads(str(arrays.pop(_HEADER)))
        except (KeyError, json.JSONDecodeError):
            raise ValueError(f"{path}: not a b23d trace (no header)") from None
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            raise ValueError(f"{path}: not a b23d trace (format {_get(header, 'format')!r})")
        if header.get("version") != FORMAT_VERSION:
            raise ValueError(
                f"{path}: trace format version {header.get('version')}, this version reads {FORMAT_VERSION} "
                "(record it again)"
            )
        try:
            trace = _unflatten("", arrays, header["nodes"])
        except _FormatError as error:
            raise ValueError(f"{path}: {error}") from None
        if not isinstance(trace, cls):
            raise ValueError(f"{path}: holds a {type(trace).__name__}, not a trace")
        return trace


def to_numpy(obj: Any) -> Any:
    """A copy of nested dataclasses / lists / tuples / dicts with every tensor as a NumPy array.

    Half-precision tensors become float32 (NumPy has no bfloat16); other dtypes are kept.
    """

    def convert(tensor: torch.Tensor) -> np.ndarray:
        tensor = tensor.detach().cpu()
        if tensor.dtype in (torch.float16, torch.bfloat16):
            tensor = tensor.float()
        return tensor.numpy()

    return map_tensors(obj, convert)


# ----------------------------------------------------------------------------- (de)serialisation
# Every node of the object tree gets a dotted key ("output.coarse.scores", "output.uhmm.means.0") and a
# descriptor in the header: {"kind": "dataclass", "type": ..., "fields": [...]}, {"kind": "list" / "tuple",
# "length": n}, {"kind": "array"} (the array is in the archive under the key), {"kind": "value", "value":
# JSON} or {"kind": "none"}. Dicts are JSON values (the metrics); NaN and inf survive json.


class _FormatError(Exception):
    """A trace file whose tree does not fit this version's classes (turned into one ValueError line)."""


def _flatten(obj: Any, key: str, arrays: dict[str, np.ndarray], nodes: dict[str, Any]) -> None:
    if obj is None:
        nodes[key] = {"kind": "none"}
    elif isinstance(obj, np.ndarray):
        if obj.dtype == object:
            raise TypeError(f"trace field {key!r}: object arrays cannot be saved")
        nodes[key] = {"kind": "array"}
        arrays[key] = obj
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        names = [f.name for f in dataclasses.fields(obj) if f.init]
        module = FORMAT_MODULE if type(obj).__module__ == __name__ else type(obj).__module__
        nodes[key] = {"kind": "dataclass", "type": f"{module}:{type(obj).__qualname__}"}
        nodes[key]["fields"] = names
        for name in names:
            _flatten(getattr(obj, name), _join(key, name), arrays, nodes)
    elif isinstance(obj, list | tuple):
        nodes[key] = {"kind": "list" if isinstance(obj, list) else "tuple", "length": len(obj)}
        for i, item in enumerate(obj):
            _flatten(item, _join(key, str(i)), arrays, nodes)
    elif isinstance(obj, np.generic):
        nodes[key] = {"kind": "value", "value": obj.item()}
    elif isinstance(obj, bool | int | float | str | dict):
        nodes[key] = {"kind": "value", "value": obj}
    else:
        raise TypeError(f"trace field {key!r}: cannot save a {type(obj).__name__}")


def _unflatten(key: str, arrays: dict[str, np.ndarray], nodes: dict[str, Any]) -> Any:
    node = nodes.get(key)
    if not isinstance(node, dict):
        raise _FormatError(f"trace is missing {key or 'its root'!r}")
    kind = node.get("kind")
    if kind == "none":
        return None
    if kind == "array":
        if key not in arrays:
            raise _FormatError(f"trace is missing {key!r}")
        return arrays[key]
    if kind == "value":
        return node.get("value")
    if kind in ("list", "tuple"):
        items = [_unflatten(_join(key, str(i)), arrays, nodes) for i in range(int(node.get("length", 0)))]
        return items if kind == "list" else tuple(items)
    if kind == "dataclass":
        cls = _trusted_class(str(node.get("type")))
        fields = [f for f in dataclasses.fields(cls) if f.init]
        expected = [f.name for f in fields]
        # A field added since the trace was saved takes its default (older traces stay readable).
        defaulted = {
            f.name
            for f in fields
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        }
        stored = list(node.get("fields", []))
        if not set(expected) - defaulted <= set(stored) <= set(expected):
            missing = sorted(set(expected) - defaulted - set(stored))
            extra = sorted(set(stored) - set(expected))
            raise _FormatError(
                f"{key or 'trace'} ({cls.__name__}) does not match this version: "
                + "; ".join(p for p in (_names("lacks", missing), _names("has unknown", extra)) if p)
                + " (record it again)"
            )
        kwargs = {name: _unflatten(_join(key, name), arrays, nodes) for name in expected if name in stored}
        try:
            return cls(**kwargs)
        except (TypeError, ValueError) as error:
            raise _FormatError(f"{key or 'trace'} ({cls.__name__}) is not valid: {error}") from None
    raise _FormatError(f"{key or 'trace'}: unknown node kind {kind!r}")


def _trusted_class(name: str) -> type:
    module, _, qualname = name.partition(":")
    if not (module.startswith("b23d.") or module == FORMAT_MODULE):
        raise _FormatError(f"refused class {name!r} (only b23d's and viz.trace's dataclasses)")
    try:
        source = sys.modules[__name__] if module == FORMAT_MODULE else importlib.import_module(module)
        cls = getattr(source, qualname)
    except (ImportError, AttributeError):
        raise _FormatError(f"class {name!r} does not exist in this version") from None
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise _FormatError(f"refused {name!r}: not a dataclass")
    return cls


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def _names(what: str, names: list[str]) -> str:
    return f"{what} {', '.join(names)}" if names else ""


def _get(header: Any, name: str) -> Any:
    return header.get(name) if isinstance(header, dict) else None


__all__ = [
    "FORMAT_VERSION",
    "PER_LEVEL_VARIANCE",
    "FeatureColors",
    "GroundTruth",
    "Trace",
    "TraceInfo",
    "to_numpy",
]
