"""A ``b23d train`` callback that logs training to a Rerun recording over a ``step`` timeline.

Opt in with ``b23d train ... --callback viz.rerun.train_log:RerunTrainLogger``. It logs

- every scalar the trainer writes to ``metrics.jsonl`` (``train/<name>``), at every step;
- on a fixed probe batch (the first pairs of the split, spread evenly, no augmentation) at the start,
  every ``every`` steps, at each checkpoint and at the end: the MMD between the transformer's image and
  point features (``probe/mmd``, :mod:`viz.analysis.mmd`) and each scale's mean patch variance and entropy
  (``probe/variance/s<s>``, ``probe/entropy/s<s>``), and the collapse meter of the fine features
  (``probe/collapse/<pair>``: mean cosine of pixel-pixel, point-point, pixel-point and ground-truth
  pixel-point features, :mod:`b23d.collapse`), the sign of the fine-feature collapse.

The probe runs in eval mode without gradients inside ``torch.random.fork_rng``, so training draws the
same random numbers with or without the callback. The recording streams into a temporary file in the run
folder and is renamed to ``train.rrd`` (``train-from-step-N.rrd`` after a resume) when training ends.
"""

from __future__ import annotations

import numbers
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from viz.analysis.mmd import mmd2_unbiased

PROBE_MAX_PER_MODALITY = 1000  # features per modality for the probe batch's MMD


class RerunTrainLogger:
    """Factory signature ``RerunTrainLogger(run_dir)`` as ``b23d train --callback`` expects.

    Args:
        run_dir: the training run's folder (the recording goes there).
        every: probe-batch statistics every this many steps (and at checkpoints, start and end).
        probe_pairs: pairs in the fixed probe batch.
        split: split the probe batch is drawn from.
    """

    def __init__(
        self, run_dir: str | Path, *, every: int = 100, probe_pairs: int = 2, split: str = "train"
    ) -> None:
        if every < 1 or probe_pairs < 1:
            raise ValueError(
                f"RerunTrainLogger: every and probe_pairs must be >= 1, got {every}, {probe_pairs}"
            )
        self.run_dir = Path(run_dir)
        self.every = every
        self.probe_pairs = probe_pairs
        self.split = split
        self.path: Path | None = None  # the final recording, known once training starts
        self._rec = None
        self._tmp: Path | None = None
        self._samples: list[Any] = []
        self._probed_step: int | None = None

    # ------------------------------------------------------------------------------ trainer hooks
    def on_start(self, trainer) -> None:
        import rerun as rr
        import rerun.blueprint as rrb

        from b23d.data import PairDataset
        from viz.analysis.gap import pair_indices

        start = int(trainer.step)
        self.path = self.run_dir / ("train.rrd" if start == 0 else f"train-from-step-{start}.rrd")
        config = trainer.model_config
        dataset = PairDataset(
            trainer.dataset.root,
            self.split,
            image_size=config.image_size,
            max_points=config.point_backbone.max_points,
        )
        self._samples = [dataset[i] for i in pair_indices(len(dataset), self.probe_pairs)]

        self.run_dir.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".train.", suffix=".rrd.tmp", dir=self.run_dir)
        os.close(fd)
        self._tmp = Path(tmp)
        self._rec = rr.RecordingStream(
            "b23d", recording_id=f"train-{self.run_dir.name}-{start}", send_properties=False
        )
        self._rec.set_log_time_enabled(False)
        blueprint = rrb.Blueprint(
            rrb.Grid(
                rrb.TimeSeriesView(name="training scalars", origin="train"),
                rrb.TimeSeriesView(name="modality gap (MMD, probe batch)", origin="probe/mmd"),
                rrb.TimeSeriesView(name="mean patch variance per scale", origin="probe/variance"),
                rrb.TimeSeriesView(name="entropy per scale", origin="probe/entropy"),
                rrb.TimeSeriesView(
                    name="collapse meter (mean cosine, fine features)", origin="probe/collapse"
                ),
            ),
            rrb.TimePanel(timeline="step", state="expanded"),
        )
        self._rec.save(self._tmp, default_blueprint=blueprint)
        self._rec.send_recording_name(f"training {self.run_dir.name} ({config.name}, {config.ablation})")
        self._probe(trainer)

    def on_step(self, trainer, record: dict[str, Any], output: Any, sample: Any) -> None:
        import rerun as rr

        if self._rec is None:
            return
        self._rec.set_time("step", sequence=int(trainer.step))
        for name, value in record.items():
            if name != "step" and isinstance(value, numbers.Real) and not isinstance(value, bool):
                self._rec.log(f"train/{name}", rr.Scalars(float(value)))
        if trainer.step % self.every == 0:
            self._probe(trainer)

    def on_checkpoint(self, trainer, path: Path) -> None:
        self._probe(trainer)

    def on_end(self, trainer) -> None:
        if self._rec is None:
            return
        self._probe(trainer)
        self._rec.disconnect()
        os.replace(self._tmp, self.path)
        self._rec = None

    # ------------------------------------------------------------------------------ probe batch
    def _probe(self, trainer) -> None:
        import rerun as rr

        step = int(trainer.step)
        if self._rec is None or self._probed_step == step:
            return
        self._probed_step = step
        stats = probe_statistics(trainer.model, self._samples)
        self._rec.set_time("step", sequence=step)
        self._rec.log("probe/mmd", rr.Scalars(stats["mmd"]))
        for s, (variance, entropy) in enumerate(zip(stats["variance"], stats["entropy"], strict=True)):
            if variance is not None:
                self._rec.log(f"probe/variance/s{s}", rr.Scalars(variance))
            self._rec.log(f"probe/entropy/s{s}", rr.Scalars(entropy))
        for name, value in stats["collapse"].items():
            if np.isfinite(value):
                self._rec.log(f"probe/collapse/{name}", rr.Scalars(value))


def probe_statistics(model: torch.nn.Module, samples: list[Any]) -> dict[str, Any]:
    """MMD of the transformer's image vs point features pooled over ``samples``, per scale the mean patch
    variance (None without an uncertainty layer) and mean entropy, and the collapse meter of the fine
    features (over the samples with ground truth), from one eval-mode pass each.

    Runs inside ``torch.random.fork_rng``: the caller's random streams are left as they were.
    """
    from b23d.collapse import collapse_meter, mean_meter
    from b23d.losses.targets import build_fine_targets
    from viz.trace.probe import Probe

    device = next(model.parameters()).device
    radius = model.config.loss.fine_positive_radius_3d
    meters = []
    image, points = [], []
    variances: list[list[float]] = []
    entropies: list[np.ndarray] = []
    rng_devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=rng_devices), Probe(model, stop_after="uhmm") as probe:
        for sample in samples:
            probe.run(sample)
            image_tokens, point_nodes = probe.captured["transformer"]
            uhmm = probe.captured["uhmm"]
            image.append(image_tokens.float().cpu().numpy())
            points.append(point_nodes.float().cpu().numpy())
            variances.append([None if v is None else float(v.mean()) for v in uhmm.variance_maps])
            entropies.append(uhmm.entropies.float().cpu().numpy())
            if sample.has_ground_truth and len(sample.points) <= model.config.point_backbone.max_points:
                fine = build_fine_targets(sample, sample.points, radius_3d=radius)
                _, image_fine = probe.captured["image_backbone"]  # (1, C, H, W)
                pixel_features = image_fine[0].flatten(1).T.cpu()  # (H*W, C)
                point_features = probe.captured["point_backbone"].fine.cpu()  # (N, C)
                meters.append(
                    collapse_meter(pixel_features, point_features, fine.flat_pixels, fine.point_indices)
                )
    image, points = np.concatenate(image), np.concatenate(points)
    rng = np.random.default_rng(0)
    image, points = (
        x[np.sort(rng.choice(len(x), PROBE_MAX_PER_MODALITY, replace=False))]
        if len(x) > PROBE_MAX_PER_MODALITY
        else x
        for x in (image, points)
    )
    per_scale = zip(*variances, strict=True)
    return {
        "mmd": mmd2_unbiased(image, points).mmd,
        "variance": [None if None in values else float(np.mean(values)) for values in per_scale],
        "entropy": [float(e) for e in np.mean(entropies, axis=0)],
        "collapse": {k: v for k, v in mean_meter(meters).to_dict().items() if k != "pairs"},
    }


__all__ = ["PROBE_MAX_PER_MODALITY", "RerunTrainLogger", "probe_statistics"]
