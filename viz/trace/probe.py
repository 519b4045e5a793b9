"""The probe: forward hooks on B2-3Dnet's stages, and one run turned into a :class:`viz.trace.trace.Trace`.

::

    with Probe(model) as probe:
        probe.run(sample)            # model.predict(sample) with the hooks on
        trace = probe.trace(checkpoint="full step 4000", step=4000)
    # the hooks are gone: the model is exactly as it was

The trace is the model's own :class:`B23DOutput` (and its input sample) converted to NumPy, plus what
only the viewers add: ground-truth correctness, feature colours and metrics. The hooks are for what the
output cannot give: the stage outputs of a run stopped early (``stop_after``: the modality-gap analysis
needs the transformer only) and a stage-by-stage view of a run in progress. A hook only keeps a reference
to what its stage returned (no copy, no sync), so an attached probe changes none of the results. The
hooks fire whether the model runs in training or eval mode, whoever calls it.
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
from b23d.model.outputs import B23DOutput
from viz.trace.correctness import judge_pair
from viz.trace.stages import MODEL_STAGES
from viz.trace.trace import FeatureColors, GroundTruth, Trace, TraceInfo, to_numpy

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
        if stop_after is not None and stop_after not in MODEL_STAGES:
            raise ValueError(f"stop_after: unknown stage {stop_after!r}; valid: {', '.join(MODEL_STAGES)}")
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
        for name in MODEL_STAGES:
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
        """The latest complete run as a :class:`Trace`, with ground-truth correctness and metrics (as far
        as the sample has ground truth).

        Args:
            checkpoint: label of the weights, shown in recordings ("full step 4000").
            step: training step of the weights (-1: unknown).
            thresholds: metric thresholds (IR radius, PIR overlap, ...).
        """
        if "output" not in self.captured:
            raise ValueError(
                f"Probe.trace: the latest run did not finish (stop_after={self.stop_after!r}, or no run yet)"
            )
        return build_trace(
            self.captured["sample"],
            self.captured["output"],
            self.model.config,
            checkpoint=checkpoint,
            step=step,
            thresholds=thresholds,
        )


def build_trace(
    sample: PairSample,
    output: B23DOutput,
    config: ModelConfig,
    *,
    checkpoint: str = "",
    step: int = -1,
    thresholds: MetricThresholds | None = None,
) -> Trace:
    """``sample`` and the model's ``output`` for it as a trace, with what the viewers add; a pair without
    ground truth gets no correctness and only the metrics it allows
    (:func:`viz.trace.correctness.judge_pair`)."""
    truth, metrics = judge_pair(sample, output, config, thresholds)
    image_colors, point_colors = joint_pca_colors(output.backbone.image_fine[0], output.backbone.point_fine)
    index = int(sample.index)
    where = Path(sample.image_file)
    pair = f"pair {index:03d}" if index >= 0 else "pair"
    info = TraceInfo(
        name=f"{pair} ({sample.scene_name} {where.parent.name}/{where.stem})",
        checkpoint=checkpoint,
        step=int(step),
        training=output.amam is not None,
    )
    return Trace(
        info=info,
        sample=to_numpy(sample),
        output=to_numpy(output),
        truth=None
        if truth is None
        else GroundTruth(
            coarse_correct=truth.coarse_correct,
            coarse_overlaps=truth.coarse_overlaps.astype(np.float32),
            fine_correct=truth.fine_correct,
            **_patch_pairs(truth.patch_targets, thresholds or MetricThresholds()),
        ),
        colors=FeatureColors(image=image_colors, points=point_colors),
        metrics=metrics,
    )


def _patch_pairs(targets, thresholds: MetricThresholds) -> dict[str, np.ndarray]:
    """The ground-truth patch pairs as :class:`GroundTruth` keeps them: those a PIR counts as correct."""
    keep = (targets.overlaps > thresholds.patch_overlap).cpu().numpy()
    return {
        "patch_tokens": targets.image_indices.cpu().numpy()[keep].astype(np.int64),
        "patch_nodes": targets.node_indices.cpu().numpy()[keep].astype(np.int64),
    }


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


__all__ = ["PCA_FIT_ROWS", "Probe", "build_trace", "joint_pca_colors"]
