"""A user's own pairs on the viewers' command lines: ``--image --cloud --intrinsics [--depth] [--gt]``.

``app.py`` and ``python -m viz record`` take the same flags as ``b23d register``, repeated for several
pairs: a pair's flags go together, and a flag already given for the current pair starts the next one::

    --image a.jpg --cloud a.ply --intrinsics K.txt  --image b.jpg --cloud b.ply --intrinsics K.txt --gt b.txt

or ``--pairs LIST``: a text file with one pair a line, ``IMAGE CLOUD INTRINSICS [DEPTH] [GT]``
(whitespace-separated, shell-style quotes for paths with spaces, ``-`` for a missing DEPTH, ``#``
comments; relative paths are relative to the list's folder). Formats are those of
:mod:`b23d.data.user_pair`; the depth needs the ground-truth pose (correctness compares the two).

:func:`check_user_pair` reads each file once before anything starts, so that a typo is one line at
launch rather than an error in the browser; what depends on the model (enough points for its patches)
is checked when the pair is read for it (:meth:`UserPairFiles.read`).
"""

from __future__ import annotations

import argparse
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from b23d.config import ModelConfig
    from b23d.data.user_pair import UserPair

PAIR_FLAGS = ("image", "cloud", "intrinsics", "depth", "gt")
REQUIRED = ("image", "cloud", "intrinsics")
_DEST = "user_pair_flags"  # the namespace attribute the flags' action appends (flag, value) to
NO_FILE = "-"  # a list file's placeholder for an absent DEPTH


@dataclass(frozen=True)
class UserPairFiles:
    """The files of one user pair; ``depth`` / ``gt`` None when unknown."""

    image: Path
    cloud: Path
    intrinsics: Path
    depth: Path | None = None
    gt: Path | None = None

    def __post_init__(self) -> None:
        if self.depth is not None and self.gt is None:
            raise ValueError(
                f"--depth {self.depth}: needs --gt too (correctness compares the matches with the "
                "ground-truth pose)"
            )

    @property
    def files(self) -> dict[str, Path]:
        """The given files by flag name."""
        return {name: getattr(self, name) for name in PAIR_FLAGS if getattr(self, name) is not None}

    @property
    def label(self) -> str:
        """ "photo.jpg + scan.ply (ground-truth pose)": how the app's pair selector lists it."""
        known = (
            "ground truth"
            if self.depth is not None
            else "ground-truth pose"
            if self.gt
            else "no ground truth"
        )
        return f"{self.image.name} + {self.cloud.name} ({known})"

    def read(self, config: ModelConfig, seed: int = 0) -> UserPair:
        """:func:`b23d.data.user_pair.read_user_pair` for a model built with ``config``."""
        from b23d.data.user_pair import read_user_pair

        return read_user_pair(
            self.image, self.cloud, self.intrinsics, config, depth=self.depth, gt=self.gt, seed=seed
        )


class _PairFlag(argparse.Action):
    """Appends (flag name, path) in command-line order; :func:`user_pairs_from_args` groups them."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        flags = list(getattr(namespace, _DEST, None) or [])
        flags.append((self.dest, Path(values)))
        setattr(namespace, _DEST, flags)


def add_user_pair_arguments(parser: argparse.ArgumentParser) -> None:
    """``--image --cloud --intrinsics [--depth] [--gt]`` (repeatable) and ``--pairs LIST``."""
    group = parser.add_argument_group(
        "your own pairs",
        "repeat the flags for several pairs (a flag given again starts the next pair), or give --pairs",
    )
    helps = {
        "image": "the photo (any format OpenCV reads)",
        "cloud": "the scan: .ply, .pcd, .xyz, .pts or .npy, in metres",
        "intrinsics": "3x3 text matrix, JSON with fx/fy/cx/cy, or a COLMAP 'PINHOLE W H fx fy cx cy' line",
        "depth": "depth PNG in mm, the image's size (needs --gt): match correctness, IR, FMR, PIR",
        "gt": "4x4 text ground-truth cloud -> camera pose: its frustum, RMSE, RRE, RTE",
    }
    for name in PAIR_FLAGS:
        group.add_argument(f"--{name}", action=_PairFlag, metavar="FILE", help=helps[name])
    group.add_argument(
        "--pairs",
        type=Path,
        metavar="LIST",
        help="text file, one pair a line: IMAGE CLOUD INTRINSICS [DEPTH|-] [GT] (paths relative to it)",
    )
    parser.set_defaults(**{_DEST: [], "pairs": None})


def user_pairs_from_args(args: argparse.Namespace) -> list[UserPairFiles]:
    """The pairs the flags and ``--pairs`` name, in order (flags first); ValueError in one line."""
    pairs = _group(getattr(args, _DEST, None) or [])
    if getattr(args, "pairs", None) is not None:
        pairs += read_pair_list(args.pairs)
    return pairs


def _group(flags: list[tuple[str, Path]]) -> list[UserPairFiles]:
    groups: list[dict[str, Path]] = []
    for name, path in flags:
        if not groups or name in groups[-1]:
            groups.append({})
        groups[-1][name] = path
    pairs = []
    for number, group in enumerate(groups, start=1):
        missing = [f"--{name}" for name in REQUIRED if name not in group]
        if missing:
            given = " ".join(f"--{name} {path}" for name, path in group.items())
            raise ValueError(f"pair {number} ({given}): lacks {' and '.join(missing)}")
        pairs.append(UserPairFiles(**group))
    return pairs


def read_pair_list(path: Path) -> list[UserPairFiles]:
    """The pairs of a ``--pairs`` list file (format: the module docstring); ValueError naming the line."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"--pairs {path}: not found" if not path.exists() else f"--pairs {path}: not a file"
        )
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"--pairs {path}: not a text file") from None
    pairs = []
    for number, line in enumerate(text.splitlines(), start=1):
        try:
            fields = shlex.split(line, comments=True)
        except ValueError as error:
            raise ValueError(f"{path}:{number}: {error}") from None
        if not fields:
            continue
        if not 3 <= len(fields) <= 5:
            raise ValueError(
                f"{path}:{number}: expected IMAGE CLOUD INTRINSICS [DEPTH|-] [GT], got {len(fields)} fields"
            )
        files = {
            name: None if value == NO_FILE and name == "depth" else _relative(path.parent, value)
            for name, value in zip(PAIR_FLAGS, fields, strict=False)
        }
        try:
            pairs.append(UserPairFiles(**files))
        except ValueError as error:
            raise ValueError(f"{path}:{number}: {error}") from None
    if not pairs:
        raise ValueError(f"--pairs {path}: lists no pair")
    return pairs


def _relative(folder: Path, value: str) -> Path:
    resolved = Path(value).expanduser()
    return resolved if resolved.is_absolute() else folder / resolved


def check_user_pair(pair: UserPairFiles) -> list[str]:
    """Read every file of ``pair`` once, as :func:`b23d.data.user_pair.read_user_pair` will
    (:func:`~b23d.data.user_pair.read_user_files`): a missing, unreadable or inconsistent file raises one
    line naming it. Returns the notes on what reading will do to the files (a conversion, dropped NaN /
    inf points); nothing else is kept."""
    from b23d.data.user_pair import read_user_files

    files = read_user_files(pair.image, pair.cloud, pair.intrinsics, depth=pair.depth, gt=pair.gt)
    notes = []
    if files.conversion:
        notes.append(f"{pair.image}: {files.conversion}")
    if files.dropped:
        notes.append(
            f"{pair.cloud}: {files.dropped} of {files.dropped + len(files.points)} points with NaN or "
            "infinite coordinates will be dropped"
        )
    return notes


__all__ = [
    "NO_FILE",
    "PAIR_FLAGS",
    "UserPairFiles",
    "add_user_pair_arguments",
    "check_user_pair",
    "read_pair_list",
    "user_pairs_from_args",
]
