"""``python -m viz atlas``: the failure atlas of one checkpoint, or of two compared.

Classified by :mod:`viz.analysis.atlas`, measured by :mod:`viz.analysis.atlas_measure`.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    pass

from viz.analysis.atlas import AtlasThresholds, build_atlas, format_atlas
from viz.analysis.atlas_measure import CheckpointMeasurements, MeasurementCache, default_cache_dir

# ----------------------------------------------------------------------------- command line

_DEFAULTS = AtlasThresholds()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint",
        required=True,
        nargs="+",
        type=Path,
        metavar="CK",
        help="one checkpoint (.pt or .safetensors), or two to compare (the transition goes first -> second)",
    )
    parser.add_argument(
        "--data", required=True, type=Path, metavar="ROOT", help="prepared data root (metadata/, data/)"
    )
    parser.add_argument("--split", default="test", metavar="NAME", help="split to classify (default test)")
    parser.add_argument("--out", type=Path, default=None, metavar="FILE", help="write the atlas as JSON")
    parser.add_argument(
        "--cache",
        type=Path,
        default=None,
        metavar="DIR",
        help="per-pair measurement cache (default ~/.cache/b23d/atlas)",
    )
    parser.add_argument("--no-cache", action="store_true", help="measure every pair, keep nothing")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, ... or auto")
    parser.add_argument("--limit", type=int, default=None, metavar="N", help="only the first N pairs")
    parser.add_argument(
        "--override",
        action="append",
        default=[],
        metavar="SECTION__FIELD=VALUE",
        help="change an inference setting, e.g. matching__fine_min_similarity=0 (JSON values)",
    )
    parser.add_argument(
        "--min-overlap-fraction",
        metavar="F",
        type=float,
        default=_DEFAULTS.min_overlap_fraction,
        help="no_overlap below this share of finest-grid image patches with a ground-truth partner "
        f"(default {_DEFAULTS.min_overlap_fraction})",
    )
    parser.add_argument(
        "--min-patch-inlier-ratio",
        metavar="F",
        type=float,
        default=_DEFAULTS.min_patch_inlier_ratio,
        help=f"coarse below this patch inlier ratio (default {_DEFAULTS.min_patch_inlier_ratio})",
    )
    parser.add_argument(
        "--min-inlier-ratio",
        metavar="F",
        type=float,
        default=_DEFAULTS.min_inlier_ratio,
        help=f"fine below this fine inlier ratio (default {_DEFAULTS.min_inlier_ratio})",
    )
    parser.add_argument(
        "--min-correct-matches",
        metavar="N",
        type=int,
        default=_DEFAULTS.min_correct_matches,
        help=f"fine below this many correct fine matches (default {_DEFAULTS.min_correct_matches})",
    )
    parser.add_argument("--no-progress", action="store_true")


def main(args: argparse.Namespace) -> int:
    from b23d.checkpoint import load_checkpoint
    from b23d.config import parse_overrides
    from b23d.data.dataset import metadata_path

    # Every input is checked before the first pair runs, so a mistake costs no time.
    thresholds = AtlasThresholds(
        min_overlap_fraction=args.min_overlap_fraction,
        min_patch_inlier_ratio=args.min_patch_inlier_ratio,
        min_inlier_ratio=args.min_inlier_ratio,
        min_correct_matches=args.min_correct_matches,
    )
    if len(args.checkpoint) > 2:
        raise ValueError(f"--checkpoint: give one or two checkpoints, got {len(args.checkpoint)}")
    for path in args.checkpoint:
        if not path.is_file():
            raise ValueError(f"--checkpoint: {path} not found")
        load_checkpoint(path)  # an unreadable one raises CheckpointError (a ValueError) with its one line
    if not (args.data / "metadata").is_dir():
        raise ValueError(f"--data: {args.data} is not a prepared root (no metadata/ folder)")
    try:
        metadata_path(args.data, args.split)
    except FileNotFoundError:
        folder = args.data / "metadata"
        known = sorted({p.name.removesuffix(".pkl").removesuffix("-full") for p in folder.glob("*.pkl")})
        raise ValueError(
            f"--split: no split {args.split!r} in {folder} (it has: {', '.join(known) or 'none'})"
        ) from None
    if args.limit is not None and args.limit <= 0:
        raise ValueError(f"--limit must be positive, got {args.limit}")
    if args.out is not None and args.out.is_dir():
        raise ValueError(f"--out: {args.out} is a folder; give a file name such as atlas.json")
    cache = None if args.no_cache else MeasurementCache(args.cache or default_cache_dir())

    def report(measured: CheckpointMeasurements) -> None:
        reused = len(measured.pairs) - measured.computed
        print(f"{measured.label}: {measured.computed} pairs measured, {reused} from the cache")

    atlas = build_atlas(
        args.checkpoint,
        args.data,
        args.split,
        thresholds,
        cache=cache,
        device=args.device,
        limit=args.limit,
        overrides=parse_overrides(args.override),
        progress=not args.no_progress,
        on_measured=report,
    )
    print(format_atlas(atlas))
    if args.out is not None:
        atlas.write(args.out)
        print(f"wrote {args.out}")
    return 0
