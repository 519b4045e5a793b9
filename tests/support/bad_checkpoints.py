"""``b23d import`` as the importers' tests run it (tests/test_import_*.py): the golden fixtures' widths as
``--override`` arguments, the bad checkpoint files they feed, and the one error line they expect."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import torch

from b23d.cli import main as cli

# The golden fixtures' reduced widths (both fixtures share them), as `b23d import --override` arguments.
GOLDEN_OVERRIDES = [
    "image_size=[240,320]",
    "uhmm__patch_size=10",
    "image_backbone__base_channels=16",
    "image_backbone__output_channels=16",
    "point_backbone__init_channels=32",
    "point_backbone__widths=[64,128,256,512]",
    "point_backbone__output_channels=16",
    "point_backbone__max_points=8000",
    "point_backbone__neighbor_limits=[6,23,41,35]",
    "transformer__hidden=64",
]


def run_import(
    folder: Path, source_format: str, source: Path, *extra: str, preset: str, keep: bool = False
) -> tuple[int, Path]:
    """``b23d import --from source_format source --preset preset`` at the golden widths, into
    ``folder/out.safetensors``; unless ``keep``, asserts that a failure wrote nothing."""
    out = folder / "out.safetensors"
    args = ["import", "--from", source_format, str(source), "--preset", preset, "--out", str(out)]
    code = cli([*args, *extra, *(f"--override={o}" for o in GOLDEN_OVERRIDES)])
    if not keep:
        assert code == 0 or not out.exists(), "nothing may be written on failure"
    return code, out


class RunsCode:
    """Unpickling it would run a command that leaves ``ran-code`` in the working folder."""

    def __reduce__(self):
        return (os.system, ("touch ran-code",))


def save_state(path: Path, state: dict[str, torch.Tensor]) -> Path:
    """``state`` in the vision3d checkpoint layout."""
    torch.save({"metadata": {"epoch": 0}, "model": state}, path)
    return path


def truncated_copy(data: bytes, folder: Path) -> Path:
    """The first half of a checkpoint's bytes, as ``truncated.pth``."""
    path = folder / "truncated.pth"
    path.write_bytes(data[: len(data) // 2])
    return path


def code_running_pickle(folder: Path) -> Path:
    """``evil.pth``: a plain pickle whose loading would run code (:class:`RunsCode`)."""
    path = folder / "evil.pth"
    with open(path, "wb") as handle:
        pickle.dump({"model": RunsCode()}, handle)
    return path


def one_error_line(capsys) -> str:
    """The single line a failed command wrote to stderr."""
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]
