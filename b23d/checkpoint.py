"""Loading checkpoints without executing code or trusting their config, and building the model from them.

Training checkpoints (``.pt``) are read back with ``torch.load(..., weights_only=True)``, whose
unpickler refuses anything but tensors and plain containers, so a checkpoint from someone else cannot
run code; compact exports (``.safetensors``) hold tensors and JSON metadata only. A ``.pt`` that is a
2D3D-MATR checkpoint is handed to :mod:`b23d.reference_import`, one of the authors' released B2-3Dnet to
:mod:`b23d.released_import` (told apart by its own tensors, ``i0_conv.weight``); both convert it in
memory. The file format itself, :class:`Checkpoint`, :class:`CheckpointError` and the writers
(``save_checkpoint``, ``export_compact``) are :mod:`b23d.checkpoint_format`'s, below this module and the
importers, so they do not import each other. The loader's callers find ``Checkpoint`` and
``CheckpointError`` here too (what :func:`load_checkpoint` returns and raises).

A checkpoint's config decides how much memory the model and its inputs take, so it is checked before
anything is built from it (:func:`check_config_limits`, :func:`check_weights_fit`):

- every number is finite, every list at most :data:`MAX_LIST_LENGTH` long, every integer in
  ``[0, MAX_INT]``, and the fields that size allocations within :data:`CONFIG_LIMITS` (image sides,
  channel widths, point counts, block and head counts);
- the model the config describes is built on the meta device (shapes only, no storage), and every
  tensor's shape is compared with the file's. This needs no table of the architecture's shapes, so it
  follows the model code wherever it goes.

Every failure is one :class:`CheckpointError` line naming the file and the field or tensor.
"""

from __future__ import annotations

import json
import math
import pickle
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from b23d.checkpoint_format import Checkpoint, CheckpointError, archive_problem, error_line
from b23d.config import ModelConfig
from b23d.config import diff as config_diff
from b23d.config import from_dict as config_from_dict
from b23d.reference_import import checkpoint_from_reference, is_b23dnet_payload, is_reference_payload
from b23d.released_import import checkpoint_from_b23dnet
from b23d.state_shapes import expected_state_shapes

# Upper bounds on a checkpoint's config, by field name (the last component of the dotted path, so a
# field keeps its limit wherever the config moves it). Generous: several times what the paper's presets
# use (480 x 640 images, widths up to 1024, 30000 points, 6 transformer blocks, 4 heads).
CONFIG_LIMITS: dict[str, tuple[int, str]] = {
    "image_size": (2048, "pixels a side"),
    "max_points": (200_000, "points"),
    "channels": (4096, "channels"),
    "widths": (4096, "channels"),
    "hidden": (4096, "channels"),
    "init_channels": (4096, "channels"),
    "output_channels": (4096, "channels"),
    "in_channels": (64, "channels"),
    "num_blocks": (64, "blocks"),
    "num_stages": (16, "stages"),
    "heads": (64, "heads"),
    "norm_groups": (4096, "groups"),
    "kernel_size": (256, "kernel points"),
    "neighbor_limits": (1024, "neighbours"),
    "pe_frequencies": (64, "frequencies"),
    "ffn_ratio": (64, "x hidden"),
    "patch_size": (512, "pixels"),
    "num_scales": (8, "scales"),
    "variance_kernel": (63, "pixels"),
    "mean_kernel": (63, "pixels"),
    "node_max_points": (4096, "points"),
    "fine_num_correspondences": (100_000, "correspondences"),
}
MAX_INT = 1_000_000  # any other integer field (RANSAC iterations, top-k, ...)
MAX_LIST_LENGTH = 64  # any list field (stage widths, transformer blocks, ...)


# ------------------------------------------------------------------------------------------ loading
def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a training checkpoint (``.pt``) or a compact export (``.safetensors``) without running code.

    The config is parsed and checked against :data:`CONFIG_LIMITS`; :func:`check_weights_fit` also
    compares it with the tensors. Any problem is one :class:`CheckpointError` line.
    """
    checkpoint = _read_checkpoint(Path(path), map_location)
    refuse_non_finite(checkpoint.path, checkpoint.model_state)
    return checkpoint


def refuse_non_finite(path: str | Path, state: Mapping[str, torch.Tensor]) -> None:
    """CheckpointError naming the first floating-point tensor of ``state`` that holds NaN or infinity: a
    model with such weights computes garbage, and a viewer would show it as if it were a finding."""
    for name, tensor in state.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            bad = int((~torch.isfinite(tensor)).sum())
            raise CheckpointError(f"{path}: tensor {name!r} holds {bad} NaN or infinite values")


def _read_checkpoint(path: Path, map_location) -> Checkpoint:
    if path.is_dir():
        raise CheckpointError(f"{path}: is a folder, not a checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    if path.suffix == ".safetensors":
        return _load_safetensors(path, map_location)
    payload = _torch_load(path, map_location)
    if is_b23dnet_payload(payload):  # a released B2-3Dnet file: variant "released", converted in memory
        return checkpoint_from_b23dnet(path, payload)
    if is_reference_payload(payload):  # a 2D3D-MATR file: BL, converted in memory
        return checkpoint_from_reference(path, payload)
    if not isinstance(payload, dict) or "model" not in payload or "config" not in payload:
        raise CheckpointError(f"{path}: not a b23d checkpoint (no model state / config)")
    state = payload["model"]
    if not isinstance(state, Mapping) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
    ):
        raise CheckpointError(f"{path}: the model state is not a mapping of names to tensors")
    extra = payload.get("extra", {})
    if not isinstance(extra, dict):
        raise CheckpointError(f"{path}: 'extra' is a {type(extra).__name__}, not a dict")
    return Checkpoint(
        path=path,
        config=_parse_config(path, payload["config"]),
        model_state=dict(state),
        step=_parse_step(path, payload.get("step", 0)),
        extra=extra,
    )


def _torch_load(path: Path, map_location) -> Any:
    with open(path, "rb") as handle:
        head = handle.read(4)
    # torch.save writes a zip archive; torch < 1.6 a bare pickle (protocol >= 2 starts with 0x80).
    if head != b"PK\x03\x04" and not head.startswith(b"\x80"):
        raise CheckpointError(f"{path}: not a PyTorch checkpoint (neither a zip archive nor a pickle)")
    problem = archive_problem(path)
    if problem is not None:
        raise CheckpointError(f"{path}: {problem}")
    try:
        with warnings.catch_warnings():
            # torch's note that the pickle protocol is not its default is noise next to a one-line error.
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as error:
        # Never pass on torch's advice to retry with weights_only=False: that is what runs code.
        found = re.search(r"GLOBAL ([\w.]+)", str(error))
        if found:
            raise CheckpointError(
                f"{path}: refused: it holds more than tensors and plain data (it asks for {found[1]})"
            ) from None
        raise CheckpointError(f"{path}: not a readable checkpoint (corrupt pickle data)") from None
    except Exception as error:  # noqa: BLE001 - untrusted bytes: every parser failure is one line
        raise CheckpointError(f"{path}: not a readable checkpoint ({error_line(error)})") from None


def _load_safetensors(path: Path, map_location) -> Checkpoint:
    from safetensors.torch import load_file, safe_open

    try:
        with safe_open(str(path), framework="pt") as handle:
            meta = handle.metadata() or {}
        state = load_file(str(path), device=str(map_location))
    except Exception as error:  # noqa: BLE001 - untrusted bytes: every parser failure is one line
        reason = error_line(error)
        raise CheckpointError(f"{path}: not a readable safetensors checkpoint ({reason})") from None
    if "config" not in meta:
        raise CheckpointError(f"{path}: safetensors file has no b23d config in its metadata")
    try:
        config_dict = json.loads(meta["config"])
    except (json.JSONDecodeError, RecursionError) as error:
        raise CheckpointError(f"{path}: config metadata is not JSON ({error_line(error)})") from None
    config = _parse_config(path, config_dict)
    return Checkpoint(path, config, state, _parse_step(path, meta.get("step", 0)), {"metadata": meta})


def _parse_step(path: Path, value: Any) -> int:
    try:
        step = int(value)
    except (TypeError, ValueError, OverflowError):
        raise CheckpointError(f"{path}: step {value!r} is not an integer") from None
    if isinstance(value, float | bool) or not 0 <= step <= 10**12:
        raise CheckpointError(f"{path}: step {value!r} is not a count of steps")
    return step


def _parse_config(path: Path, config_dict: Any) -> ModelConfig:
    if not isinstance(config_dict, Mapping):
        raise CheckpointError(f"{path}: config is a {type(config_dict).__name__}, not a mapping")
    check_config_limits(config_dict, str(path))
    try:
        return config_from_dict(config_dict)
    except (TypeError, ValueError, KeyError, AttributeError, IndexError, ZeroDivisionError) as error:
        reason = error_line(error)
        raise CheckpointError(f"{path}: config in the checkpoint is not valid ({reason})") from None


def check_config_limits(config: Mapping[str, Any], source: str = "config") -> None:
    """Raise :class:`CheckpointError` naming the first field outside the documented limits.

    ``config`` is the nested dict a checkpoint stores; see :data:`CONFIG_LIMITS`, :data:`MAX_INT` and
    :data:`MAX_LIST_LENGTH`. Checked before the dict becomes a :class:`ModelConfig`, whose validation
    already computes from the sizes.
    """

    def visit(value: Any, dotted: str, depth: int) -> None:
        if depth > 8:
            raise CheckpointError(f"{source}: config field {dotted}: nested too deeply")
        if isinstance(value, Mapping):
            for key, item in value.items():
                if not (isinstance(key, str) and key.isidentifier()):
                    raise CheckpointError(
                        f"{source}: config field {dotted or '<root>'}: {str(key)[:40]!r} is not a field name"
                    )
                visit(item, f"{dotted}.{key}" if dotted else key, depth + 1)
            return
        if isinstance(value, list | tuple):
            if len(value) > MAX_LIST_LENGTH:
                raise CheckpointError(
                    f"{source}: config field {dotted} has {len(value)} entries (limit {MAX_LIST_LENGTH})"
                )
            for item in value:
                check_number(item, dotted)
            return
        check_number(value, dotted)

    def check_number(value: Any, dotted: str) -> None:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return  # strings, None, booleans: the config's own validation judges them
        if isinstance(value, float) and not math.isfinite(value):
            raise CheckpointError(f"{source}: config field {dotted} is {value}")
        if isinstance(value, int):
            limit, unit = CONFIG_LIMITS.get(dotted.rsplit(".", 1)[-1], (MAX_INT, ""))
            if not 0 <= value <= limit:
                bound = f"{limit} {unit}".strip()
                raise CheckpointError(f"{source}: config field {dotted} = {value} is outside [0, {bound}]")

    visit(config, "", 0)


def check_compatible(checkpoint: Checkpoint, config: ModelConfig) -> None:
    """Raise :class:`CheckpointError` naming every config field where the checkpoint differs."""
    differences = config_diff(checkpoint.config, config)
    if differences:
        raise CheckpointError(
            f"{checkpoint.path}: made for another configuration; differs in " + "; ".join(differences)
        )


def check_weights_fit(checkpoint: Checkpoint) -> None:
    """Raise :class:`CheckpointError` unless the tensors are exactly what the config's model holds."""
    try:
        expected = expected_state_shapes(checkpoint.config)
    except (ValueError, TypeError, RuntimeError, IndexError, KeyError, ZeroDivisionError) as error:
        raise CheckpointError(
            f"{checkpoint.path}: its config does not build a model ({error_line(error)})"
        ) from None
    _raise_on_mismatch(checkpoint.path, expected, checkpoint.model_state, "its config")


def _raise_on_mismatch(
    path: Path, expected: Mapping[str, tuple[int, ...]], state: Mapping[str, torch.Tensor], what: str
) -> None:
    missing = [name for name in expected if name not in state]
    unexpected = [name for name in state if name not in expected]
    wrong = [name for name in expected if name in state and tuple(state[name].shape) != expected[name]]
    if not (missing or unexpected or wrong):
        return
    parts = []
    if wrong:
        name = wrong[0]
        parts.append(
            f"{len(wrong)} of {len(expected)} tensors differ in shape (e.g. {name}: file "
            f"{tuple(state[name].shape)}, {what} {expected[name]})"
        )
    if missing:
        parts.append(f"missing {len(missing)} tensors (e.g. {missing[0]})")
    if unexpected:
        parts.append(f"unexpected {len(unexpected)} tensors (e.g. {unexpected[0]})")
    raise CheckpointError(f"{path}: weights do not fit {what}: " + "; ".join(parts))


def load_model_state(model: torch.nn.Module, checkpoint: Checkpoint) -> None:
    """Load weights (casting compact float16 exports back to the model's dtypes), strictly."""
    own = model.state_dict()
    _raise_on_mismatch(
        checkpoint.path, {k: tuple(v.shape) for k, v in own.items()}, checkpoint.model_state, "the model"
    )
    state = {
        name: tensor.to(own[name].dtype) if tensor.is_floating_point() else tensor
        for name, tensor in checkpoint.model_state.items()
    }
    model.load_state_dict(state)


def model_from_checkpoint(
    path: str | Path, device: str | torch.device = "cpu", overrides: dict[str, Any] | None = None
):
    """Build the model a checkpoint was made for and load its weights; returns ``(model, checkpoint)``.

    The config is checked against the limits and the tensors first (:func:`check_weights_fit`), so a
    file whose config asks for a huge model fails in one line before anything is allocated.
    ``overrides`` (``section__field=value``) change inference settings such as matching thresholds;
    the returned checkpoint's config is the one the model runs with.
    """
    from dataclasses import replace

    from b23d.config import replace_fields
    from b23d.model.b23dnet import B23DNet

    checkpoint = load_checkpoint(path, map_location="cpu")
    if overrides:
        updates = {key.replace("__", "."): value for key, value in overrides.items()}
        nested: dict[str, Any] = {}
        for dotted, value in updates.items():
            *sections, leaf = dotted.split(".")
            target = nested
            for section in sections:
                target = target.setdefault(section, {})
            target[leaf] = value
        check_config_limits(nested, "--override")
        checkpoint = replace(checkpoint, config=replace_fields(checkpoint.config, updates))
    check_weights_fit(checkpoint)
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
