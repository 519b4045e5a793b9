"""Command-line options shared by the ``b23d`` commands and the viewers, and config dataclasses filled
from parsed arguments: each option is defined once, and no command copies its arguments field by field."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any, TypeVar

T = TypeVar("T")


def add_device_argument(parser: argparse.ArgumentParser, default: str = "auto") -> None:
    """``--device``: ``auto`` (CUDA when available, see :func:`b23d.device.pick_device`), cpu, cuda[:N]."""
    parser.add_argument("--device", default=default, help="auto | cpu | cuda | cuda:N")


def add_override_argument(parser: argparse.ArgumentParser, what: str) -> None:
    """``--override SECTION__FIELD=VALUE`` (repeatable; parse with :func:`b23d.config.parse_overrides`)."""
    parser.add_argument(
        "--override",
        action="append",
        default=[],
        metavar="SECTION__FIELD=VALUE",
        help=f"{what} (JSON values)",
    )


def from_args(cls: type[T], args: argparse.Namespace, **values: Any) -> T:
    """``cls(...)`` with every field that ``args`` has an attribute of the same name for, then ``values``
    (which win); fields found in neither keep their defaults."""
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"from_args: {cls!r} is not a dataclass")
    fields = {
        f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if f.init and hasattr(args, f.name)
    }
    return cls(**(fields | values))


__all__ = ["add_device_argument", "add_override_argument", "from_args"]
