"""The probe: forward hooks on B2-3Dnet's stages that turn one run into a :class:`viz.trace.Trace`.

::

    with Probe(model) as probe:
        probe.run(sample)            # model.predict(sample) with the hooks on
        trace = probe.trace(checkpoint="full step 4000", step=4000)
    # the hooks are gone: the model is exactly as it was

A hook only keeps a reference to what its stage returned (no copy, no sync), so an attached probe costs
the forward pass next to nothing and changes none of its results; the trace is built afterwards. The
hooks fire whether the model runs in training or eval mode, whoever calls it. ``stop_after`` ends the
forward pass once a stage has run (the modality-gap analysis needs the transformer only).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from b23d.config import ModelConfig
from b23d.data.sample import PairSample
from b23d.metrics import MetricThresholds
from b23d.model.b23dnet import STAGE_MODULES
from b23d.model.outputs import B23DOutput
from viz.correctness import evaluate_matches
from viz.trace import (
    BackboneTrace,
    CoarseTrace,
    FeaturesTrace,
    FineTrace,
    PairInputs,
    PointPatchesTrace,
    PoseTrace,
    Trace,
    TraceInfo,
    UHMMTrace,
)

STAGES = STAGE_MODULES
PCA_FIT_ROWS = 20000  # rows per modality the feature PCA is fitted on


class _StopForward(Exception):
    """Raised by the ``stop_after`` hook to end the forward pass early."""


class Probe:
    """Forward hooks on a :class:`b23d.model.b23dnet.B23DNet`'s named stages; a context manager.

    Args:
        model: the network (its stages are looked up by name; a missing or None stage is skipped).
        stop_after: a stage name: the forward pass stops once it has run (:meth:`run` then returns
            None). Meant for :meth:`run`; any other caller of the model would see the exception.

    ``captured`` maps each stage name to what it returned in the latest run, plus ``"sample"`` (the
    model's input) and ``"output"`` (its :class:`B23DOutput`, absent after an early stop).
    """

    def __init__(self, model: nn.Module, *, stop_after: str | None = None) -> None:
        if stop_after is not None and stop_after not in STAGES:
            raise ValueError(f"stop_after: unknown stage {stop_after!r}; valid: {', '.join(STAGES)}")
        self.model = model
        self.stop_after = stop_after
        self.captured: dict[str, Any] = {}
        self._handles: list[torch.utils.hooks.RemovableHandle] = []

    @property
    def attached(self) -> bool:
        return bool(self._handles)

    def __enter__(self) -> Probe:
        if self.attached:
            raise RuntimeError("Probe: already attached")
        self._handles.append(self.model.register_forward_pre_hook(self._capture_input))
        self._handles.append(self.model.register_forward_hook(functools.partial(self._capture, "output")))
        for name in STAGES:
            module = getattr(self.model, name, None)
            if isinstance(module, nn.Module):
                self._handles.append(module.register_forward_hook(functools.partial(self._capture, name)))
        return self

    def __exit__(self, *exc_info: object) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles.clear()

    def _capture_input(self, module: nn.Module, args: tuple[Any, ...]) -> None:
        self.captured.clear()
        self.captured["sample"] = args[0]

    def _capture(self, name: str, module: nn.Module, args: tuple[Any, ...], output: Any) -> None:
        self.captured[name] = output
        if name == self.stop_after:
            raise _StopForward

    def run(self, sample: PairSample) -> B23DOutput | None:
        """``model.predict(sample)`` (eval mode, no autograd) with the hooks on; None after ``stop_after``."""
        if not self.attached:
            raise RuntimeError("Probe.run: use the probe as a context manager (`with Probe(model) as probe`)")
        try:
            return self.model.predict(sample)
        except _StopForward:
            return None

    def trace(
        self,
        *,
        checkpoint: str = "",
        step: int = -1,
        thresholds: MetricThresholds | None = None,
    ) -> Trace:
        """The latest complete run as a :class:`Trace`, with ground-truth correctness and metrics.

        Args:
            checkpoint: label of the weights, shown in recordings ("full step 4000").
            step: training step of the weights (-1: unknown).
            thresholds: metric thresholds (IR radius, PIR overlap, ...).
        """
        missing = [
            name for name in ("sample", "output", *STAGES[:3], *STAGES[4:7]) if name not in self.captured
        ]
        if missing:
            raise ValueError(
                f"Probe.trace: the latest run did not reach {', '.join(missing)} "
                f"(stop_after={self.stop_after!r}, or no run yet)"
            )
        return build_trace(
            self.captured, self.model.config, checkpoint=checkpoint, step=step, thresholds=thresholds
        )


def build_trace(
    captured: dict[str, Any],
    config: ModelConfig,
    *,
    checkpoint: str = "",
    step: int = -1,
    thresholds: MetricThresholds | None = None,
) -> Trace:
    """Turn a probe's captures (stage name -> stage output, plus ``sample`` / ``output``) into a trace."""
    sample: PairSample = captured["sample"]
    output: B23DOutput = captured["output"]
    _, image_fine = captured["image_backbone"]  # (1, Cf, H, W)
    point_feats = captured["point_backbone"]  # PointFeatures: coarse (M, C), fine (N0, Cf)
    image_tokens, point_tokens = captured["transformer"]  # (h*w, D), (M, D)
    uhmm = captured["uhmm"]
    coarse = captured["coarse_matching"]
    fine = captured["fine_matching"]
    pose = captured.get("pose_estimator")
    amam = captured.get("amam")
    truth = evaluate_matches(sample, output, config, thresholds)

    patches = output.point_patches
    point_to_node = torch.full((len(output.points),), -1, dtype=torch.long, device=output.points.device)
    node_of_slot = torch.arange(len(patches.knn_indices), device=point_to_node.device)[:, None]
    node_of_slot = node_of_slot.expand_as(patches.knn_indices)
    point_to_node[patches.knn_indices[patches.knn_masks]] = node_of_slot[patches.knn_masks]
    image_colors, point_colors = joint_pca_colors(image_fine[0], point_feats.fine)

    height, width = output.layout.height, output.layout.width
    index = int(sample.index)
    where = Path(sample.image_file)
    pair = f"pair {index:03d}" if index >= 0 else "pair"
    info = TraceInfo(
        name=f"{pair} ({sample.scene_name} {where.parent.name}/{where.stem})",
        scene_name=sample.scene_name,
        image_file=sample.image_file,
        cloud_file=sample.cloud_file,
        pair_index=index,
        checkpoint=checkpoint,
        step=int(step),
        patch_size=output.layout.patch_size,
        num_scales=output.layout.num_scales,
        training=amam is not None,
    )
    return Trace(
        info=info,
        inputs=PairInputs(
            image=_np(sample.image, np.float32).reshape(height, width),
            depth=_np(sample.depth, np.float32).reshape(height, width),
            points=_np(output.points, np.float32),
            intrinsics=_np(sample.intrinsics, np.float64),
            gt_pose=_np(sample.cloud_to_image, np.float64),
            rgb=None if sample.rgb is None else _np(sample.rgb, np.uint8),
        ),
        patches=PointPatchesTrace(
            nodes=_np(output.point_pyramid.points[-1], np.float32),
            node_masks=_np(patches.node_masks, bool),
            point_to_node=_np(point_to_node, np.int64),
        ),
        backbone=BackboneTrace(image_colors=image_colors, point_colors=point_colors),
        uhmm=UHMMTrace(
            means=[None if m is None else _np(m[0], np.float32) for m in uhmm.means],
            variances=[None if v is None else _np(v[0], np.float32) for v in uhmm.variances],
            variance_maps=[None if v is None else _np(v, np.float32) for v in uhmm.variance_maps],
            entropies=_np(uhmm.entropies, np.float32),
            initial_scores=_np(uhmm.initial_scores, np.float32),
            scores=_np(uhmm.scores, np.float32),
        ),
        features=FeaturesTrace(
            image=_np(image_tokens, np.float32),
            points=_np(point_tokens, np.float32),
            domain_logits=None if amam is None else _np(amam.logits, np.float32),
        ),
        coarse=CoarseTrace(
            image_indices=_np(coarse.image_indices, np.int64),
            node_indices=_np(coarse.node_indices, np.int64),
            scores=_np(coarse.scores, np.float32),
            scales=_np(coarse.scales, np.int64),
            correct=truth.coarse_correct,
            overlaps=truth.coarse_overlaps,
        ),
        fine=FineTrace(
            pixels=_np(fine.pixels, np.float32),
            points=_np(fine.points, np.float32),
            point_indices=_np(fine.point_indices, np.int64),
            scores=_np(fine.scores, np.float32),
            coarse_indices=_np(fine.coarse_indices, np.int64),
            scales=_np(fine.scales, np.int64),
            correct=truth.fine_correct,
        ),
        pose=PoseTrace(
            inliers=np.zeros(len(fine), dtype=bool) if pose is None else _np(pose.inliers, bool),
            success=bool(pose is not None and pose.success),
            transform=None if pose is None or pose.transform is None else _np(pose.transform, np.float64),
        ),
        metrics=truth.metrics_dict(),
    )


@torch.no_grad()
def joint_pca_colors(
    image_features: torch.Tensor, point_features: torch.Tensor
) -> tuple[np.ndarray, np.ndarray]:
    """RGB colours of (C, H, W) image and (N, C) point features from one 3-component PCA of both.

    Features are L2-normalised first (fine matching compares them by cosine). The PCA is fitted on at
    most :data:`PCA_FIT_ROWS` evenly strided rows per modality; each component is stretched between its
    1st and 99th percentile. Returns (H, W, 3) and (N, 3) uint8.
    """
    channels, height, width = image_features.shape
    image = F.normalize(image_features.detach().flatten(1).T.float(), dim=1)  # (H*W, C)
    points = F.normalize(point_features.detach().float(), dim=1)  # (N, C)
    fit = torch.cat(
        [image[:: max(1, len(image) // PCA_FIT_ROWS)], points[:: max(1, len(points) // PCA_FIT_ROWS)]]
    )
    mean = fit.mean(dim=0)
    centred = fit - mean  # (R, C)
    _, vectors = torch.linalg.eigh(centred.T @ centred / len(fit))  # ascending eigenvalues
    basis = vectors.flip(1)[:, :3]  # (C, <=3) leading components
    # Eigenvectors are defined up to sign: fix it so colours do not flip between runs or devices.
    signs = torch.sign(basis.gather(0, basis.abs().argmax(dim=0, keepdim=True)))
    basis = basis * signs
    if basis.shape[1] < 3:
        basis = F.pad(basis, (0, 3 - basis.shape[1]))
    projected = centred @ basis  # (R, 3)
    low = torch.quantile(projected, 0.01, dim=0)
    high = torch.quantile(projected, 0.99, dim=0)
    span = (high - low).clamp_min(1e-12)

    def colors(features: torch.Tensor) -> np.ndarray:
        t = (((features - mean) @ basis - low) / span).clamp(0.0, 1.0)
        return (t * 255.0).round().to(torch.uint8).cpu().numpy()

    return colors(image).reshape(height, width, 3), colors(points)


def _np(tensor: torch.Tensor, dtype: Any) -> np.ndarray:
    return tensor.detach().cpu().numpy().astype(dtype, copy=False)


__all__ = ["PCA_FIT_ROWS", "STAGES", "Probe", "build_trace", "joint_pca_colors"]
