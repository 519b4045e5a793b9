"""Import the authors' released B2-3Dnet checkpoints (Czx-ustc/B23Dnet@034054b) as variant ``"released"``.

The released model is 2D3D-MATR plus four modules (docs/REFERENCE.md, "The released code"): its file holds
the 389 2D3D-MATR tensors, which map as :mod:`b23d.reference_import` maps them, and

- ``crosstransformer.*`` (106, the fusion transformer's names) -> ``uhmm.interaction.*`` under the same
  renaming (:class:`b23d.model.released_interaction.SharedCrossInteraction`);
- ``i0_conv.*`` / ``i1_conv.*`` -> ``uhmm.uncertainty.{0,1}.variance_conv.*``
  (:class:`b23d.model.released_uncertainty.MapUncertainty`);
- ``classifier.fc{1,2,3}.*`` -> ``amam.classifier.{0,2,4}.*``;
- ``p_layer.*`` (RGB-D V2 folder only, a Conv1d the forward never calls): accepted and dropped, and a line
  says so.

The import is strict: 505 tensors (7-Scenes folder) or 507 (RGB-D V2), each placed exactly once, every
tensor of the released ``full`` model filled, every shape checked against the preset. The file is read with
``torch.load(weights_only=True)``: a file that holds anything but tensors and plain containers is refused,
never executed. A B2-3Dnet file is told apart from a 2D3D-MATR one by ``i0_conv.weight``; its data set by
``p_layer``, which only the RGB-D V2 folder builds (and by its file name, when that says).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import torch

from b23d.checkpoint_format import Checkpoint
from b23d.config import ModelConfig, get_config
from b23d.reference_import import (
    PRESET_DATASETS,
    ImportedModel,
    ReferenceImportError,
    check_preset_fits_file,
    dataset_of,
    is_b23dnet_payload,
    our_name,
    place_tensors,
    read_vision3d_state,
    state_of_payload,
)
from b23d.state_shapes import expected_state_shapes

# Released top-level module -> our module (the 2D3D-MATR part: b23d.reference_import.RULES).
MODULES = {
    "crosstransformer.": "uhmm.interaction.",
    "i0_conv.": "uhmm.uncertainty.0.variance_conv.",
    "i1_conv.": "uhmm.uncertainty.1.variance_conv.",
    "classifier.fc1.": "amam.classifier.0.",
    "classifier.fc2.": "amam.classifier.2.",
    "classifier.fc3.": "amam.classifier.4.",
}
UNUSED_PREFIX = "p_layer."  # B23D.rgbdv2's Conv1d(256, 256, 1), built and never called
RGBDV2_TENSOR = "p_layer.weight"  # only the RGB-D V2 folder builds it


def released_to_ours(name: str) -> str | None:
    """Our state-dict name of a released B2-3Dnet tensor (None: nothing covers it; ``p_layer`` included)."""
    if name.startswith("crosstransformer."):
        # The same inner names as the fusion transformer: its renaming, under another prefix.
        inner = our_name("transformer." + name.removeprefix("crosstransformer."))
        return None if inner is None else MODULES["crosstransformer."] + inner.removeprefix("transformer.")
    for prefix, ours in MODULES.items():
        if name.startswith(prefix):
            return ours + name.removeprefix(prefix)
    return our_name(name)


def _released_module_of(ours: str) -> str:
    """The released module a tensor of ours comes from, for error lines ("i0_conv", "crosstransformer")."""
    for prefix, own in MODULES.items():
        if ours.startswith(own):
            return prefix.rstrip(".")
    return "2D3D-MATR part"


def dataset_of_state(state: dict[str, torch.Tensor]) -> str:
    """The data set of the experiment folder that built ``state``: "rgbdv2" when it holds ``p_layer``."""
    return "rgbdv2" if RGBDV2_TENSOR in state else "7scenes"


def check_preset_fits_state(path: str | Path, state: dict[str, torch.Tensor], preset: str) -> None:
    """Refuse a paper preset of the other data set than the folder the tensors come from."""
    folder, expected = dataset_of_state(state), PRESET_DATASETS.get(preset)
    if expected is None or folder == expected:
        return
    other = next(p for p, d in PRESET_DATASETS.items() if d == folder)
    held = "holds p_layer, which only" if folder == "rgbdv2" else "lacks p_layer, which"
    raise ReferenceImportError(
        f"{path}: the file {held} the released RGB-D V2 folder builds: it was made for {folder}, but "
        f"--preset {preset} carries the {expected} settings; use --preset {other}"
    )


def released_config(preset: str, overrides: dict[str, Any] | None = None) -> ModelConfig:
    """``preset``'s ``full`` in variant "released", then ``overrides`` (``section__field=value``)."""
    return get_config(preset, "full", variant="released", **dict(overrides or {}))


def convert_released_state(
    state: dict[str, torch.Tensor], config: ModelConfig, source: str | Path
) -> tuple[dict[str, torch.Tensor], list[str]]:
    """Map a released state dict onto the released model ``config`` describes, strictly.

    Returns (our name -> float32 tensor in the model's order, the dropped ``p_layer`` names); raises
    :class:`ReferenceImportError` on the first tensor without a place, of the wrong shape, or missing.
    """
    if config.variant != "released" or config.ablation != "full":
        raise ReferenceImportError(
            f"{source}: a released B2-3Dnet file holds the whole model: it imports into variant 'released', "
            f"ablation 'full' (got {config.variant!r}, {config.ablation!r})"
        )
    dropped = [name for name in state if name.startswith(UNUSED_PREFIX)]
    kept = {name: tensor for name, tensor in state.items() if not name.startswith(UNUSED_PREFIX)}
    shapes = expected_state_shapes(config)
    model, whole = "the released B2-3Dnet", "the released B2-3Dnet's state dict"
    mapped = place_tensors(
        kept, released_to_ours, shapes, config, source, model, shapes, whole, origin=_released_module_of
    )
    return {name: mapped[name] for name in shapes}, dropped


def read_released_state(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The state dict and metadata of a released B2-3Dnet checkpoint, loaded without running code."""
    return read_vision3d_state(path, "b23dnet")


def import_released(
    path: str | Path,
    preset: str,
    *,
    neighbor_limits: tuple[int, ...] | None = None,
    overrides: dict[str, Any] | None = None,
) -> tuple[ImportedModel, list[str]]:
    """Convert a released B2-3Dnet checkpoint into our variant "released" of ``preset``'s ``full``.

    Returns the model and the names of the dropped tensors (``p_layer``)."""
    check_preset_fits_file(path, preset)
    state, metadata = read_released_state(path)
    check_preset_fits_state(path, state, preset)
    fields = dict(overrides or {})
    if neighbor_limits is not None:
        fields["point_backbone__neighbor_limits"] = tuple(int(n) for n in neighbor_limits)
    config = released_config(preset, fields)
    model_state, dropped = convert_released_state(state, config, path)
    return ImportedModel(config, model_state, metadata, Path(path)), dropped


def dropped_line(path: str | Path, dropped: list[str]) -> str | None:
    """The line saying ``p_layer`` was dropped (None when the file had none)."""
    if not dropped:
        return None
    return (
        f"{path}: {', '.join(dropped)} dropped ({len(dropped)} tensors of the RGB-D V2 folder's p_layer, "
        "which the released forward never calls)"
    )


def checkpoint_from_b23dnet(path: str | Path, payload: dict[str, Any]) -> Checkpoint:
    """A loaded released B2-3Dnet file as a :class:`Checkpoint` of variant "released" (``b23d eval``, the
    viewers), converted in memory; its preset comes from its tensors (``p_layer``: RGB-D V2), and a line on
    stderr says so."""
    path = Path(path)
    if not is_b23dnet_payload(payload):
        raise ReferenceImportError(f"{path}: not a B2-3Dnet checkpoint")
    state, metadata = state_of_payload(path, payload)
    dataset = dataset_of_state(state)
    named = dataset_of(path)
    if named is not None and named != dataset:
        raise ReferenceImportError(
            f"{path}: the file name says {named}, its tensors say {dataset} (p_layer is the RGB-D V2 "
            "folder's)"
        )
    preset = next(p for p, d in PRESET_DATASETS.items() if d == dataset)
    config = released_config(preset)
    model_state, dropped = convert_released_state(state, config, path)
    lines = [
        f"{path}: B2-3Dnet checkpoint, converted in memory to {preset} full, variant released (neighbour "
        f"limits {config.point_backbone.neighbor_limits}: the preset's defaults; b23d import --calibrate-on "
        "calibrates them on your data)",
        dropped_line(path, dropped),
    ]
    print("\n".join(line for line in lines if line), file=sys.stderr)
    step = int(metadata.get("total_steps", 0) or 0)
    return Checkpoint(path, config, model_state, step, {"metadata": {"source": f"b23dnet:{path.name}"}})


__all__ = [
    "MODULES",
    "check_preset_fits_state",
    "checkpoint_from_b23dnet",
    "convert_released_state",
    "dataset_of_state",
    "dropped_line",
    "import_released",
    "read_released_state",
    "released_config",
    "released_to_ours",
]
