"""The checkpoint file: what it holds (:class:`Checkpoint`), its one-line error, and how it is written.

Training checkpoints are ``torch.save`` of plain containers and tensors (model, optimiser, scheduler and
RNG states, the config, the step); compact exports for sharing are safetensors files in float16 with the
config as JSON metadata. Both are written atomically (:func:`b23d.fileio.atomic_write` with fsync), so a
failed write leaves the earlier files intact.

Reading, checking and building a model from a file is :mod:`b23d.checkpoint`'s; it and
:mod:`b23d.reference_import` (2D3D-MATR files, converted into a :class:`Checkpoint`) both build on this
module, which is why it stands apart: the loader can dispatch to the importer without either importing
the other back. Imports only :mod:`b23d.config` and :mod:`b23d.fileio`.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from b23d.config import ModelConfig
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

    @property
    def is_compact(self) -> bool:
        """A weights-only export (no optimiser, scheduler or RNG state to resume from)."""
        return "optimizer" not in self.extra


def save_checkpoint(
    path: str | Path,
    *,
    config: ModelConfig,
    model_state: dict[str, torch.Tensor],
    step: int,
    **extra: Any,
) -> Path:
    """Write a training checkpoint atomically; a failed write (full disk) leaves the old files alone."""
    payload = {
        "format": FORMAT_VERSION,
        "config": config_to_dict(config),
        "model": {name: tensor.detach().cpu() for name, tensor in model_state.items()},
        "step": int(step),
        "extra": extra,
    }

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            sink = _ErrorKeepingFile(handle)
            try:
                torch.save(payload, sink)
            except RuntimeError:
                # torch's zip writer reports a failed write as "unexpected pos"; say the OS's reason.
                if sink.error is not None:
                    raise sink.error from None
                raise

    _write_or_explain(path, write)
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
    _write_or_explain(path, lambda tmp: save_file(tensors, str(tmp), metadata=meta))
    return Path(path)


class _ErrorKeepingFile(io.RawIOBase):
    """A writable file that remembers the first OSError of its writes (ENOSPC, EIO, ...)."""

    def __init__(self, handle: io.BufferedWriter) -> None:
        super().__init__()
        self._handle = handle
        self.error: OSError | None = None

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:
        try:
            return self._handle.write(data)
        except OSError as error:
            self.error = self.error or error
            raise

    def flush(self) -> None:
        self._handle.flush()


def _write_or_explain(path: str | Path, write) -> None:
    """``atomic_write`` with fsync; a failure is one OSError line (the temp file is already gone)."""
    try:
        atomic_write(path, write, fsync=True)
    except OSError as error:
        failure = OSError(
            f"{path}: checkpoint not written ({error.strerror or error}); earlier files are intact"
        )
        failure.errno = error.errno
        raise failure from None
    except RuntimeError as error:  # torch's writer, when the OS error did not come through
        first = error_line(error)
        raise OSError(f"{path}: checkpoint not written ({first}); earlier files are intact") from None


def archive_problem(path: str | Path) -> str | None:
    """Why a ``torch.save`` zip archive must not be handed to ``torch.load``, or None.

    ``torch.save`` stores every member uncompressed, so a real checkpoint takes on disk what it takes in
    memory. A deflate-compressed member can inflate far beyond the file (a 2 MB file made 2.2 GB of
    memory before any check could run): refused from the zip directory alone, before anything is read.
    A bare pickle (torch < 1.6) or a file that is no zip returns None: the loaders judge those.
    """
    try:
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
    except (zipfile.BadZipFile, OSError, ValueError):
        return None
    for member in members:
        if member.compress_type != zipfile.ZIP_STORED:
            return (
                f"member {member.filename} is compressed ({member.file_size} bytes from "
                f"{member.compress_size}); torch.save never compresses: refused before loading"
            )
    claimed = sum(member.file_size for member in members)
    if claimed > Path(path).stat().st_size:
        return f"its members claim {claimed} bytes, more than the file holds: refused before loading"
    return None


def error_line(error: BaseException) -> str:
    """The first line of an error that is worth showing (torch's weights_only advice left out), at most
    200 characters: what every :class:`CheckpointError` says of its cause."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    line = next((x for x in lines if "weights_only" not in x), type(error).__name__)
    return line if len(line) <= 200 else line[:197] + "..."


__all__ = [
    "archive_problem",
    "FORMAT_VERSION",
    "Checkpoint",
    "CheckpointError",
    "error_line",
    "export_compact",
    "save_checkpoint",
]
