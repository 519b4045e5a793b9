"""Per checkpoint: how flat each initial score map is and how often it wins the final map's element-wise max.

    .venv/bin/python benchmarks/inspect_score_maps.py runs/synth-bench/full/checkpoints/step-*.pt \
        --data runs/synth-bench/prepared --split train --pairs 4

Eval mode (the Gaussian means, no sampling). A map that wins nearly everywhere while its spread over the
(token, node) pairs stays small makes the final map flat, and the coarse loss then sees nearly equal
distances everywhere: how the full model's training stalled with lambda 0.01 (docs/RESULTS.md).
``--gradients`` adds the norm of the coarse loss's gradient on the transformer's weights (training mode,
fixed seeds), the size of the signal that loss still sends back.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from b23d.checkpoint import model_from_checkpoint
from b23d.data.dataset import PairDataset
from b23d.losses.total import B23DLoss


def coarse_gradient_norm(model: torch.nn.Module, sample, seed: int) -> float:
    """L2 norm of d L_coarse / d (transformer weights) on one sample, in training mode."""
    model.train()
    torch.manual_seed(seed)
    terms = B23DLoss(model.config)(model(sample), sample, generator=torch.Generator().manual_seed(seed))
    weights = list(model.transformer.parameters())
    grads = torch.autograd.grad(terms.coarse, weights, allow_unused=True)
    model.eval()
    return float(torch.sqrt(sum(g.pow(2).sum() for g in grads if g is not None)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--split", default="train")
    parser.add_argument("--pairs", type=int, default=4)
    parser.add_argument("--gradients", action="store_true", help="also the coarse loss's gradient norm")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for path in args.checkpoints:
        model = model_from_checkpoint(path, "cpu")[0].eval()
        config = model.config
        dataset = PairDataset(
            args.data, args.split, image_size=config.image_size, max_points=config.point_backbone.max_points
        )
        picks = np.linspace(0, len(dataset) - 1, args.pairs).round().astype(int)
        spreads, shares, finals = [], [], []
        with torch.no_grad():
            for index in picks:
                uhmm = model(dataset[int(index)]).uhmm
                maps = uhmm.initial_scores  # (K, T, M)
                spreads.append([float(m.std()) for m in maps])
                winners = torch.bincount(maps.argmax(dim=0).flatten(), minlength=len(maps))
                shares.append((winners / winners.sum()).tolist())
                finals.append(float(uhmm.scores.std()))
        gradient = ""
        if args.gradients:
            norms = [coarse_gradient_norm(model, dataset[int(i)], int(i)) for i in picks]
            gradient = f"  coarse-loss gradient on the transformer {np.mean(norms):.4f}"
        spread = " / ".join(f"{s:.3f}" for s in np.mean(spreads, axis=0))
        share = " / ".join(f"{s:.2f}" for s in np.mean(shares, axis=0))
        print(
            f"{path}: initial-map std {spread}  wins {share}  final-map std {np.mean(finals):.3f}{gradient}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
