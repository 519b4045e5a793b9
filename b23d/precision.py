"""Numeric precision of a run: fp32, or bf16 autocast where the hardware computes bf16 natively.

``resolve_precision(name, device)`` turns ``--precision {fp32,bf16,auto}`` into a :class:`Precision`;
``precision.autocast()`` is the context the forward pass runs in. ``auto`` picks bf16 on a CPU with AMX
(a bf16 matmul there runs several times faster than fp32) and on a GPU with native bf16; elsewhere fp32.
Asking for ``bf16`` where the device cannot compute it natively gives fp32 and one line saying so: bf16
emulated on AVX2 is slower than fp32, not faster.

What autocast changes (CPU and CUDA alike): matmuls, linear layers, convolutions and
``scaled_dot_product_attention`` run in bf16 (with fp32 accumulation); reductions, norms, softmax on fp32
input and element-wise ops keep their input's dtype, so they stay fp32 until a bf16 op feeds them. The
places where bf16 would change results, not just round them, keep fp32 explicitly: distances built from
``|a|^2 + |b|^2 - 2ab`` (KPConv's neighbour offsets, the point-to-node partition) and the losses
(:mod:`b23d.losses` casts its inputs to fp32 and disables autocast).
"""

from __future__ import annotations

import contextlib
import functools
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

PRECISIONS = ("fp32", "bf16", "auto")


@dataclass(frozen=True)
class Precision:
    """A resolved precision: what runs, on which device type, and why."""

    name: str  # "fp32" or "bf16": what actually runs
    device_type: str  # "cpu", "cuda", ...: the autocast device type
    requested: str  # what was asked for: "fp32", "bf16" or "auto"
    reason: str  # one line: why this precision (hardware found, or why bf16 was refused)

    @property
    def dtype(self) -> torch.dtype:
        """The compute dtype of autocast-eligible ops."""
        return torch.bfloat16 if self.name == "bf16" else torch.float32

    @property
    def enabled(self) -> bool:
        return self.name == "bf16"

    def autocast(self) -> contextlib.AbstractContextManager:
        """The context a forward pass runs in (a no-op for fp32)."""
        if not self.enabled:
            return contextlib.nullcontext()
        return torch.autocast(self.device_type, dtype=torch.bfloat16)

    def prepare(self, model: torch.nn.Module) -> torch.nn.Module:
        """Put ``model`` in the memory format this precision runs fastest in, in place.

        bf16: convolution weights channels_last (NHWC), so that oneDNN's AMX kernels need no layout
        conversion: the synth-small image backbone's forward ran 3.3x faster than in fp32 with it, 1.4x
        without it (benchmarks/bench_model.py). fp32 is left alone (channels_last gained nothing there).
        """
        if self.enabled:
            model.to(memory_format=torch.channels_last)
        return model

    def describe(self) -> str:
        return f"precision {self.name} ({self.reason})"


@functools.cache
def _cpu_flags() -> frozenset[str]:
    """The CPU feature flags of /proc/cpuinfo (empty where there is none, e.g. macOS)."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.partition(":")[2].split())
    return frozenset()


def bf16_support(device: torch.device | str) -> tuple[bool, bool, str]:
    """(native bf16 arithmetic, bf16 faster than fp32, a one-line description) for ``device``.

    CPU: native means the ``avx512_bf16`` or ``amx_bf16`` flags (oneDNN's bf16 kernels), faster means
    AMX tiles (``amx_bf16``). Without /proc/cpuinfo, oneDNN's own check decides native and nothing is
    assumed faster. CUDA: ``torch.cuda.is_bf16_supported`` without emulation, for both.
    """
    device = torch.device(device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            return False, False, "CUDA is not available"
        with torch.cuda.device(device):
            native = torch.cuda.is_bf16_supported(including_emulation=False)
            name = torch.cuda.get_device_name()
        return native, native, f"{name} {'has' if native else 'lacks'} native bf16"
    if device.type != "cpu":
        return False, False, f"no bf16 detection for device type {device.type!r}"
    flags = _cpu_flags()
    if flags:
        amx, avx512 = "amx_bf16" in flags, "avx512_bf16" in flags
        found = [name for name, present in (("AMX-BF16", amx), ("AVX512-BF16", avx512)) if present]
        text = f"CPU with {' and '.join(found)}" if found else "CPU without AMX-BF16 or AVX512-BF16"
        return amx or avx512, amx, text
    native = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return native, False, f"CPU {'with' if native else 'without'} oneDNN bf16 (no /proc/cpuinfo)"


def _stderr(line: str) -> None:
    print(line, file=sys.stderr)


def resolve_precision(
    name: str, device: torch.device | str, *, report: Callable[[str], None] | None = _stderr
) -> Precision:
    """``fp32`` / ``bf16`` / ``auto`` on ``device`` -> the :class:`Precision` that runs.

    ``bf16`` on hardware without native bf16 falls back to fp32 and calls ``report`` with one line saying
    so (stderr by default; None to stay silent). An unknown name raises ValueError.
    """
    if name not in PRECISIONS:
        raise ValueError(f"--precision {name!r}: expected one of {', '.join(PRECISIONS)}")
    device_type = torch.device(device).type
    if name == "fp32":
        return Precision("fp32", device_type, name, "requested")
    native, fast, found = bf16_support(device)
    if name == "auto":
        chosen = "bf16" if fast else "fp32"
        return Precision(chosen, device_type, name, f"auto: {found}")
    if not native:
        if report is not None:
            report(f"--precision bf16: {found}, no native bf16 on {device}; running in fp32")
        return Precision("fp32", device_type, name, f"bf16 refused: {found}")
    return Precision("bf16", device_type, name, found)


def add_precision_argument(parser) -> None:
    """``--precision {fp32,bf16,auto}`` for a command's argparse parser."""
    parser.add_argument(
        "--precision",
        default="fp32",
        choices=PRECISIONS,
        help="fp32, bf16 autocast, or auto (bf16 on a CPU with AMX or a GPU with native bf16)",
    )


def full_precision(device: torch.device | str) -> contextlib.AbstractContextManager:
    """Autocast switched off for ``device``'s type while it is on: an fp32 island inside the model.

    A no-op where autocast is off or does not exist (the meta device), so model code can use it anywhere.
    """
    device_type = torch.device(device).type
    try:
        enabled = torch.is_autocast_enabled(device_type)
    except RuntimeError:  # a device type autocast does not know
        enabled = False
    return torch.autocast(device_type, enabled=False) if enabled else contextlib.nullcontext()


__all__ = [
    "PRECISIONS",
    "Precision",
    "add_precision_argument",
    "bf16_support",
    "full_precision",
    "resolve_precision",
]
