"""Import 2D3D-MATR checkpoints: our BL is 2D3D-MATR, tensor for tensor (docs/REFERENCE.md).

The reference saves ``{"metadata": {...}, "model": state_dict}`` with plain containers, so it loads with
``torch.load(weights_only=True)``: a file that holds anything else is refused, never executed. Every
reference tensor maps to exactly one B2-3Dnet tensor (:data:`RULES`), every BL tensor must be filled, every
shape must fit the preset, and the weights stay float32. Ablations other than BL take the BL weights and
leave the modules B2-3Dnet adds (uncertainty layers, interaction stage, AMAM) at their initialisation, so
``b23d train --init-from`` can start B2-3Dnet from 2D3D-MATR.

The reference does not store its neighbour limits (it calibrates them on its training set at start-up):
``--calibrate-on`` runs the same calibration on the user's prepared data, otherwise the preset's documented
defaults are used. Nor does the file say which data set it was trained on; the matching settings differ
between 7-Scenes and RGB-D Scenes V2, so a preset that contradicts the file name is refused.
"""

from __future__ import annotations

import pickle
import re
import sys
import zipfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from b23d.checkpoint_format import Checkpoint, CheckpointError, archive_problem
from b23d.config import ModelConfig, get_config, replace_fields

# Reference name -> our name. The backbones and the patch pyramid keep the reference's inner names, so
# only their prefix changes; the transformer's inner names are ours.
RULES: tuple[tuple[re.Pattern[str], str], ...] = tuple(
    (re.compile(pattern), replacement)
    for pattern, replacement in (
        (r"^img_backbone\.", "image_backbone."),
        (r"^pcd_backbone\.", "point_backbone."),
        (r"^img_pyramid\.", "uhmm.pyramid."),
        (r"^transformer\.img_emb_proj\.", "transformer.image_pos.proj."),
        (r"^transformer\.pcd_emb_proj\.", "transformer.point_pos.proj."),
        (r"^transformer\.img_in_proj\.", "transformer.image_proj."),
        (r"^transformer\.pcd_in_proj\.", "transformer.point_proj."),
        (r"^transformer\.out_proj\.", "transformer.out_proj."),
        (
            r"^transformer\.transformer\.(\d+)\.attention\.attention\.([qkv])_token_layer\.",
            r"transformer.layers.\1.attention.attention.\2_proj.",
        ),
        (
            r"^transformer\.transformer\.(\d+)\.attention\.linear\.",
            r"transformer.layers.\1.attention.attention.out_proj.",
        ),
        (r"^transformer\.transformer\.(\d+)\.attention\.norm\.", r"transformer.layers.\1.attention.norm."),
        (r"^transformer\.transformer\.(\d+)\.output\.expand\.", r"transformer.layers.\1.feed_forward.mlp.0."),
        (
            r"^transformer\.transformer\.(\d+)\.output\.squeeze\.",
            r"transformer.layers.\1.feed_forward.mlp.2.",
        ),
        (r"^transformer\.transformer\.(\d+)\.output\.norm\.", r"transformer.layers.\1.feed_forward.norm."),
    )
)
# Tensors every 2D3D-MATR checkpoint holds: how a file is recognised.
SIGNATURE = ("img_backbone.encoder1.conv.weight", "pcd_backbone.encoder1_1.conv.kernel_points")
# A tensor only B2-3Dnet's released model holds (its level-0 variance convolution): a file that has it is
# a B2-3Dnet checkpoint built on 2D3D-MATR, read by b23d.released_import.
B23DNET_SIGNATURE = "i0_conv.weight"
# File-name tokens of the data set a checkpoint was trained on (the authors name them by data set).
DATASET_TOKENS = {"7scenes": ("7scenes", "7-scenes", "sevenscenes"), "rgbdv2": ("rgbdv2", "rgbd-v2", "rgbd")}
PRESET_DATASETS = {"paper-7scenes": "7scenes", "paper-rgbdv2": "rgbdv2"}


class ReferenceImportError(CheckpointError):
    """A 2D3D-MATR checkpoint that cannot be imported; the message names the file and the tensor."""


@dataclass
class ImportedModel:
    """A converted checkpoint: the config to build and the complete B2-3Dnet state dict (float32)."""

    config: ModelConfig
    model_state: dict[str, torch.Tensor]
    metadata: dict[str, Any]  # the reference's own metadata (epoch, total_steps)
    source: Path


def our_name(reference_name: str) -> str | None:
    """The B2-3Dnet state-dict name a reference tensor maps to (None: no rule covers it)."""
    for pattern, replacement in RULES:
        if pattern.match(reference_name):
            return pattern.sub(replacement, reference_name, count=1)
    return None


def _is_vision3d_payload(payload: Any) -> bool:
    """A loaded ``{"model": state_dict, ...}`` file of the vision3d code base, without a b23d config."""
    return (
        isinstance(payload, dict)
        and "config" not in payload
        and isinstance(payload.get("model"), dict)
        and all(name in payload["model"] for name in SIGNATURE)
    )


def is_reference_payload(payload: Any) -> bool:
    """True for a loaded 2D3D-MATR checkpoint (``{"model": state_dict, ...}`` without a b23d config); a
    B2-3Dnet file, which holds every 2D3D-MATR tensor too, is told apart by its own tensors."""
    return _is_vision3d_payload(payload) and B23DNET_SIGNATURE not in payload["model"]


def is_b23dnet_payload(payload: Any) -> bool:
    """True for a loaded checkpoint of the authors' released B2-3Dnet (it holds ``i0_conv.weight``)."""
    return _is_vision3d_payload(payload) and B23DNET_SIGNATURE in payload["model"]


def load_plain_payload(path: str | Path) -> Any:
    """``torch.load(weights_only=True)`` of a file, every failure one :class:`ReferenceImportError` line."""
    path = Path(path)
    if not path.is_file():
        raise ReferenceImportError(f"{path}: {'is a directory' if path.is_dir() else 'not found'}")
    problem = archive_problem(path)
    if problem is not None:
        raise ReferenceImportError(f"{path}: {problem}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise ReferenceImportError(
            f"{path}: refused: the file holds more than tensors and plain containers"
        ) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as error:
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise ReferenceImportError(f"{path}: not a readable PyTorch checkpoint ({reason})") from None


def state_of_payload(path: str | Path, payload: Any) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The state dict and metadata of a loaded vision3d file whose entries must all be tensors."""
    state = payload["model"]
    for name, tensor in state.items():
        if not isinstance(tensor, torch.Tensor):
            raise ReferenceImportError(f"{path}: entry {name!r} of the state dict is not a tensor")
    metadata = payload.get("metadata", {})
    return state, metadata if isinstance(metadata, dict) else {}


def first_tensor_hint(payload: Any) -> str:
    """``"; its first tensor is 'x'"`` for an error line about a file that is not what was asked."""
    keys = list(payload.get("model", payload))[:1] if isinstance(payload, dict) else []
    return f"; its first tensor is {keys[0]!r}" if keys else ""


def read_vision3d_state(path: str | Path, kind: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The state dict and metadata of a ``kind`` ("2d3dmatr" / "b23dnet") checkpoint, loaded without
    running code; a file of the other kind is sent to its ``--from``."""
    payload = load_plain_payload(path)
    b23dnet = kind == "b23dnet"
    name, other = ("B2-3Dnet", "2D3D-MATR") if b23dnet else ("2D3D-MATR", "B2-3Dnet")
    if (is_reference_payload if b23dnet else is_b23dnet_payload)(payload):
        holds = "no" if b23dnet else "it holds"
        raise ReferenceImportError(
            f"{path}: a {other} checkpoint ({holds} {B23DNET_SIGNATURE}), not {name}: use --from "
            f"{'2d3dmatr' if b23dnet else 'b23dnet'}"
        )
    if not (is_b23dnet_payload if b23dnet else is_reference_payload)(payload):
        required = (*SIGNATURE, B23DNET_SIGNATURE) if b23dnet else SIGNATURE
        model = payload.get("model") if isinstance(payload, dict) else None
        if not isinstance(model, dict):
            reason = f"no 'model' state dict{first_tensor_hint(payload)}"
        elif isinstance(payload, dict) and "config" in payload:
            reason = "it holds a b23d config: a b23d checkpoint, which every loader reads as it is"
        else:  # name what is missing, not what happens to come first
            missing = [tensor for tensor in required if tensor not in model]
            reason = f"its 'model' state dict lacks {', '.join(repr(t) for t in missing)}"
            if len(missing) == len(required):  # nothing of ours: say what it does hold
                reason += first_tensor_hint(payload)
        raise ReferenceImportError(f"{path}: not a {name} checkpoint ({reason})")
    return state_of_payload(path, payload)


def read_reference_state(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The state dict and metadata of a 2D3D-MATR checkpoint, loaded without running code."""
    return read_vision3d_state(path, "2d3dmatr")


def dataset_of(path: str | Path) -> str | None:
    """The data set a checkpoint's file name names ("7scenes" / "rgbdv2"), or None."""
    name = Path(path).name.lower()
    for dataset, tokens in DATASET_TOKENS.items():
        if any(token in name for token in tokens):
            return dataset
    return None


def check_preset_fits_file(path: str | Path, preset: str) -> None:
    """Refuse a paper preset that contradicts the data set the file name states."""
    named, expected = dataset_of(path), PRESET_DATASETS.get(preset)
    if named is not None and expected is not None and named != expected:
        other = next(p for p, d in PRESET_DATASETS.items() if d == named)
        raise ReferenceImportError(
            f"{path}: the file name says it was trained on {named}, but --preset {preset} carries the "
            f"{expected} matching settings; use --preset {other}"
        )


def convert_state(
    reference_state: dict[str, torch.Tensor], config: ModelConfig, source: str | Path, seed: int = 0
) -> dict[str, torch.Tensor]:
    """Map a reference state dict onto a model built from ``config``; raise on the first misfit.

    Modules outside BL keep the initialisation of ``torch.manual_seed(seed)``.
    """
    from b23d.model.b23dnet import B23DNet

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        own = B23DNet(config).state_dict()
    with torch.device("meta"):  # names only: nothing is allocated
        baseline = B23DNet(replace_fields(config, _bl_updates())).state_dict().keys()
    shapes = {name: tuple(tensor.shape) for name, tensor in own.items()}
    mapped = place_tensors(
        reference_state, our_name, shapes, config, source, "B2-3Dnet's BL", baseline, "2D3D-MATR's state dict"
    )
    return {name: mapped.get(name, tensor) for name, tensor in own.items()}


def place_tensors(
    state: dict[str, torch.Tensor],
    rename: Callable[[str], str | None],
    shapes: dict[str, tuple[int, ...]],
    config: ModelConfig,
    source: str | Path,
    model: str,
    required: Iterable[str],
    whole: str,
    origin: Callable[[str], str] | None = None,
) -> dict[str, torch.Tensor]:
    """Our name -> float32 copy of every tensor of ``state``, renamed by ``rename``; raise on the first
    tensor without a place in ``shapes`` (the model's name -> shape), taken twice, not float, or of the
    wrong shape, then on the first of ``required`` (our names) left unfilled. ``model`` names the target
    in the errors ("B2-3Dnet's BL"), ``whole`` what the file should hold, ``origin`` where a missing
    tensor comes from in the file."""
    mapped: dict[str, torch.Tensor] = {}
    sources: dict[str, str] = {}
    for name, tensor in state.items():
        target = rename(name)
        if target is None or target not in shapes:
            raise ReferenceImportError(
                f"{source}: tensor {name!r} has no place in {model}"
                + (f" (would be {target!r})" if target else "")
            )
        if target in sources:
            raise ReferenceImportError(
                f"{source}: tensors {sources[target]!r} and {name!r} both map to {target!r}"
            )
        if not tensor.is_floating_point():
            raise ReferenceImportError(f"{source}: tensor {name!r} is {tensor.dtype}, expected float32")
        if tuple(tensor.shape) != shapes[target]:
            raise ReferenceImportError(
                f"{source}: tensor {name!r} has shape {tuple(tensor.shape)}, but preset {config.name!r} "
                f"expects {shapes[target]} at {target!r}"
            )
        mapped[target], sources[target] = tensor.detach().to(torch.float32).contiguous().clone(), name
    missing = [name for name in required if name not in mapped]
    if missing:
        where = f"from {origin(missing[0])}; " if origin is not None else ""
        raise ReferenceImportError(
            f"{source}: no tensor for {missing[0]!r} ({where}and {len(missing) - 1} more): the file lacks "
            f"part of {whole}"
        )
    return mapped


def _bl_updates() -> dict[str, Any]:
    return {
        "ablation": "BL",
        "uhmm.use_interaction": False,
        "uhmm.use_uncertainty": False,
        "amam.enabled": False,
    }


def import_reference(
    path: str | Path,
    preset: str,
    *,
    ablation: str = "BL",
    neighbor_limits: tuple[int, ...] | None = None,
    overrides: dict[str, Any] | None = None,
    seed: int = 0,
) -> ImportedModel:
    """Convert a 2D3D-MATR checkpoint into a B2-3Dnet model of ``preset`` / ``ablation``."""
    check_preset_fits_file(path, preset)
    state, metadata = read_reference_state(path)
    fields = dict(overrides or {})
    if neighbor_limits is not None:
        fields["point_backbone__neighbor_limits"] = tuple(int(n) for n in neighbor_limits)
    config = get_config(preset, ablation, **fields)
    return ImportedModel(config, convert_state(state, config, path, seed), metadata, Path(path))


def checkpoint_from_reference(path: str | Path, payload: dict[str, Any]) -> Checkpoint:
    """A loaded 2D3D-MATR file as a BL :class:`Checkpoint`, converted in memory (``b23d eval``, the
    viewers); its preset comes from the data set its file name states, and a line on stderr says so."""
    path = Path(path)
    dataset = dataset_of(path)
    if dataset is None:
        raise ReferenceImportError(
            f"{path}: a 2D3D-MATR checkpoint whose file name does not say its data set (7scenes / rgbdv2); "
            "convert it with b23d import --from 2d3dmatr --preset paper-7scenes|paper-rgbdv2"
        )
    if not is_reference_payload(payload):
        raise ReferenceImportError(f"{path}: not a 2D3D-MATR checkpoint")
    preset = next(p for p, d in PRESET_DATASETS.items() if d == dataset)
    config = get_config(preset, "BL")
    state = convert_state(payload["model"], config, path)
    print(
        f"{path}: 2D3D-MATR checkpoint, converted in memory to {preset} BL (neighbour limits "
        f"{config.point_backbone.neighbor_limits}: the preset's defaults; b23d import --calibrate-on "
        "calibrates them on your data)",
        file=sys.stderr,
    )
    metadata = payload.get("metadata") if isinstance(payload.get("metadata"), dict) else {}
    step = int(metadata.get("total_steps", 0) or 0)
    return Checkpoint(path, config, state, step, {"metadata": {"source": f"2d3dmatr:{path.name}"}})


def calibrate_on(root: str | Path, config: ModelConfig) -> tuple[int, ...]:
    """Neighbour limits calibrated on a prepared data root, as the reference does on its training set."""
    from b23d.model.point_pyramid import calibrate_neighbor_limits_on_root

    root = Path(root)
    splits = [s for s in ("train", "trainval", "val", "test", "test-full") if _has_split(root, s)]
    if not splits:
        raise ValueError(f"--calibrate-on {root}: no metadata/<split>.pkl found")
    return tuple(int(n) for n in calibrate_neighbor_limits_on_root(root, config.point_backbone, splits[0]))


def _has_split(root: Path, split: str) -> bool:
    return (root / "metadata" / f"{split}.pkl").is_file()


__all__ = [
    "B23DNET_SIGNATURE",
    "RULES",
    "ImportedModel",
    "ReferenceImportError",
    "check_preset_fits_file",
    "checkpoint_from_reference",
    "convert_state",
    "dataset_of",
    "import_reference",
    "is_b23dnet_payload",
    "is_reference_payload",
    "load_plain_payload",
    "our_name",
    "place_tensors",
    "read_reference_state",
    "read_vision3d_state",
    "state_of_payload",
]
