"""Loading the weights the viewers show, and naming them so recordings list clearly."""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch

from b23d.checkpoint import Checkpoint, load_checkpoint, load_model_state
from b23d.model.b23dnet import B23DNet


def pick_device(name: str = "auto") -> torch.device:
    """``auto``: the first CUDA device when there is one, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def load_model(path: str | Path, device: torch.device | str = "cpu") -> tuple[B23DNet, Checkpoint]:
    """The network a checkpoint (``.pt`` or ``.safetensors``) describes, with its weights, in eval mode."""
    checkpoint = load_checkpoint(path)
    model = B23DNet(checkpoint.config)
    load_model_state(model, checkpoint)
    return model.to(device).eval(), checkpoint


def checkpoint_label(path: str | Path, step: int) -> str:
    """ "<run> step N": the run folder for ``<run>/checkpoints/step-*.pt``, else the file's stem."""
    path = Path(path)
    run = path.parent.parent.name if path.parent.name == "checkpoints" else path.stem
    return f"{run} step {step}"


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes (what the gap cache is keyed by)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


__all__ = ["checkpoint_label", "file_sha256", "load_model", "pick_device"]
