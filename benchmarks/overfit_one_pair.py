"""Overfit one pair and print how the losses and the match quality move: the model's learnability check.

    .venv/bin/python benchmarks/overfit_one_pair.py --data runs/synth-bench/prepared --ablation full
    .venv/bin/python benchmarks/overfit_one_pair.py --ablation full --override uhmm__gamma=15

Adam at a fixed learning rate on one training pair of ``--data`` (default: a small generated set, written to
a temporary folder). Every ``--every`` steps it prints the loss terms, the fine-loss recall, the share of
the final score map each initial map wins, and, in eval mode, the patch inlier ratio of the coarse matches
and the inlier ratio of the fine matches (fine threshold lowered to ``--fine-threshold``: an untrained
net's fine features never reach the reference's 0.75). docs/RESULTS.md quotes its figures.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from b23d.config import get_config, parse_overrides
from b23d.data.dataset import PairDataset
from b23d.losses.total import B23DLoss
from b23d.metrics import inlier_ratio, patch_inlier_ratio
from b23d.model.b23dnet import B23DNet


def generated_pairs(root: Path, size: tuple[int, int]) -> Path:
    """A two-scene generated set at ``size`` (height, width), prepared in the 7-Scenes layout."""
    from b23d.data.prepare import PrepareConfig, prepare_dataset
    from b23d.data.synth import SynthConfig, generate

    height, width = size
    raw, prepared = root / "raw", root / "prepared"
    generate(
        SynthConfig(
            layout="7scenes", out=raw, scenes=2, frames=50, seed=3, width=width, height=height, progress=False
        )
    )
    prepare_dataset(PrepareConfig(dataset="7scenes", raw=raw, out=prepared, progress=False))
    return prepared


def feature_cosine(features: torch.Tensor, count: int = 256) -> float:
    """Mean cosine similarity between ``count`` evenly spaced rows of (N, C) ``features``, the diagonal left
    out: near 1 when the fine features have collapsed onto one direction (every distance the same, the
    circle loss's balance point), which is where training from scratch first goes."""
    rows = F.normalize(features.detach()[:: max(len(features) // count, 1)][:count].float(), dim=1)
    similarity = rows @ rows.T
    n = len(rows)
    return float((similarity.sum() - similarity.diagonal().sum()) / max(n * (n - 1), 1))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, help="prepared data root (default: generate a small set)")
    parser.add_argument("--pair", type=int, default=0, help="index into the train split")
    parser.add_argument("--preset", default="synth-small")
    parser.add_argument("--ablation", default="full")
    parser.add_argument("--override", action="append", default=[], metavar="SECTION__FIELD=VALUE")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--every", type=int, default=50)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--fine-threshold", type=float, default=0.3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    config = get_config(args.preset, args.ablation, **parse_overrides(args.override))
    with tempfile.TemporaryDirectory() as scratch:
        data = args.data or generated_pairs(Path(scratch), config.image_size)
        pair = PairDataset(
            data, "train", image_size=config.image_size, max_points=config.point_backbone.max_points
        )[args.pair]
    model = B23DNet(config)
    criterion = B23DLoss(config)
    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr)
    generator = torch.Generator().manual_seed(args.seed)

    def match_quality() -> str:
        model.fine_matching.threshold = args.fine_threshold
        out = model.predict(pair)
        model.fine_matching.threshold = config.matching.fine_min_similarity
        fine_ir = inlier_ratio(
            out.fine.pixels, out.fine.points, pair.depth, pair.intrinsics, pair.cloud_to_image
        )
        targets, _ = criterion.targets(out, pair)
        pir = patch_inlier_ratio(out.coarse.image_indices, out.coarse.node_indices, targets)
        return f"PIR {pir:.3f}  fine IR {fine_ir:.3f} ({len(out.fine.pixels)} matches)"

    print(f"{config.name} / {args.ablation}, overrides {args.override or 'none'}, lr {args.lr:g}")
    print(f"step     0  {match_quality()}")
    start = time.perf_counter()
    for step in range(1, args.steps + 1):
        model.train()
        optimizer.zero_grad()
        output = model(pair)
        terms = criterion(output, pair, generator=generator)
        terms.total.backward()
        optimizer.step()
        if step % args.every == 0 or step == args.steps:
            shares = "/".join(f"{s:.2f}" for s in terms.score_map_shares)
            print(
                f"step {step:5d}  total {terms.total.item():.3f}  coarse {terms.coarse.item():.3f}  "
                f"fine {terms.fine.item():.3f}  recall {terms.fine_recall:.3f}  maps {shares}  "
                f"cos pix/pts {feature_cosine(output.backbone.image_fine[0].flatten(1).T):.2f}/"
                f"{feature_cosine(output.backbone.point_fine):.2f}  "
                f"{match_quality()}  [{time.perf_counter() - start:.0f} s]",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
