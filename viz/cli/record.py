"""``python -m viz record``: Rerun recordings (:mod:`viz.rerun.record`) from checkpoints or saved traces.

The pairs come from a prepared split (``--data --pair``) or are your own (``--image --cloud --intrinsics
[--depth] [--gt]``, repeatable, or ``--pairs LIST``: :mod:`viz.trace.user_inputs`); every file is read once
before the first recording is written, so a wrong one stops the command with one line and nothing written.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from b23d.options import add_device_argument
from viz.rerun.record import record_trace, recording_id, recording_name
from viz.trace.trace import Trace
from viz.trace.user_inputs import add_user_pair_arguments, check_user_pair, user_pairs_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint", nargs="+", type=Path, default=[], metavar="CK", help=".pt or .safetensors"
    )
    parser.add_argument("--data", type=Path, help="prepared data root (metadata/, data/)")
    parser.add_argument("--split", default="test")
    parser.add_argument(
        "--pair", nargs="+", type=int, default=[], metavar="I", help="pair indices in the split"
    )
    parser.add_argument(
        "--trace", nargs="+", type=Path, default=[], metavar="FILE", help="record saved traces instead"
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="FILE.rrd for one recording; a folder for several (default: ./recordings)",
    )
    parser.add_argument(
        "--save-traces", action="store_true", help="also write each trace (.npz) beside its recording"
    )
    add_device_argument(parser)
    add_user_pair_arguments(parser)


def main(args: argparse.Namespace) -> int:
    user_pairs = user_pairs_from_args(args)
    args.user_pairs = user_pairs
    if args.trace and (args.checkpoint or args.pair or user_pairs):
        raise ValueError(
            "--trace records saved traces: do not combine it with --checkpoint / --pair / --image"
        )
    if user_pairs and (args.data is not None or args.pair):
        raise ValueError("--data / --pair and --image / --pairs: give prepared pairs or your own")
    if args.trace:
        jobs = len(args.trace)
    elif user_pairs:
        if not args.checkpoint:
            raise ValueError("need --checkpoint to record your own pairs")
        for pair in user_pairs:
            for note in check_user_pair(pair):
                print(f"note: {note}")
        jobs = len(args.checkpoint) * len(user_pairs)
    else:
        if not args.checkpoint or args.data is None or not args.pair:
            raise ValueError(
                "need --checkpoint, --data and --pair (or --image --cloud --intrinsics, or --trace FILE)"
            )
        jobs = len(args.checkpoint) * len(args.pair)
    single = jobs == 1 and args.out is not None and args.out.suffix == ".rrd"
    folder = None if single else (args.out or Path("recordings"))
    if folder is not None and folder.suffix == ".rrd":
        raise ValueError(f"--out {folder}: {jobs} recordings need a folder, not one .rrd file")

    def destination(trace: Trace) -> Path:
        return args.out if single else folder / f"{recording_id(trace)}.rrd"

    for trace in _traces(args):
        path = record_trace(trace, destination(trace))
        if args.save_traces:
            trace.save(path.with_suffix(".npz"))
        print(f"{path}  ({recording_name(trace)})")
    return 0


def _traces(args: argparse.Namespace):
    if args.trace:
        for path in args.trace:
            yield Trace.load(path)
        return
    from b23d.checkpoint import model_from_checkpoint
    from b23d.data import PairDataset
    from b23d.device import pick_device
    from viz.trace.checkpoints import checkpoint_label
    from viz.trace.probe import Probe

    device = pick_device(args.device)
    for checkpoint_path in args.checkpoint:
        model, checkpoint = model_from_checkpoint(checkpoint_path, device)
        config = model.config
        label = checkpoint_label(checkpoint_path, checkpoint.step)
        if args.user_pairs:
            # Read them all for this model first: a pair it cannot take (too few points) writes nothing.
            samples = [pair.read(config).sample for pair in args.user_pairs]
            for index, sample in enumerate(samples):
                if len(samples) > 1:
                    sample.index = index  # names the recordings apart
                with Probe(model) as probe:
                    probe.run(sample)
                    yield probe.trace(checkpoint=label, step=checkpoint.step)
            continue
        dataset = PairDataset(
            args.data, args.split, image_size=config.image_size, max_points=config.point_backbone.max_points
        )
        for index in args.pair:
            if not 0 <= index < len(dataset):
                raise ValueError(
                    f"--pair {index}: the {args.split} split of {args.data} has {len(dataset)} pairs"
                )
            with Probe(model) as probe:
                probe.run(dataset[index])
                yield probe.trace(
                    checkpoint=checkpoint_label(checkpoint_path, checkpoint.step), step=checkpoint.step
                )
