"""Time the image backbone, transformer, UHMM and AMAM at the small and the paper sizes.

    .venv/bin/python benchmarks/bench_image_uhmm.py [--sizes small paper] [--repeats 5] [--threads 2]
        [--cpu-time]

Prints the best-of-N time of each component's eval forward (no grad) and of a training step (forward of
all four + backward of a loss on their outputs), and the step's GFLOP (matmuls and convolutions, from
``torch.utils.flop_counter``: a figure that does not depend on how busy the machine is). Point-side
inputs are random (the point backbone is not timed here). On a busy machine, ``--threads 1 --cpu-time``
(process CPU time instead of wall time) gives the steadiest figures.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import torch
from torch.utils.flop_counter import FlopCounterMode

from b23d.model.amam import AMAM, domain_loss
from b23d.model.image_backbone import ImageBackbone
from b23d.model.image_patches import ImagePatchLayout
from b23d.model.positional_encoding import normalize_pixel_coordinates
from b23d.model.transformer import CrossModalTransformer
from b23d.model.uhmm import UHMM
from b23d.model.uncertainty import uncertainty_loss


@dataclass(frozen=True)
class Size:
    height: int
    width: int
    base: int  # image backbone base width (stages base, 2 base, 4 base)
    fine: int
    hidden: int
    point_dim: int
    nodes: int


SIZES = {
    # synth-small preset of b23d.config: 240x320, 12x16 coarse grid, narrow widths.
    "small": Size(240, 320, 32, 32, 64, 256, 300),
    "small-h128": Size(240, 320, 32, 32, 128, 256, 300),
    "paper": Size(480, 640, 128, 128, 256, 1024, 600),
}


CLOCK = time.perf_counter


def _best_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = CLOCK()
        fn()
        times.append(CLOCK() - start)
    return min(times)  # the least disturbed run: the machine is shared


def bench(name: str, size: Size, repeats: int) -> None:
    torch.manual_seed(0)
    layout = ImagePatchLayout(size.height, size.width, 20)
    grid = layout.grid_shapes[0]
    backbone = ImageBackbone(1, size.base, size.fine)
    transformer = CrossModalTransformer(backbone.coarse_channels, size.point_dim, size.hidden, 4)
    uhmm = UHMM(size.hidden, 4)
    amam = AMAM(size.hidden)
    image = torch.randn(1, 1, size.height, size.width)
    uv = torch.from_numpy(layout.token_centers[: grid[0] * grid[1]]).float()
    img_coords = normalize_pixel_coordinates(uv, size.height, size.width)
    pts_feats, pts_coords = torch.randn(size.nodes, size.point_dim), torch.randn(size.nodes, 3)

    def coarse_tokens():
        coarse, fine = backbone(image, grid)
        return coarse[0].flatten(1).T, fine

    with torch.no_grad():
        for module in (backbone, transformer, uhmm):
            module.eval()
        tokens, _ = coarse_tokens()
        img, pts = transformer(tokens, img_coords, pts_feats, pts_coords)
        t_backbone = _best_time(coarse_tokens, repeats)
        t_transformer = _best_time(lambda: transformer(tokens, img_coords, pts_feats, pts_coords), repeats)
        t_uhmm = _best_time(lambda: uhmm(img, pts, grid), repeats)
        t_amam = _best_time(lambda: amam(img, pts), repeats)

    params = [p for m in (backbone, transformer, uhmm, amam) for p in m.parameters()]

    def train_step() -> None:
        for module in (backbone, transformer, uhmm, amam):
            module.train()
        tokens, fine = coarse_tokens()
        img, pts = transformer(tokens, img_coords, pts_feats, pts_coords)
        domain = amam(img, pts)
        out = uhmm(img, pts, grid)
        loss = out.scores.mean() + fine.square().mean() + uncertainty_loss(out.entropies, 10.0)
        loss = loss + domain_loss(domain.logits, domain.labels)
        for p in params:
            p.grad = None
        loss.backward()

    t_train = _best_time(train_step, repeats)
    counter = FlopCounterMode(display=False)
    with counter:
        train_step()
    gflop = counter.get_total_flops() / 1e9
    print(
        f"{name:10s} {size.height}x{size.width} grid {grid[0]}x{grid[1]} T={layout.num_tokens} "
        f"M={size.nodes} D={size.hidden} | eval forward ms: backbone {1e3 * t_backbone:.1f}, "
        f"transformer {1e3 * t_transformer:.1f}, uhmm {1e3 * t_uhmm:.1f}, amam {1e3 * t_amam:.2f} "
        f"(sum {1e3 * (t_backbone + t_transformer + t_uhmm + t_amam):.1f}) | "
        f"training step (fwd+bwd, all four) {1e3 * t_train:.1f} ms, {gflop:.2f} GFLOP"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["small", "paper"], choices=list(SIZES))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--cpu-time", action="store_true", help="time with the process CPU clock")
    args = parser.parse_args()
    global CLOCK
    if args.cpu_time:
        CLOCK = time.process_time
    if args.threads:
        torch.set_num_threads(args.threads)
    clock = "process CPU time" if args.cpu_time else "wall time"
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, best of {args.repeats}, {clock}")
    for name in args.sizes:
        bench(name, SIZES[name], args.repeats)


if __name__ == "__main__":
    main()
