"""Name -> shape of every tensor a config's model holds, from a model built on the meta device.

Shapes and dtypes only, no storage: a config asking for a 40000-wide transformer costs nothing here. Used
to check a checkpoint against its config (:mod:`b23d.checkpoint`) and to map an imported file's tensors
(:mod:`b23d.released_import`) without building the model for real. Imports the model lazily.
"""

from __future__ import annotations

import torch

from b23d.config import ModelConfig


class _SkipMetaRandomInit(torch.overrides.TorchFunctionMode):
    """Random in-place initialisation of a meta tensor is a no-op (it has no values): without this,
    ``normal_`` on the meta device imports torch._dynamo for its decomposition, ~6 s at every load.
    Modes are thread-local, so the app's other threads are untouched."""

    _OPS = frozenset({"normal_", "uniform_"})

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if getattr(func, "__name__", None) in self._OPS:  # Tensor.normal_ or nn.init.normal_(tensor=...)
            tensor = args[0] if args else kwargs.get("tensor")
            if isinstance(tensor, torch.Tensor) and tensor.is_meta:
                return tensor
        return func(*args, **kwargs)


def expected_state_shapes(config: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Name -> shape of every tensor in the state dict of the model ``config`` describes.

    The model is built on the ``meta`` device (shapes and dtypes, no storage), so a config asking for a
    40000-wide transformer costs nothing here. Should the model code ever do something the meta device
    cannot (read a value back to Python), it is built for real: the limits bound what that costs.
    """
    from b23d.model.b23dnet import B23DNet

    try:
        with torch.device("meta"), _SkipMetaRandomInit():
            return {name: tuple(t.shape) for name, t in B23DNet(config).state_dict().items()}
    except (RuntimeError, NotImplementedError, TypeError):
        return {name: tuple(t.shape) for name, t in B23DNet(config).state_dict().items()}


__all__ = ["expected_state_shapes"]
