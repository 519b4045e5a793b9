"""What the viewers add to :mod:`b23d.checkpoint`: a model and the digest of the very bytes it came from,
and the label recordings and the app list a checkpoint by.

Loading a model is :func:`b23d.checkpoint.model_from_checkpoint`, a file's SHA-256
:func:`b23d.checkpoint.file_digest`; only what the viewers' caches and labels need beyond those is here.
"""

from __future__ import annotations

import dataclasses
import hashlib
import tempfile
from pathlib import Path

import torch

from b23d.checkpoint import Checkpoint, CheckpointError, model_from_checkpoint
from b23d.model.b23dnet import B23DNet


def load_model_snapshot(
    path: str | Path, device: torch.device | str = "cpu"
) -> tuple[B23DNet, Checkpoint, str]:
    """:func:`b23d.checkpoint.model_from_checkpoint` from one read of the file, and the SHA-256 of exactly
    those bytes.

    The bytes are read once, hashed, and the model is built from a private copy of them, so a file
    replaced meanwhile can never pair one content's digest with another content's weights: whatever
    is cached under the digest was computed from those bytes. Errors name ``path``.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    data = path.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    with tempfile.TemporaryDirectory(prefix="b23d-checkpoint-") as folder:
        snapshot = Path(folder) / path.name
        snapshot.write_bytes(data)
        del data
        try:
            model, checkpoint = model_from_checkpoint(snapshot, device)
        except CheckpointError as error:
            raise CheckpointError(str(error).replace(str(snapshot), str(path))) from None
    return model, dataclasses.replace(checkpoint, path=path), digest


def checkpoint_label(path: str | Path, step: int) -> str:
    """ "<run> step N": the run folder for ``<run>/checkpoints/step-*.pt``, else the file's stem."""
    path = Path(path)
    run = path.parent.parent.name if path.parent.name == "checkpoints" else path.stem
    return f"{run} step {step}"


__all__ = ["checkpoint_label", "load_model_snapshot"]
