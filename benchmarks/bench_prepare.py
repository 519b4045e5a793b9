"""Seconds per fragment of ``b23d prepare`` on full-size (640x480) frames, 25 frames per fragment.

    .venv/bin/python benchmarks/bench_prepare.py                      # synth 7-Scenes layout
    .venv/bin/python benchmarks/bench_prepare.py --layout rgbdv2      # includes the depth-scale check
    .venv/bin/python benchmarks/bench_prepare.py --raw /data/7scenes  # a real download

Without ``--raw`` one scene with Kinect-like noise is generated first (not timed). Target: <= 1.5 s per
fragment on the 2-core development machine.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layout", choices=("7scenes", "rgbdv2"), default="7scenes")
    parser.add_argument("--raw", type=Path, default=None, help="existing raw root (default: generate one)")
    parser.add_argument("--frames", type=int, default=150, help="frames to generate (multiple of 25)")
    parser.add_argument("--repeats", type=int, default=2, help="timed runs; the best is reported")
    args = parser.parse_args()

    from b23d.data.prepare import PrepareConfig, prepare_dataset

    with tempfile.TemporaryDirectory(prefix="bench_prepare_") as work:
        raw = args.raw
        if raw is None:
            from b23d.data.synth import SynthConfig, generate

            raw = Path(work) / "raw"
            start = time.perf_counter()
            extra = {"sequences": 1, "role": "train"} if args.layout == "7scenes" else {}
            generate(SynthConfig(layout=args.layout, out=raw, frames=args.frames, progress=False, **extra))
            seconds = time.perf_counter() - start
            print(f"generated {args.frames} frames at 640x480 in {seconds:.1f} s (not timed)")
        best = None
        for repeat in range(args.repeats):
            config = PrepareConfig(args.layout, raw, Path(work) / f"out{repeat}", progress=False)
            summary = prepare_dataset(config)
            if best is None or summary.seconds < best.seconds:
                best = summary
        print(best.table())
        runs = f"{best.fragments} fragments, best of {args.repeats}"
        print(f"prepare: {best.seconds_per_fragment:.3f} s/fragment ({runs})")


if __name__ == "__main__":
    main()
