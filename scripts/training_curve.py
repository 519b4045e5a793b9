"""Training curves of one or more runs on a split: RR, IR, PIR and the collapse meter per checkpoint.

    .venv/bin/python scripts/training_curve.py --run full=runs/synth-bench/full-s3 \\
        --run BL=runs/synth-bench/BL-s3 --data runs/synth-bench/prepared --split val --pair-every 2 \\
        --png docs/img/training-curve.png \\
        [--start full=assets/trained.safetensors --start BL=assets/BL.safetensors] [--json OUT] [--jobs 2]

Every checkpoint of each run (``checkpoints/step-*.pt``) is measured with
:func:`b23d.learning_curve.measure_checkpoint` (cached as JSON beside it, so a rerun measures only new
ones); ``--start`` adds the weights a run started from as its first point. Prints one table per run and
draws the figures as one PNG (Pillow; no plotting library needed).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from b23d.run_folder import checkpoint_files  # noqa: E402

PANELS = (  # (title, [(row key, label)])
    ("registration (val)", [("rr", "RR"), ("ir", "fine IR"), ("pir", "PIR")]),
    ("fine features", [("patch_recall", "in-patch recall"), ("patch_chance", "chance")]),
    ("collapse meter (mean cosine)", [
        ("cos_pixel_pixel", "pixel-pixel"), ("cos_point_point", "point-point"),
        ("cos_pixel_point", "pixel-point"), ("cos_pixel_point_gt", "pixel-point GT"),
    ]),
)  # fmt: skip
COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (23, 190, 207)]


def _measure(job: tuple[str, str, str, int, str]) -> dict:
    checkpoint, data, split, pair_every, cache = job
    cache_path = Path(cache)
    if cache_path.is_file():
        return json.loads(cache_path.read_text())
    import torch

    from b23d.learning_curve import measure_checkpoint

    torch.set_num_threads(1)
    row = measure_checkpoint(checkpoint, data, split, pair_every).to_dict()
    cache_path.write_text(json.dumps(row))
    return row


def _pairs(items: list[str], flag: str) -> dict[str, Path]:
    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name:
            sys.exit(f"{flag} {item!r}: expected NAME=PATH")
        out[name] = Path(path)
    return out


def draw(curves: dict[str, list[dict]], path: Path, title: str) -> None:
    """One row of panels, x = step; a run is a colour, a figure a line style (solid, dashed, dotted...)."""
    from PIL import Image, ImageDraw

    width, height, margin = 460, 330, 52
    legend_rows = len(curves) * max(len(keys) for _, keys in PANELS)
    image = Image.new("RGB", (width * len(PANELS), height + 30 + 12 * legend_rows), "white")
    pen = ImageDraw.Draw(image)
    pen.text((10, 8), title, fill="black")
    steps = [row["step"] for rows in curves.values() for row in rows]
    x0, x1 = min(steps), max(steps) if max(steps) > min(steps) else min(steps) + 1
    for p, (name, keys) in enumerate(PANELS):
        left, top = p * width + margin, 40 + 20
        right, bottom = (p + 1) * width - 12, height - 10
        values = [row[k] for rows in curves.values() for row in rows for k, _ in keys if _finite(row.get(k))]
        y0, y1 = (min(values), max(values)) if values else (0.0, 1.0)
        y0, y1 = (y0 - 0.05 * (y1 - y0 or 1), y1 + 0.05 * (y1 - y0 or 1))
        pen.rectangle([left, top, right, bottom], outline="black")
        pen.text((left, top - 16), name, fill="black")
        for k in range(5):  # ticks
            value = y0 + (y1 - y0) * k / 4
            y = bottom - (bottom - top) * k / 4
            pen.text((left - 46, y - 6), f"{value:.3f}", fill="black")
            step = x0 + (x1 - x0) * k / 4
            pen.text((left + (right - left) * k / 4 - 14, bottom + 4), f"{step:.0f}", fill="black")

        def xy(
            step: float, value: float, box=(left, top, right, bottom), span=(y0, y1)
        ) -> tuple[float, float]:
            return (box[0] + (box[2] - box[0]) * (step - x0) / (x1 - x0),
                    box[3] - (box[3] - box[1]) * (value - span[0]) / (span[1] - span[0]))  # fmt: skip

        legend_y = bottom + 22  # below the axes, so that no line is hidden
        for r, (run, rows) in enumerate(curves.items()):
            colour = COLOURS[r % len(COLOURS)]
            for s, (key, label) in enumerate(keys):
                points = [xy(row["step"], row[key]) for row in rows if _finite(row.get(key))]
                dash = (8, 0) if s == 0 else ((6, 4) if s == 1 else ((2, 3) if s == 2 else (10, 3)))
                _dashed(pen, points, colour, dash)
                for x, y in points:
                    pen.ellipse([x - 2, y - 2, x + 2, y + 2], fill=colour)
                style = "solid" if s == 0 else ("dashed" if s == 1 else ("dotted" if s == 2 else "long dash"))
                pen.text((left, legend_y), f"{run} {label} ({style})", fill=colour)
                legend_y += 12
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path)


def _dashed(pen, points, colour, dash) -> None:
    on, off = dash
    for (ax, ay), (bx, by) in zip(points, points[1:], strict=False):
        length = math.hypot(bx - ax, by - ay)
        if off == 0 or length == 0:
            pen.line([ax, ay, bx, by], fill=colour, width=2)
            continue
        t = 0.0
        while t < length:
            end = min(t + on, length)
            a, b = t / length, end / length
            pen.line(
                [ax + (bx - ax) * a, ay + (by - ay) * a, ax + (bx - ax) * b, ay + (by - ay) * b],
                fill=colour,
                width=2,
            )
            t = end + off


def _finite(value) -> bool:
    return isinstance(value, int | float) and math.isfinite(value)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--run", action="append", required=True, metavar="NAME=DIR")
    parser.add_argument("--start", action="append", default=[], metavar="NAME=CHECKPOINT")
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--pair-every", type=int, default=2)
    parser.add_argument(
        "--every", type=int, default=1, help="measure every N-th checkpoint of a run (and its last)"
    )
    parser.add_argument("--jobs", type=int, default=2, help="checkpoints measured at once (one thread each)")
    parser.add_argument("--png", type=Path)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    runs, starts = _pairs(args.run, "--run"), _pairs(args.start, "--start")
    suffix = f".curve-{args.split}-{args.pair_every}.json"
    jobs: dict[str, list[tuple]] = {}
    for name, run in runs.items():
        files = [path for _, path in checkpoint_files(run)]
        if not files:
            sys.exit(f"--run {name}={run}: no checkpoints in {run / 'checkpoints'}")
        files = [*files[:-1][:: args.every], files[-1]]
        listed = [
            (str(p), str(args.data), args.split, args.pair_every, str(p.with_suffix(suffix))) for p in files
        ]
        if name in starts:  # its cache lives in the run folder, not beside the (committed) weights
            cache = run / f"start{suffix}"
            listed.insert(0, (str(starts[name]), str(args.data), args.split, args.pair_every, str(cache)))
        jobs[name] = listed
    with ProcessPoolExecutor(args.jobs) as pool:
        curves = {name: list(pool.map(_measure, listed)) for name, listed in jobs.items()}
    columns = ["step", "rr", "ir", "pir", "patch_recall", "patch_chance", "cos_pixel_pixel",
               "cos_point_point", "cos_pixel_point", "cos_pixel_point_gt"]  # fmt: skip
    for name, rows in curves.items():
        print(
            f"\n{name} ({runs[name]}), {args.split}, every {args.pair_every}. pair ({rows[0]['pairs']} pairs)"
        )
        print(" ".join(f"{c.replace('cos_', ''):>15}" for c in columns))
        for row in rows:
            print(" ".join(f"{_fmt(row.get(c)):>15}" for c in columns))
    if args.png is not None:
        draw(curves, args.png, f"{', '.join(curves)} on {args.split} (every {args.pair_every}. pair)")
        print(f"\nwrote {args.png}")
    if args.json is not None:
        args.json.write_text(json.dumps(curves, indent=1))


def _fmt(value) -> str:
    if not _finite(value):
        return "-"
    return str(value) if isinstance(value, int) else f"{value:.3f}"


if __name__ == "__main__":
    main()
