"""The base of every output dataclass: ``.detach()``, ``.cpu()``, ``.to(device)`` on each tensor inside.

:func:`map_tensors` walks nested dataclasses, tuples, lists and dicts; :class:`TensorContainer` gives a
dataclass the three methods on top of it. The stage outputs (:mod:`b23d.model.outputs`,
:mod:`b23d.model.uhmm`, :mod:`b23d.model.amam`, ...) and the loss targets derive from it, so this module
sits below all of them and imports nothing of b23d.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from typing import TypeVar

import torch

T = TypeVar("T")


def map_tensors(obj: T, fn: Callable[[torch.Tensor], torch.Tensor]) -> T:
    """Apply ``fn`` to every tensor inside nested dataclasses, tuples, lists and dicts (copies them)."""
    if isinstance(obj, torch.Tensor):
        return fn(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        result = copy.copy(obj)
        for f in dataclasses.fields(obj):
            # object.__setattr__ also works on frozen dataclasses (the copy is ours).
            object.__setattr__(result, f.name, map_tensors(getattr(obj, f.name), fn))
        return result
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):  # NamedTuple
        return type(obj)(*(map_tensors(x, fn) for x in obj))
    if isinstance(obj, list | tuple):
        return type(obj)(map_tensors(x, fn) for x in obj)
    if isinstance(obj, dict):
        return {key: map_tensors(value, fn) for key, value in obj.items()}
    return obj


class TensorContainer:
    """``.detach()``, ``.cpu()`` and ``.to(device)`` for output dataclasses, applied recursively."""

    def detach(self: T) -> T:
        return map_tensors(self, torch.Tensor.detach)

    def cpu(self: T) -> T:
        return map_tensors(self, torch.Tensor.cpu)

    def to(self: T, device: torch.device | str) -> T:
        return map_tensors(self, lambda tensor: tensor.to(device))


__all__ = ["TensorContainer", "map_tensors"]
