"""Loading the weights the viewers show, and naming them so recordings list clearly."""

from __future__ import annotations

from pathlib import Path

import torch

from b23d.checkpoint import Checkpoint, file_digest, model_from_checkpoint
from b23d.model.b23dnet import B23DNet


def pick_device(name: str = "auto") -> torch.device:
    """``auto``: the first CUDA device when there is one, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def load_model(path: str | Path, device: torch.device | str = "cpu") -> tuple[B23DNet, Checkpoint]:
    """The network a checkpoint (``.pt`` or ``.safetensors``) describes, with its weights, in eval mode."""
    return model_from_checkpoint(path, device)


def checkpoint_label(path: str | Path, step: int) -> str:
    """ "<run> step N": the run folder for ``<run>/checkpoints/step-*.pt``, else the file's stem."""
    path = Path(path)
    run = path.parent.parent.name if path.parent.name == "checkpoints" else path.stem
    return f"{run} step {step}"


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes (what the gap and app caches are keyed by)."""
    return file_digest(path)


__all__ = ["checkpoint_label", "file_sha256", "load_model", "pick_device"]
