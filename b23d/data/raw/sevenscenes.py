"""Reader for the Microsoft 7-Scenes download (and generated data in its layout).

Layout: ``<root>/<scene>/seq-XX/frame-XXXXXX.{color.png,depth.png,pose.txt}``; 640x480, depth uint16
millimetres with 65535 = no measurement, pose a 4x4 camera-to-world text matrix. ``<scene>/TrainSplit.txt``
and ``TestSplit.txt`` list ``sequence1``-style names (= ``seq-01``). The depth camera's intrinsics
(f = 585, c = (320, 240)) are used for colour too, as the reference does (the two cameras are not
registered to each other in the download).

Splits (:func:`read_splits`): ``test`` = TestSplit; ``val`` = the non-standard ``ValSplit.txt`` when the
scene has one (our generator writes it), otherwise the last TrainSplit sequence of every scene with at
least two train sequences (none for a scene with one); ``train`` = TrainSplit minus ``val``;
``trainval`` = ``train`` + ``val``.
"""

from __future__ import annotations

import re
from pathlib import Path

from b23d.data.raw.common import CameraIntrinsics, FrameRef, RawSequence, load_intrinsics

DEFAULT_INTRINSICS = CameraIntrinsics(width=640, height=480, fx=585.0, fy=585.0, cx=320.0, cy=240.0)
DEPTH_SCALE = 1000.0  # millimetres
INVALID_DEPTH = 65535

_SEQUENCE = re.compile(r"^\s*sequence\s*(\d+)\s*$", re.IGNORECASE)
_FRAME = re.compile(r"^frame-(\d+)\.(?:color\.png|depth\.png|pose\.txt)$")


def sequence_dir_name(split_entry: str, source: Path) -> str:
    """``sequence1`` -> ``seq-01``; ``source`` names the split file in the error."""
    match = _SEQUENCE.match(split_entry)
    if match is None:
        raise ValueError(f"{source}: expected lines like 'sequence1', got {split_entry!r}")
    return f"seq-{int(match.group(1)):02d}"


def read_split_file(path: Path) -> list[str]:
    """Sequence folder names listed in a ``*Split.txt`` (blank lines ignored)."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: split file not found")
    return [sequence_dir_name(line, path) for line in path.read_text().splitlines() if line.strip()]


def read_splits(scene_dir: Path) -> dict[str, list[str]]:
    """``{"train", "val", "trainval", "test"}`` -> sequence folder names, by the rules in the module doc."""
    scene_dir = Path(scene_dir)
    train_all = read_split_file(scene_dir / "TrainSplit.txt")
    test = read_split_file(scene_dir / "TestSplit.txt")
    val_file = scene_dir / "ValSplit.txt"
    if val_file.is_file():
        val = read_split_file(val_file)
    else:
        val = train_all[-1:] if len(train_all) >= 2 else []
    train = [name for name in train_all if name not in val]
    overlap = set(test) & set(train_all + val)
    if overlap:
        raise ValueError(f"{scene_dir}: sequences {sorted(overlap)} are listed both for test and train/val")
    return {"train": train, "val": val, "trainval": train + val, "test": test}


def list_scenes(root: Path) -> list[str]:
    """Scene folders of a 7-Scenes root (those holding a TrainSplit.txt or TestSplit.txt), sorted."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: raw 7-Scenes folder not found")
    scenes = sorted(
        path.name
        for path in root.iterdir()
        if path.is_dir() and ((path / "TrainSplit.txt").is_file() or (path / "TestSplit.txt").is_file())
    )
    if not scenes:
        raise ValueError(f"{root}: no 7-Scenes scene folder (with TrainSplit.txt / TestSplit.txt) found")
    return scenes


def read_sequence(root: Path, scene: str, sequence: str, depth_scale: float = DEPTH_SCALE) -> RawSequence:
    """List the frames of ``<root>/<scene>/<sequence>`` in frame-number order.

    A frame is listed when any of its three files exists; a missing one surfaces on load.
    """
    scene_dir = Path(root) / scene
    seq_dir = scene_dir / sequence
    if not seq_dir.is_dir():
        raise FileNotFoundError(f"{seq_dir}: sequence folder not found (is its seq-XX.zip unpacked?)")
    numbered = {(int(m.group(1)), m.group(1)) for path in seq_dir.iterdir() if (m := _FRAME.match(path.name))}
    if not numbered:
        raise ValueError(f"{seq_dir}: no frame-XXXXXX.{{color.png,depth.png,pose.txt}} files")
    frames = tuple(
        FrameRef(
            index=number,
            color_path=seq_dir / f"frame-{digits}.color.png",
            depth_path=seq_dir / f"frame-{digits}.depth.png",
            pose_file=seq_dir / f"frame-{digits}.pose.txt",
        )
        for number, digits in sorted(numbered)
    )
    return RawSequence(
        dataset="7scenes",
        scene=scene,
        name=sequence,
        intrinsics=load_intrinsics(scene_dir, DEFAULT_INTRINSICS),
        depth_scale=depth_scale,
        frames=frames,
        invalid_depth=INVALID_DEPTH,
    )
