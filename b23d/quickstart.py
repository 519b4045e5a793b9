"""``python -m b23d.quickstart``: the data pipeline end to end on a tiny generated scene set.

Generates two small 7-Scenes-layout scenes, prepares them into registration pairs, reads one pair back
through :class:`b23d.data.PairDataset` and prints what came out: a one-minute check that an
installation works, and a small example of the commands a user runs on real downloads.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np


def run(workdir: Path, *, width: int = 320, height: int = 240, frames: int = 50, seed: int = 0) -> str:
    from b23d import geometry
    from b23d.data import PairDataset
    from b23d.data.prepare import PrepareConfig, prepare_dataset
    from b23d.data.synth import SynthConfig, generate

    raw, prepared = workdir / "raw", workdir / "prepared"
    synth = generate(
        SynthConfig(
            layout="7scenes",
            out=raw,
            scenes=2,
            frames=frames,
            seed=seed,
            width=width,
            height=height,
            overwrite=True,
        )
    )
    summary = prepare_dataset(PrepareConfig(dataset="7scenes", raw=raw, out=prepared))
    lines = [
        f"generated {synth.frames_written} frames in {len(synth.scenes)} scenes under {raw} "
        f"({synth.frames_written / max(synth.seconds, 1e-9):.1f} frames/s)",
        f"prepared {summary.fragments} fragments into {prepared} in {summary.seconds:.1f} s",
    ]
    for split, scenes in summary.pairs.items():
        lines.append(f"  {split:<10} " + ", ".join(f"{scene}: {n}" for scene, n in scenes.items()))
    split = next((s for s in ("test", "train", "val") if sum(summary.pairs.get(s, {}).values())), None)
    if split is not None:
        sample = PairDataset(prepared, split)[0]
        camera_points = geometry.apply_transform(
            sample.cloud_to_image.double(), sample.points.double()
        ).numpy()
        uv, z = geometry.project(camera_points, sample.intrinsics.double().numpy())
        h, w = sample.depth.shape
        inside = (z > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < h - 0.5)
        lines.append(
            f"first {split} pair: {sample.scene_name} {sample.image_file}: image {w}x{h}, "
            f"{len(sample.points)} points, overlap {sample.overlap:.2f}, "
            f"{np.mean(inside):.0%} of the points project into the image"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m b23d.quickstart", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--workdir", type=Path, default=None, help="keep the outputs here (default: a temp dir)"
    )
    args = parser.parse_args(argv)
    try:
        if args.workdir is not None:
            print(run(args.workdir))
        else:
            with tempfile.TemporaryDirectory(prefix="b23d-quickstart-") as tmp:
                print(run(Path(tmp)))
    except (OSError, ValueError) as error:
        print(f"quickstart: error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
