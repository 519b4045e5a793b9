"""``b23d synth``: generate procedural indoor scenes in a real raw layout (7scenes or rgbdv2)."""

from __future__ import annotations

import argparse
from pathlib import Path

# Numbers are parsed here rather than by argparse so that bad values end in one error line naming the flag.
INTEGER_FLAGS = ("scenes", "frames", "seed", "width", "height", "sequences", "first_scene", "workers")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--layout", required=True, metavar="{7scenes,rgbdv2}", help="raw dataset layout to write"
    )
    parser.add_argument("--out", required=True, type=Path, help="output folder (created; scenes are added)")
    parser.add_argument("--scenes", default="1", metavar="N", help="number of scenes (default 1)")
    parser.add_argument("--frames", default="100", metavar="F", help="frames per sequence (default 100)")
    parser.add_argument("--seed", default="0", metavar="S", help="run seed (default 0)")
    parser.add_argument("--width", default="640", metavar="W", help="image width (default 640)")
    parser.add_argument("--height", default="480", metavar="H", help="image height (default 480)")
    parser.add_argument(
        "--sequences", default=None, metavar="K", help="7scenes: sequences per scene (default 2)"
    )
    parser.add_argument(
        "--role",
        default="mixed",
        metavar="{mixed,train,val,test}",
        help="7scenes: split files to list the sequences in (default mixed: last one tests)",
    )
    parser.add_argument(
        "--scene-prefix",
        default="synth",
        metavar="NAME",
        help="7scenes: scene folders are NAME-XX (default synth)",
    )
    parser.add_argument(
        "--first-scene",
        default=None,
        metavar="I",
        help="number of the first scene (default 0 for 7scenes, 1 for rgbdv2)",
    )
    parser.add_argument(
        "--depth-noise",
        default="kinect",
        metavar="{kinect,none}",
        help="Kinect-like depth noise and holes, or exact depth (default kinect)",
    )
    parser.add_argument(
        "--depth-scale", default=None, metavar="X", help="rgbdv2: depth PNG units per metre (default 1000)"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace scenes that already exist")
    parser.add_argument(
        "--workers",
        default="1",
        metavar="N",
        help="processes rendering frames (default 1; any number gives the same files)",
    )


def main(args: argparse.Namespace) -> int:
    from b23d.data.synth import SynthConfig, generate

    values = {name: _integer(name, getattr(args, name)) for name in INTEGER_FLAGS}
    scale = None
    if args.depth_scale is not None:
        try:
            scale = float(args.depth_scale)
        except ValueError:
            raise ValueError(f"--depth-scale: expected a number, got {args.depth_scale!r}") from None
    summary = generate(
        SynthConfig(
            layout=args.layout,
            out=args.out,
            role=args.role,
            scene_prefix=args.scene_prefix,
            depth_noise=args.depth_noise,
            depth_scale=scale,
            overwrite=args.overwrite,
            **values,
        )
    )
    names = ", ".join(s.name for s in summary.scenes)
    print(
        f"wrote {summary.frames_written} frames of {names} to {summary.config.out} "
        f"({summary.frames_per_second:.1f} frames/s)"
    )
    return 0


def _integer(name: str, text: str | None) -> int | None:
    if text is None:
        return None
    try:
        return int(text)
    except ValueError:
        flag = "--" + name.replace("_", "-")
        raise ValueError(f"{flag}: expected an integer, got {text!r}") from None
