"""Checkpoints that are written atomically and loaded without executing code.

Training checkpoints (``torch.save`` of plain containers and tensors) hold the model, optimiser,
scheduler and RNG states, the config and the step. They are read back with ``torch.load(...,
weights_only=True)``, whose unpickler refuses anything but tensors and plain containers, so a
checkpoint from someone else cannot run code. Compact exports for sharing (the demo assets) are
safetensors files in float16 with the config as JSON metadata.
"""

from __future__ import annotations

import json
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from b23d.config import ModelConfig
from b23d.config import diff as config_diff
from b23d.config import from_dict as config_from_dict
from b23d.config import to_dict as config_to_dict
from b23d.fileio import atomic_write

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit the requested model."""


@dataclass
class Checkpoint:
    """What a checkpoint file holds, with the config parsed back into its dataclass."""

    path: Path
    config: ModelConfig
    model_state: dict[str, torch.Tensor]
    step: int
    extra: dict[str, Any]  # optimiser / scheduler / RNG states and anything the trainer stores


def save_checkpoint(
    path: str | Path,
    *,
    config: ModelConfig,
    model_state: dict[str, torch.Tensor],
    step: int,
    **extra: Any,
) -> Path:
    """Write a training checkpoint atomically."""
    payload = {
        "format": FORMAT_VERSION,
        "config": config_to_dict(config),
        "model": {name: tensor.detach().cpu() for name, tensor in model_state.items()},
        "step": int(step),
        "extra": extra,
    }
    atomic_write(path, lambda tmp: torch.save(payload, tmp), fsync=True)
    return Path(path)


def export_compact(
    path: str | Path,
    *,
    config: ModelConfig,
    model_state: dict[str, torch.Tensor],
    step: int,
    dtype: torch.dtype = torch.float16,
    metadata: dict[str, str] | None = None,
) -> Path:
    """Write a model-only safetensors file (float16 by default) with the config in its metadata."""
    from safetensors.torch import save_file

    tensors = {
        name: (t.detach().cpu().to(dtype) if t.is_floating_point() else t.detach().cpu()).contiguous()
        for name, t in model_state.items()
    }
    meta = {"format": str(FORMAT_VERSION), "config": json.dumps(config_to_dict(config)), "step": str(step)}
    meta.update(metadata or {})
    atomic_write(path, lambda tmp: save_file(tensors, str(tmp), metadata=meta), fsync=True)
    return Path(path)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a training checkpoint (``.pt``) or a compact export (``.safetensors``) without running code."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    if path.suffix == ".safetensors":
        return _load_safetensors(path, map_location)
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise CheckpointError(
            f"{path}: refused to load (it holds more than tensors and plain data: {first})"
        ) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError) as error:
        raise CheckpointError(
            f"{path}: not a readable checkpoint ({type(error).__name__}: {error})"
        ) from None
    from b23d.reference_import import checkpoint_from_reference, is_reference_payload

    if is_reference_payload(payload):  # a 2D3D-MATR file: BL, converted in memory
        return checkpoint_from_reference(path, payload)
    if not isinstance(payload, dict) or "model" not in payload or "config" not in payload:
        raise CheckpointError(f"{path}: not a b23d checkpoint (no model state / config)")
    return Checkpoint(
        path=path,
        config=_parse_config(path, payload["config"]),
        model_state=payload["model"],
        step=int(payload.get("step", 0)),
        extra=payload.get("extra", {}),
    )


def _load_safetensors(path: Path, map_location) -> Checkpoint:
    from safetensors import SafetensorError
    from safetensors.torch import load_file, safe_open

    try:
        with safe_open(str(path), framework="pt") as handle:
            meta = handle.metadata() or {}
        state = load_file(str(path), device=str(map_location))
    except (SafetensorError, OSError, ValueError) as error:
        raise CheckpointError(f"{path}: not a readable safetensors checkpoint ({error})") from None
    if "config" not in meta:
        raise CheckpointError(f"{path}: safetensors file has no b23d config in its metadata")
    try:
        config_dict = json.loads(meta["config"])
    except json.JSONDecodeError as error:
        raise CheckpointError(f"{path}: config metadata is not JSON ({error})") from None
    return Checkpoint(
        path, _parse_config(path, config_dict), state, int(meta.get("step", 0)), {"metadata": meta}
    )


def _parse_config(path: Path, config_dict: Any) -> ModelConfig:
    try:
        return config_from_dict(config_dict)
    except (TypeError, ValueError, KeyError) as error:
        raise CheckpointError(f"{path}: config in the checkpoint is not valid ({error})") from None


def check_compatible(checkpoint: Checkpoint, config: ModelConfig) -> None:
    """Raise :class:`CheckpointError` naming every config field where the checkpoint differs."""
    differences = config_diff(checkpoint.config, config)
    if differences:
        raise CheckpointError(
            f"{checkpoint.path}: made for another configuration; differs in " + "; ".join(differences)
        )


def load_model_state(model: torch.nn.Module, checkpoint: Checkpoint) -> None:
    """Load weights (casting compact float16 exports back to the model's dtypes), strictly."""
    own = model.state_dict()
    state = {
        name: tensor.to(own[name].dtype) if name in own and tensor.is_floating_point() else tensor
        for name, tensor in checkpoint.model_state.items()
    }
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} tensors (e.g. {missing[0]})")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} tensors (e.g. {unexpected[0]})")
        raise CheckpointError(f"{checkpoint.path}: weights do not fit the model: " + ", ".join(parts))


def model_from_checkpoint(
    path: str | Path, device: str | torch.device = "cpu", overrides: dict[str, Any] | None = None
):
    """Build the model a checkpoint was made for and load its weights; returns ``(model, checkpoint)``.

    ``overrides`` (``section__field=value``) change inference settings such as matching thresholds;
    the returned checkpoint's config is the one the model runs with.
    """
    from dataclasses import replace

    from b23d.config import replace_fields
    from b23d.model.b23dnet import B23DNet

    checkpoint = load_checkpoint(path, map_location="cpu")
    if overrides:
        updates = {key.replace("__", "."): value for key, value in overrides.items()}
        checkpoint = replace(checkpoint, config=replace_fields(checkpoint.config, updates))
    model = B23DNet(checkpoint.config)
    load_model_state(model, checkpoint)
    return model.to(device).eval(), checkpoint


def file_digest(path: str | Path, length: int | None = None) -> str:
    """Hex SHA-256 of a file's content (optionally its first ``length`` digits): the cache key of
    everything computed from a checkpoint."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:length]
