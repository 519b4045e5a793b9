"""``b23d prepare``: raw RGB-D sequences -> the image / fragment pairs 2D3D-MATR and B2-3Dnet read.

Per sequence, consecutive groups of ``frames_per_fragment`` (25) frames are formed (a trailing
incomplete group is dropped). Each group gives

- one fragment: its frames fused and voxel-downsampled (:func:`b23d.data.fragments.fuse_fragment`),
  expressed in the camera frame of the group's first usable frame, saved as float32 (N, 3) ``.npy``;
- one image: the usable frame nearest the group's middle (frame 12 of 0-24), colour and depth copied
  (hard-linked when possible) into the prepared root.

Every image is paired with every fragment of its own sequence (or those within ``pair_radius`` groups)
and the pair is kept when its overlap (:func:`b23d.data.fragments.fragment_overlap`) reaches
``min_overlap`` (0.5 for 7-Scenes, 0.3 for RGB-D Scenes V2, as in the paper).

Output (see docs/DATA.md)::

    <out>/data/<scene>/camera-intrinsics.txt               3x3 text
    <out>/data/<scene>[/<seq>]/color_GGG.png, depth_GGG.png  depth: uint16 millimetres, 0 = invalid
    <out>/data/<scene>[/<seq>]/cloud_GGG.npy                float32 (N, 3)
    <out>/metadata/{trainval,train,val,test-full}.pkl      7-Scenes
    <out>/metadata/{train,val,test}.pkl                    RGB-D Scenes V2

A run replaces the data set at ``<out>`` as a whole or not at all. It writes everything into a staging
folder ``<out>/.prepare-<generation>/`` (``data/``, ``metadata/`` and their manifests, see
:mod:`b23d.data.manifest`), flushes it to disk, marks it ``COMMITTED`` and only then moves the old
``data/`` and ``metadata/`` aside and the new ones in, metadata last, and deletes the old ones. A run
that fails or is killed before the mark leaves the old data set untouched (its staging folder is
removed at once, or by the next run after a kill); one killed during the few renames after the mark is
completed by the next run, and :class:`~b23d.data.PairDataset` refuses the root until then. Two runs
into one ``<out>`` at once are refused (a lock on the folder). The staging folder needs the disk space
of the new clouds while the old ones still exist; colour and depth are hard links when possible.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import os
import shutil
import sys
import time
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from b23d.data.fragments import fragment_overlap, fuse_fragment
from b23d.data.manifest import (
    COMMITTED_FILE,
    GENERATION_FILE,
    MANIFEST_FILE,
    STAGING_PREFIX,
    MetadataError,
    interrupted_commit,
    read_generation,
    write_manifests,
)
from b23d.data.raw import rgbdv2, sevenscenes
from b23d.data.raw.common import BadFrameError, RawFrame, RawSequence
from b23d.data.safe_pickle import safe_dump_pickle
from b23d.geometry import invert_transform

DATASETS = ("7scenes", "rgbdv2")
DEFAULT_MIN_OVERLAP = {"7scenes": 0.5, "rgbdv2": 0.3}
SPLIT_FILES = {
    "7scenes": {"trainval": "trainval.pkl", "train": "train.pkl", "val": "val.pkl", "test": "test-full.pkl"},
    "rgbdv2": {"train": "train.pkl", "val": "val.pkl", "test": "test.pkl"},
}
PREPARED_DEPTH_SCALE = 1000.0  # prepared depth PNGs are millimetres, what the reference reads


@dataclass(frozen=True)
class PrepareConfig:
    """What ``b23d prepare`` does; ``None`` fields take the dataset's default."""

    dataset: str  # "7scenes" | "rgbdv2"
    raw: Path
    out: Path
    frames_per_fragment: int = 25
    min_overlap: float | None = None  # 0.5 (7scenes) / 0.3 (rgbdv2)
    voxel_size: float = 0.025  # metres
    depth_scale: float | None = None  # raw units per metre; None: 1000 (7scenes) / best fit (rgbdv2)
    overlap_tolerance: float = 0.0375  # metres, 2D3D-MATR's ground-truth matching radius
    overlap_relative_tolerance: float = 0.03  # of the pixel's depth, for Kinect's d^2 quantisation
    max_depth: float = 6.0  # metres, where the reference cuts depth
    pixel_stride: int = 2
    pair_radius: int | None = None  # pair images with fragments at most this many groups away
    min_points: int = 500  # fragments with fewer points are skipped
    progress: bool = True

    def resolved(self) -> PrepareConfig:
        """Validated copy with defaults filled in; raises ValueError naming the argument."""
        if self.dataset not in DATASETS:
            raise ValueError(
                f"--dataset: unknown dataset {self.dataset!r}; choose one of {', '.join(DATASETS)}"
            )
        if not Path(self.raw).is_dir():
            raise FileNotFoundError(f"--raw: {self.raw} is not a folder")
        for name, minimum in (("frames_per_fragment", 1), ("pixel_stride", 1), ("min_points", 1)):
            if int(getattr(self, name)) < minimum:
                raise ValueError(f"--{name.replace('_', '-')}: must be >= {minimum}")
        if self.pair_radius is not None and self.pair_radius < 0:
            raise ValueError("--pair-radius: must be >= 0")
        for name in ("voxel_size", "overlap_tolerance", "max_depth"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"--{name.replace('_', '-')}: must be positive")
        if not 0.0 <= float(self.overlap_relative_tolerance) < 1.0:
            raise ValueError("--overlap-relative-tolerance: must be in [0, 1)")
        if self.depth_scale is not None and not float(self.depth_scale) > 0:
            raise ValueError("--depth-scale: must be a positive number of raw units per metre")
        min_overlap = (
            DEFAULT_MIN_OVERLAP[self.dataset] if self.min_overlap is None else float(self.min_overlap)
        )
        if not 0.0 <= min_overlap <= 1.0:
            raise ValueError(f"--min-overlap: must be in [0, 1], got {min_overlap}")
        if Path(self.out).resolve() == Path(self.raw).resolve():
            raise ValueError("--out: must differ from --raw")
        return replace(self, raw=Path(self.raw), out=Path(self.out), min_overlap=min_overlap)


@dataclass(frozen=True)
class PrepareSummary:
    """What a prepare run wrote. ``pairs[split][scene]`` counts pairs under the split's name (train,
    val, test; plus trainval for 7-Scenes)."""

    out: Path
    dataset: str
    depth_scale: float
    pairs: dict[str, dict[str, int]]
    fragments: int  # written, each with its image
    skipped_frames: int
    skipped_fragments: int
    seconds: float
    warnings: tuple[str, ...] = field(default=(), repr=False)

    def total(self, split: str) -> int:
        return sum(self.pairs.get(split, {}).values())

    @property
    def seconds_per_fragment(self) -> float:
        return self.seconds / max(self.fragments, 1)

    def table(self) -> str:
        """Pairs per scene (rows) and split (columns), with totals."""
        splits = list(SPLIT_FILES[self.dataset])
        scenes = sorted({scene for counts in self.pairs.values() for scene in counts})
        width = max([len("scene"), len("total")] + [len(s) for s in scenes])
        lines = [f"{'scene':<{width}}" + "".join(f"{s:>10}" for s in splits)]
        for scene in scenes:
            lines.append(f"{scene:<{width}}" + "".join(f"{self.pairs[s].get(scene, 0):>10}" for s in splits))
        lines.append(f"{'total':<{width}}" + "".join(f"{self.total(s):>10}" for s in splits))
        lines.append(
            f"{self.fragments} fragments (one image each), {self.skipped_frames} frames and "
            f"{self.skipped_fragments} fragments skipped, depth scale {self.depth_scale:g}, "
            f"{self.seconds:.1f} s ({self.seconds_per_fragment:.2f} s/fragment)"
        )
        return "\n".join(lines)


@dataclass
class _Group:
    """One group's fragment and image, kept in memory while its sequence is paired."""

    number: int
    cloud_file: str
    points: np.ndarray  # (N, 3) float32, fragment frame
    fragment_to_world: np.ndarray  # (4, 4)
    image_file: str
    depth_file: str
    image_depth: np.ndarray  # (H, W) metres
    image_to_world: np.ndarray  # (4, 4)


@dataclass(frozen=True)
class _Job:
    sequence: RawSequence
    splits: tuple[str, ...]  # output splits its pairs go to
    folder: str  # prepared folder relative to data/


class _Log:
    """Warnings (printed above the progress bar, kept for the summary) and skip counters."""

    def __init__(self) -> None:
        self.warnings: list[str] = []
        self.skipped_frames = 0
        self.skipped_fragments = 0

    def warn(self, message: str) -> None:
        from tqdm import tqdm

        self.warnings.append(message)
        tqdm.write(f"warning: {message}", file=sys.stderr)


class _Writer:
    """Writes the prepared files into the staging folder (atomic as a whole, so plain writes); carries
    the log and the progress bar."""

    def __init__(self, staging: Path, log: _Log, progress_bar) -> None:
        self.data = staging / "data"
        self.log = log
        self.bar = progress_bar

    def path(self, relative: str) -> Path:
        path = self.data / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def save_npy(self, relative: str, array: np.ndarray) -> None:
        np.save(self.path(relative), array, allow_pickle=False)

    def save_text(self, relative: str, text: str) -> None:
        self.path(relative).write_text(text, encoding="utf-8")

    def link_or_copy(self, source: Path, relative: str) -> None:
        target = self.path(relative)
        try:
            os.link(source, target)
        except OSError:  # other file system, or links not allowed
            shutil.copyfile(source, target)

    def save_depth(self, frame: RawFrame, relative: str, depth_scale: float) -> None:
        if depth_scale == PREPARED_DEPTH_SCALE:
            self.link_or_copy(frame.depth_path, relative)
            return
        millimetres = np.clip(np.round(frame.depth * PREPARED_DEPTH_SCALE), 0, 65535).astype(np.uint16)
        ok, png = cv2.imencode(".png", millimetres)
        if not ok:
            raise OSError(f"{relative}: could not encode the depth PNG")
        self.path(relative).write_bytes(png.tobytes())


def _jobs(config: PrepareConfig, depth_scale: float) -> list[_Job]:
    jobs = []
    if config.dataset == "7scenes":
        for scene in sevenscenes.list_scenes(config.raw):
            splits = sevenscenes.read_splits(config.raw / scene)
            membership: dict[str, tuple[str, ...]] = {}
            for name in splits["train"]:
                membership[name] = ("train", "trainval")
            for name in splits["val"]:
                membership[name] = ("val", "trainval")
            for name in splits["test"]:
                membership[name] = ("test",)
            for name, member_of in sorted(membership.items()):
                sequence = sevenscenes.read_sequence(config.raw, scene, name, depth_scale)
                jobs.append(_Job(sequence, member_of, f"{scene}/{name}"))
    else:
        for scene in rgbdv2.list_scenes(config.raw):
            split = rgbdv2.official_split(scene)
            jobs.append(_Job(rgbdv2.read_sequence(config.raw, scene, depth_scale), (split,), scene))
    return jobs


def _resolve_depth_scale(config: PrepareConfig, warn) -> float:
    """7-Scenes: millimetres. RGB-D Scenes V2: the given scale (warned about when another candidate fits
    the scene cloud clearly better) or, when none is given, the best-fitting candidate."""
    if config.dataset == "7scenes":
        return sevenscenes.DEPTH_SCALE if config.depth_scale is None else float(config.depth_scale)
    scenes = [
        s
        for s in rgbdv2.list_scenes(config.raw)
        if (config.raw / "pc" / f"{rgbdv2.scene_number(s):02d}.ply").is_file()
    ]
    fallback = rgbdv2.DEFAULT_DEPTH_SCALE if config.depth_scale is None else float(config.depth_scale)
    if not scenes:
        warn(f"{config.raw / 'pc'}: no scene cloud to check the depth scale against; using {fallback:g}")
        return fallback
    candidates = tuple(sorted(set(rgbdv2.CANDIDATE_DEPTH_SCALES) | {fallback}))
    check = rgbdv2.check_depth_scale(config.raw, scenes[0], candidates)
    if config.depth_scale is None:
        return check.best
    if check.fits_worse(fallback):
        warn(
            f"--depth-scale {fallback:g} fits the scene cloud worse than {check.best:g} ({check.describe()})"
        )
    return fallback


def _load_group(sequence: RawSequence, refs, writer: _Writer) -> list[RawFrame]:
    frames = []
    for ref in refs:
        try:
            frames.append(sequence.load(ref, with_color=False))  # colour is linked, not decoded
        except BadFrameError as error:
            writer.log.skipped_frames += 1
            writer.log.warn(f"skipped frame: {error}")
    return frames


def _prepare_sequence(
    job: _Job, config: PrepareConfig, writer: _Writer
) -> tuple[int, list[tuple[str, dict]]]:
    """Write the sequence's fragments and images; return their count and the (split, entry) pairs."""
    sequence = job.sequence
    size = config.frames_per_fragment
    intrinsics = sequence.intrinsics.matrix
    groups: list[_Group] = []
    for number in range(len(sequence.frames) // size):
        refs = sequence.frames[number * size : (number + 1) * size]
        frames = _load_group(sequence, refs, writer)
        writer.bar.update(1)
        if not frames:
            writer.log.skipped_fragments += 1
            writer.log.warn(f"skipped fragment {job.folder} group {number}: no usable frame")
            continue
        points = fuse_fragment(
            [f.depth for f in frames],
            [f.camera_to_world for f in frames],
            intrinsics,
            frames[0].camera_to_world,
            config.voxel_size,
            config.max_depth,
            config.pixel_stride,
        )
        if len(points) < config.min_points:
            writer.log.skipped_fragments += 1
            writer.log.warn(
                f"skipped fragment {job.folder} group {number} (frames from {refs[0].depth_path.name}): "
                f"{len(points)} points < --min-points {config.min_points}"
            )
            continue
        middle = refs[size // 2].index
        image = min(frames, key=lambda f: abs(f.index - middle))
        stem = f"{job.folder}/{{}}_{number:03d}"
        group = _Group(
            number=number,
            cloud_file=stem.format("cloud") + ".npy",
            points=points,
            fragment_to_world=frames[0].camera_to_world,
            image_file=stem.format("color") + ".png",
            depth_file=stem.format("depth") + ".png",
            image_depth=image.depth,
            image_to_world=image.camera_to_world,
        )
        writer.save_npy(group.cloud_file, points)
        writer.link_or_copy(image.color_path, group.image_file)
        writer.save_depth(image, group.depth_file, sequence.depth_scale)
        groups.append(group)

    pairs = []
    for image in groups:
        world_to_image = invert_transform(image.image_to_world)
        for fragment in groups:
            if config.pair_radius is not None and abs(image.number - fragment.number) > config.pair_radius:
                continue
            cloud_to_image = world_to_image @ fragment.fragment_to_world
            overlap = fragment_overlap(
                fragment.points,
                cloud_to_image,
                image.image_depth,
                intrinsics,
                config.overlap_tolerance,
                config.max_depth,
                config.overlap_relative_tolerance,
            )
            if overlap < config.min_overlap:
                continue
            entry = {
                "scene_name": sequence.scene,
                "image_file": image.image_file,
                "depth_file": image.depth_file,
                "cloud_file": fragment.cloud_file,
                "overlap": overlap,
                "cloud_to_image": cloud_to_image,
            }
            pairs.extend((split, entry) for split in job.splits)
    return len(groups), pairs


def prepare_dataset(config: PrepareConfig) -> PrepareSummary:
    """Run the whole preparation (see the module docstring); returns what was written."""
    from threadpoolctl import threadpool_limits

    # The only matrix products are (N, 3) x (3, 3): threaded BLAS gains nothing there and stalls
    # badly when the cores are busy (measured 20x slower on a loaded 2-core machine).
    with threadpool_limits(limits=1, user_api="blas"):
        return _prepare(config)


def _prepare(config: PrepareConfig) -> PrepareSummary:
    config = config.resolved()
    out = config.out
    out.mkdir(parents=True, exist_ok=True)
    with _locked(out):
        _recover(out)
        _check_replaceable(out)
        generation = uuid.uuid4().hex[:16]
        staging = out / f"{STAGING_PREFIX}{generation}"
        staging.mkdir()
        try:
            summary = _write_generation(config, staging)
            write_manifests(staging / "metadata", staging / "data", generation, _description(config, summary))
            os.sync()  # everything staged is on disk before the mark says it is complete
            (staging / COMMITTED_FILE).write_text(generation + "\n")
            _fsync_dir(staging)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        _finish_commit(out, staging)
    return summary


def _write_generation(config: PrepareConfig, staging: Path) -> PrepareSummary:
    """Write the whole data set (data/ and metadata/) into ``staging``."""
    from tqdm import tqdm

    start = time.perf_counter()
    log = _Log()
    depth_scale = _resolve_depth_scale(config, log.warn)
    jobs = _jobs(config, depth_scale)
    total = sum(len(job.sequence.frames) // config.frames_per_fragment for job in jobs)
    lists: dict[str, list[dict]] = {split: [] for split in SPLIT_FILES[config.dataset]}
    written_intrinsics: dict[str, np.ndarray] = {}
    fragments = 0
    (staging / "data").mkdir()
    with tqdm(
        total=total, unit="fragment", desc="prepare", disable=not config.progress, file=sys.stderr
    ) as bar:
        writer = _Writer(staging, log, bar)
        for job in jobs:
            scene = job.sequence.scene
            matrix = job.sequence.intrinsics.matrix
            if scene not in written_intrinsics:
                writer.save_text(f"{scene}/camera-intrinsics.txt", _matrix_text(matrix))
                written_intrinsics[scene] = matrix
            elif not np.allclose(written_intrinsics[scene], matrix):
                raise ValueError(f"{config.raw / scene}: sequences of one scene have different intrinsics")
            written, pairs = _prepare_sequence(job, config, writer)
            fragments += written
            for split, entry in pairs:
                lists[split].append(entry)
    metadata = staging / "metadata"
    for split, name in SPLIT_FILES[config.dataset].items():
        safe_dump_pickle(lists[split], metadata / name)
    counts: dict[str, dict[str, int]] = {}
    for split, entries in lists.items():
        per_scene = counts.setdefault(split, {})
        for entry in entries:
            per_scene[entry["scene_name"]] = per_scene.get(entry["scene_name"], 0) + 1
    return PrepareSummary(
        out=config.out,
        dataset=config.dataset,
        depth_scale=depth_scale,
        pairs=counts,
        fragments=fragments,
        skipped_frames=log.skipped_frames,
        skipped_fragments=log.skipped_fragments,
        seconds=time.perf_counter() - start,
        warnings=tuple(log.warnings),
    )


def _description(config: PrepareConfig, summary: PrepareSummary) -> dict:
    settings = {
        name: (str(value) if isinstance(value, Path) else value)
        for name, value in vars(config).items()
        if name not in ("progress", "out")
    }
    return {"dataset": config.dataset, "depth_scale": summary.depth_scale, "settings": settings}


@contextlib.contextmanager
def _locked(out: Path):
    """Hold an exclusive lock on the ``out`` folder itself (no lock file to leave behind)."""
    fd = os.open(out, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise OSError(f"--out: another b23d prepare is writing to {out}") from None
        yield
    finally:
        os.close(fd)  # releases the lock


def _recover(out: Path) -> None:
    """Complete a run that was stopped while moving its result in; delete killed runs' staging."""
    committed = interrupted_commit(out)
    if committed is not None:
        _finish_commit(out, committed)
        print(f"prepare: completed the interrupted run {committed.name} in {out}", file=sys.stderr)
    for staging in out.glob(f"{STAGING_PREFIX}*"):
        shutil.rmtree(staging, ignore_errors=True)


def _check_replaceable(out: Path) -> None:
    """Refuse to replace ``data/`` or ``metadata/`` unless b23d prepare wrote them: its own data sets are
    recognised by the generation id it writes into both (``metadata/manifest.json`` and
    ``data/generation.json``, :mod:`b23d.data.manifest`), not by what the folders look like."""
    present = [out / name for name in ("data", "metadata") if (out / name).exists()]
    if not present:
        return
    for folder in present:
        if not folder.is_dir():
            raise ValueError(f"--out: {folder} exists and is not a folder")
    try:
        manifest = read_generation(out / "metadata" / MANIFEST_FILE)
        data = read_generation(out / "data" / GENERATION_FILE)
    except (MetadataError, OSError):
        manifest = data = None
    if manifest is None or manifest != data:
        listed = " and ".join(str(folder) for folder in present)
        raise ValueError(
            f"--out: {listed} not written by b23d prepare (no matching generation id in metadata/"
            f"{MANIFEST_FILE} and data/{GENERATION_FILE}); remove them yourself or choose another --out"
        )


def _finish_commit(out: Path, staging: Path) -> None:
    """Move a COMMITTED staging folder's data/ and metadata/ into ``out``; idempotent, so a run killed
    half-way through is completed by calling it again.

    The old metadata leaves first and the new metadata arrives last: at every moment ``out`` holds
    either the old data set, or the new one, or pair lists nowhere (refused, never mixed)."""
    old = staging / "old"
    old.mkdir(exist_ok=True)
    for name in ("metadata", "data"):
        if (staging / name).exists() and (out / name).exists():
            os.replace(out / name, old / name)
    for name in ("data", "metadata"):
        if (staging / name).exists():
            os.replace(staging / name, out / name)
    _fsync_dir(out)
    shutil.rmtree(staging)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _matrix_text(matrix: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v:.10g}" for v in row) for row in matrix) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, choices=DATASETS, help="raw layout of --raw")
    parser.add_argument("--raw", required=True, type=Path, metavar="DIR", help="raw download or synth output")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="prepared root to write")
    parser.add_argument(
        "--frames-per-fragment", type=int, default=25, metavar="N", help="depth frames per fragment (25)"
    )
    parser.add_argument(
        "--min-overlap",
        type=float,
        default=None,
        metavar="F",
        help="keep pairs with overlap >= F (0.5 / 0.3)",
    )
    parser.add_argument(
        "--voxel-size", type=float, default=0.025, metavar="M", help="fragment voxel, m (0.025)"
    )
    parser.add_argument(
        "--depth-scale",
        type=float,
        default=None,
        metavar="X",
        help="raw depth units per metre (default: 1000 for 7scenes, best fit to pc/XX.ply for rgbdv2)",
    )
    parser.add_argument(
        "--overlap-tolerance", type=float, default=0.0375, metavar="M", help="overlap test, m (0.0375)"
    )
    parser.add_argument(
        "--overlap-relative-tolerance",
        type=float,
        default=0.03,
        metavar="F",
        help="overlap test: fraction of the depth, when larger (0.03)",
    )
    parser.add_argument(
        "--pair-radius", type=int, default=None, metavar="N", help="pair groups at most N apart (default all)"
    )
    parser.add_argument(
        "--min-points", type=int, default=500, metavar="N", help="skip smaller fragments (500)"
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def main(args: argparse.Namespace) -> int:
    config = PrepareConfig(
        dataset=args.dataset,
        raw=args.raw,
        out=args.out,
        frames_per_fragment=args.frames_per_fragment,
        min_overlap=args.min_overlap,
        voxel_size=args.voxel_size,
        depth_scale=args.depth_scale,
        overlap_tolerance=args.overlap_tolerance,
        overlap_relative_tolerance=args.overlap_relative_tolerance,
        pair_radius=args.pair_radius,
        min_points=args.min_points,
        progress=not args.no_progress,
    )
    from b23d.fileio import terminate_as_interrupt

    with terminate_as_interrupt():  # a kill cleans its staging folder up as Ctrl-C does
        summary = prepare_dataset(config)
    print(summary.table())
    return 0
