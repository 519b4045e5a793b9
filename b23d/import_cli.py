"""``b23d import``: convert a 2D3D-MATR or a released B2-3Dnet checkpoint into a B2-3Dnet safetensors file.

``--from 2d3dmatr`` (:mod:`b23d.reference_import`): BL, or another ablation whose added modules keep their
initialisation. ``--from b23dnet`` (:mod:`b23d.released_import`): the released code's whole model, as
variant "released" of the preset's ``full``. Both read the file without running code, check every tensor,
write float32 and write nothing when anything fails (one error line).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from b23d.checkpoint_format import export_compact
from b23d.config import get_config, parse_overrides
from b23d.reference_import import (
    PRESET_DATASETS,
    ImportedModel,
    calibrate_on,
    check_preset_fits_file,
    dataset_of,
    import_reference,
)
from b23d.released_import import dropped_line, import_released, released_config

FORMATS = {"2d3dmatr": "2D3D-MATR", "b23dnet": "B2-3Dnet (released code)"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--from",
        dest="source_format",
        choices=sorted(FORMATS),
        required=True,
        help="format of the input checkpoint: 2d3dmatr, or b23dnet (the authors' released B2-3Dnet code)",
    )
    parser.add_argument(
        "checkpoint", type=Path, help="the .pth (e.g. 2d3dmatr-7scenes.pth, b23d-7scenes.pth)"
    )
    parser.add_argument(
        "--preset",
        required=True,
        choices=sorted(PRESET_DATASETS),
        help="paper preset of the file's data set (its matching settings)",
    )
    parser.add_argument("--out", type=Path, required=True, help="output .safetensors")
    parser.add_argument(
        "--ablation",
        default=None,
        help="2d3dmatr: BL (2D3D-MATR itself, the default) or a B2-3Dnet ablation; b23dnet: full only",
    )
    parser.add_argument(
        "--calibrate-on",
        type=Path,
        metavar="PREPARED_ROOT",
        help="calibrate the neighbour limits on this prepared data (else the preset's)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="2d3dmatr: initialisation of the modules BL lacks"
    )
    parser.add_argument(
        "--override",
        action="append",
        default=[],
        metavar="SECTION__FIELD=VALUE",
        help="change a preset field, e.g. for a checkpoint of other widths (repeatable)",
    )


def main(args: argparse.Namespace) -> int:
    if args.out.suffix != ".safetensors":
        raise ValueError(f"--out {args.out}: expected a .safetensors path")
    released = args.source_format == "b23dnet"
    ablation = args.ablation or ("full" if released else "BL")
    if released and ablation != "full":
        raise ValueError(f"--ablation {ablation}: a released B2-3Dnet file holds the whole model: full only")
    check_preset_fits_file(args.checkpoint, args.preset)
    overrides = parse_overrides(args.override)
    limits = None
    if args.calibrate_on is not None:
        config = (
            released_config(args.preset, overrides)
            if released
            else get_config(args.preset, ablation, **overrides)
        )
        limits = calibrate_on(args.calibrate_on, config)
        print(f"neighbour limits calibrated on {args.calibrate_on}: {limits}", file=sys.stderr)
    dropped: list[str] = []
    if released:
        imported, dropped = import_released(
            args.checkpoint, args.preset, neighbor_limits=limits, overrides=overrides
        )
    else:
        imported = import_reference(
            args.checkpoint,
            args.preset,
            ablation=ablation,
            neighbor_limits=limits,
            overrides=overrides,
            seed=args.seed,
        )
    if dataset_of(args.checkpoint) is None:
        print(
            f"{args.checkpoint}: the file name does not say its data set; using {args.preset}'s matching "
            "settings as given",
            file=sys.stderr,
        )
    _write(args, imported)
    line = dropped_line(args.checkpoint, dropped)
    if line:
        print(line, file=sys.stderr)
    return 0


def _write(args: argparse.Namespace, imported: ImportedModel) -> None:
    from b23d.checkpoint import refuse_non_finite

    refuse_non_finite(args.checkpoint, imported.model_state)  # nothing is written for NaN / inf weights
    step = int(imported.metadata.get("total_steps", 0) or 0)
    meta = {
        "source": f"{args.source_format}:{args.checkpoint.name}",
        "source_metadata": repr(imported.metadata),
    }
    export_compact(
        args.out,
        config=imported.config,
        model_state=imported.model_state,
        step=step,
        dtype=torch.float32,
        metadata=meta,
    )
    config = imported.config
    print(
        f"wrote {args.out}: {len(imported.model_state)} tensors ({config.name}, ablation {config.ablation}, "
        f"variant {config.variant}, neighbour limits {config.point_backbone.neighbor_limits})"
    )


__all__ = ["FORMATS", "add_arguments", "main"]
