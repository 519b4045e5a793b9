"""A prepared pair written out as a user has one: photo PNG, scan PLY, intrinsics, depth PNG, pose text."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np


def write_ply(path: Path, points: np.ndarray) -> Path:
    """(N, 3) points as a PLY (or any suffix open3d writes: .pcd, .xyz, .pts)."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if not o3d.io.write_point_cloud(str(path), cloud):
        raise OSError(f"{path}: open3d could not write the cloud")
    return path


def write_user_files(root: Path, split: str, index: int, folder: Path) -> dict[str, Path]:
    """Pair ``index`` of ``split`` of the prepared ``root`` as files in ``folder``: ``image``, ``cloud``,
    ``intrinsics`` (3x3 text), ``depth`` and ``gt`` (the 4x4 cloud -> camera ground truth)."""
    from b23d.data import PairDataset

    dataset = PairDataset(root, split)
    entry = dataset.entries[index]
    data = Path(root) / "data"
    folder.mkdir(parents=True, exist_ok=True)
    files = {
        "image": Path(shutil.copy(data / entry["image_file"], folder / "photo.png")),
        "depth": Path(shutil.copy(data / entry["depth_file"], folder / "depth.png")),
        "cloud": write_ply(folder / "scan.ply", np.load(data / entry["cloud_file"])),
        "intrinsics": folder / "K.txt",
        "gt": folder / "gt.txt",
    }
    np.savetxt(files["intrinsics"], dataset.intrinsics(entry["scene_name"]))
    np.savetxt(files["gt"], np.asarray(entry["cloud_to_image"], dtype=np.float64))
    return files
