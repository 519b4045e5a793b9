"""Device selection, shared by every command that runs the model (train, eval, the viewers)."""

from __future__ import annotations

import torch


def pick_device(name: str = "auto", index: int = 0) -> torch.device:
    """``auto``: CUDA device ``index`` when CUDA is available, else the CPU; any other ``name``
    (``cpu``, ``cuda``, ``cuda:1``) as given. ValueError naming it when torch does not know it."""
    if name == "auto":
        return torch.device("cuda", index) if torch.cuda.is_available() else torch.device("cpu")
    try:
        return torch.device(name)
    except RuntimeError as error:
        raise ValueError(f"--device {name!r}: {error}") from None


__all__ = ["pick_device"]
