"""Coarse (mutual top-k on the score map) and fine (pixel-point, deduplicated) matching."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from b23d.config import MatchingConfig
from b23d.model.coarse_matching import CoarseMatching, mutual_topk_mask
from b23d.model.fine_matching import FineMatching, unique_pairs
from b23d.model.image_patches import ImagePatchLayout
from b23d.model.outputs import CoarseMatches

SCORES = torch.tensor(
    [
        [0.90, 0.10, 0.00],
        [0.20, 0.80, 0.10],
        [0.85, 0.30, 0.20],
        [0.00, 0.10, 0.40],
    ]
)


def pairs(mask: torch.Tensor) -> set[tuple[int, int]]:
    return {tuple(x) for x in torch.nonzero(mask).tolist()}


def coarse(topk=1, max_distance=0.85, min_matches=0) -> CoarseMatching:
    return CoarseMatching(
        MatchingConfig(coarse_topk=topk, coarse_max_distance=max_distance, coarse_min_matches=min_matches)
    )


# --------------------------------------------------------------------------- mutual top-k


def test_mutual_top1_known_answer():
    assert pairs(mutual_topk_mask(SCORES, 1, 1)) == {(0, 0), (1, 1), (3, 2)}


def test_mutual_top2_known_answer():
    assert pairs(mutual_topk_mask(SCORES, 2, 2)) == {(0, 0), (1, 1), (2, 0), (2, 1), (3, 2)}


def test_mutual_topk_never_selects_minus_inf_and_clips_k():
    scores = torch.full((3, 2), float("-inf"))
    scores[1, 0] = 0.5
    assert pairs(mutual_topk_mask(scores, 5, 5)) == {(1, 0)}


def test_mutual_topk_batched_equals_per_matrix():
    scores = torch.randn(4, 6, 5, generator=torch.Generator().manual_seed(0))
    batched = mutual_topk_mask(scores, 2, 2)
    for b in range(4):
        assert torch.equal(batched[b], mutual_topk_mask(scores[b], 2, 2))


def test_mutual_topk_empty():
    assert mutual_topk_mask(torch.zeros(0, 4), 3, 3).shape == (0, 4)


# --------------------------------------------------------------------------- coarse matching


def test_coarse_threshold_and_order():
    out = coarse(topk=1, max_distance=0.85)(SCORES, torch.tensor([0, 0, 1, 2]), torch.ones(3, dtype=bool))
    # Distances 0.447, 0.632 pass; (3, 2) at sqrt(1.2) = 1.095 does not.
    assert out.image_indices.tolist() == [0, 1]
    assert out.node_indices.tolist() == [0, 1]
    assert torch.allclose(out.scores, torch.tensor([0.9, 0.8]))
    assert torch.allclose(out.distances, torch.sqrt(torch.tensor([0.2, 0.4]) + 1e-8))


def test_coarse_threshold_branch_keeps_row_major_order():
    # Enough candidates within the distance: all of them, in (token, node) order, not by score.
    out = coarse(topk=2, max_distance=2.0, min_matches=1)(
        SCORES, torch.zeros(4, dtype=torch.long), torch.ones(3, dtype=bool)
    )
    pairs_found = list(zip(out.image_indices.tolist(), out.node_indices.tolist(), strict=True))
    assert pairs_found == sorted(pairs_found) and len(pairs_found) > 2
    assert not torch.all(out.scores[:-1] >= out.scores[1:])


def test_coarse_min_matches_keeps_best_candidates_above_threshold():
    token_scales = torch.tensor([0, 0, 1, 2])
    out = coarse(topk=2, max_distance=0.1, min_matches=3)(SCORES, token_scales, torch.ones(3, dtype=bool))
    assert list(zip(out.image_indices.tolist(), out.node_indices.tolist(), strict=True)) == [
        (0, 0),
        (2, 0),
        (1, 1),
    ]
    assert out.scales.tolist() == [0, 1, 0]
    # Without the floor the threshold removes everything.
    assert len(coarse(topk=2, max_distance=0.1)(SCORES, token_scales, torch.ones(3, dtype=bool))) == 0


def test_coarse_min_matches_cannot_invent_non_mutual_pairs():
    out = coarse(topk=1, max_distance=0.0, min_matches=100)(
        SCORES, torch.zeros(4, dtype=torch.long), torch.ones(3, dtype=bool)
    )
    assert len(out) == 3  # only the three mutual candidates exist


def test_coarse_ignores_invalid_nodes_and_tokens():
    scales = torch.zeros(4, dtype=torch.long)
    out = coarse(topk=1, max_distance=2.0)(SCORES, scales, torch.tensor([False, True, True]))
    assert set(zip(out.image_indices.tolist(), out.node_indices.tolist(), strict=True)) == {(1, 1), (3, 2)}
    out = coarse(topk=1, max_distance=2.0, min_matches=10)(
        SCORES, scales, torch.ones(3, dtype=bool), token_masks=torch.tensor([False, True, True, True])
    )
    assert 0 not in out.image_indices.tolist()
    assert (2, 0) in set(zip(out.image_indices.tolist(), out.node_indices.tolist(), strict=True))


def test_coarse_no_valid_nodes_gives_no_matches():
    out = coarse(min_matches=96)(SCORES, torch.zeros(4, dtype=torch.long), torch.zeros(3, dtype=bool))
    assert len(out) == 0 and out.image_indices.dtype == torch.long


# --------------------------------------------------------------------------- fine matching helpers


@pytest.mark.parametrize("scale", [0, 1, 2])
def test_token_pixels_are_the_stride_2_grid_from_the_patch_corner(scale):
    layout = ImagePatchLayout(48, 64, patch_size=4, num_scales=3)
    table = layout.token_pixels(scale)
    side = layout.patch_pixels(scale) // 2
    assert table.shape == (layout.offsets[scale + 1] - layout.offsets[scale], side * side)
    for row, token in enumerate(range(layout.offsets[scale], layout.offsets[scale + 1])):
        u, v = table[row] % layout.width, table[row] // layout.width
        u0, v0, u1, v1 = layout.token_boxes[token]
        assert np.all((u >= u0) & (u < u1) & (v >= v0) & (v < v1))
        assert np.all((u - u0) % 2 == 0) and np.all((v - v0) % 2 == 0)
        assert table[row, 0] == v0 * layout.width + u0  # row-major from the top-left pixel
        assert len(set(table[row].tolist())) == side * side


def test_unique_pairs_keeps_highest_score_once_ordered_by_key():
    keys = torch.tensor([7, 3, 7, 5, 3])
    scores = torch.tensor([0.8, 0.9, 0.95, 0.7, 0.85])
    keep = unique_pairs(keys, scores)
    assert keep.tolist() == [1, 3, 2]  # key 3 -> 0.9, key 5 -> 0.7, key 7 -> 0.95


def test_unique_pairs_empty():
    assert unique_pairs(torch.zeros(0, dtype=torch.long), torch.zeros(0)).numel() == 0


# --------------------------------------------------------------------------- fine matching

# 8x16 image, 2 px patches: grids 4x8, 2x4, 1x2; a token's pixels are its even-(u, v) pixels: 1 at
# scale 0, 4 at scale 1, 16 at scale 2.
LAYOUT = ImagePatchLayout(8, 16, patch_size=2, num_scales=3)
EYE = torch.eye(6)


def fine_setup():
    image = EYE[0].repeat(8, 16, 1)  # (H, W, C): background pixels all e0
    image[0, 2] = EYE[1]  # pixel (u=2, v=0): scale-0 token 1, scale-1 token 32
    image[0, 4] = EYE[3]  # pixel (u=4, v=0): scale-0 token 2
    image = image.permute(2, 0, 1)[None]  # (1, C, H, W)
    point_fine = torch.stack([EYE[1], EYE[2], EYE[3], EYE[2]])  # (4, C)
    points = torch.arange(12, dtype=torch.float32).reshape(4, 3)
    knn_indices = torch.tensor([[0, 1, 4], [2, 3, 4]])  # padded with N = 4
    knn_masks = knn_indices < 4
    return image, point_fine, points, knn_indices, knn_masks


def make_coarse(tokens, nodes) -> CoarseMatches:
    tokens = torch.tensor(tokens)
    return CoarseMatches(
        image_indices=tokens,
        node_indices=torch.tensor(nodes),
        scores=torch.ones(len(tokens)),
        scales=torch.from_numpy(LAYOUT.token_scales)[tokens],
    )


def test_fine_matches_known_answer_and_dedup_across_scales():
    matcher = FineMatching(MatchingConfig(fine_topk=1, fine_min_similarity=0.75), LAYOUT)
    out = matcher(make_coarse([1, 32, 2], [0, 0, 1]), *fine_setup())
    found = [
        (tuple(p), i, c)
        for p, i, c in zip(
            out.pixels.long().tolist(), out.point_indices.tolist(), out.coarse_indices.tolist(), strict=True
        )
    ]
    # (2, 0) <-> point 0 is found through the scale-0 and the scale-1 patch, and kept once; the result is
    # ordered by (pixel, point).
    assert found == [((2, 0), 0, 0), ((4, 0), 2, 2)]
    assert torch.equal(out.points, fine_setup()[2][out.point_indices])
    assert torch.allclose(out.scores, torch.ones(2))  # plain cosine
    assert out.scales.tolist() == [0, 0]
    assert out.flat_pixels(LAYOUT.width).tolist() == [2, 4]


def test_fine_match_only_through_the_coarser_scale_keeps_that_scale():
    matcher = FineMatching(MatchingConfig(fine_topk=1, fine_min_similarity=0.75), LAYOUT)
    out = matcher(make_coarse([32], [0]), *fine_setup())
    assert out.pixels.long().tolist() == [[2, 0]] and out.scales.tolist() == [1]


def test_fine_threshold_applies_strictly_to_half_one_plus_cosine():
    image, point_fine, points, knn_indices, knn_masks = fine_setup()

    def matched(point: torch.Tensor, threshold: float) -> int:
        feats = point_fine.clone()
        feats[0] = point
        matcher = FineMatching(MatchingConfig(fine_topk=1, fine_min_similarity=threshold), LAYOUT)
        return len(matcher(make_coarse([1], [0]), image, feats, points, knn_indices, knn_masks))

    tilted = EYE[1] + EYE[4] * 1.5  # cos with the e1 pixel 0.555, score 0.777
    assert matched(tilted, 0.75) == 1 and matched(tilted, 0.78) == 0
    exact = EYE[0] + EYE[1] + EYE[2] + EYE[5]  # unit norm 2: cos with e1 is 0.5 exactly
    assert matched(exact, 0.75) == 0  # cos 0.5 exactly: score 0.75 is not above 0.75


def test_fine_masked_points_are_never_matched():
    image, point_fine, points, _, _ = fine_setup()
    knn_indices = torch.tensor([[1, 0, 4], [2, 3, 4]])
    knn_masks = torch.tensor([[True, False, False], [True, True, False]])  # point 0 is padding here
    matcher = FineMatching(MatchingConfig(fine_topk=1, fine_min_similarity=0.0), LAYOUT)
    out = matcher(make_coarse([1], [0]), image, point_fine, points, knn_indices, knn_masks)
    assert 0 not in out.point_indices.tolist()


def test_fine_matching_in_chunks_equals_one_block():
    gen = torch.Generator().manual_seed(1)
    image = torch.randn(1, 6, 8, 16, generator=gen)
    point_fine = torch.randn(20, 6, generator=gen)
    points = torch.randn(20, 3, generator=gen)
    knn_indices = torch.arange(20).reshape(4, 5)
    knn_masks = torch.ones(4, 5, dtype=bool)
    tokens = torch.arange(LAYOUT.num_tokens).repeat_interleave(4)
    nodes = torch.arange(4).repeat(LAYOUT.num_tokens)
    matches = CoarseMatches(
        tokens, nodes, torch.ones(len(tokens)), torch.from_numpy(LAYOUT.token_scales)[tokens]
    )
    config = MatchingConfig(fine_topk=2, fine_min_similarity=0.6)
    args = (matches, image, point_fine, points, knn_indices, knn_masks)
    one = FineMatching(config, LAYOUT, chunk_size=10_000)(*args)
    many = FineMatching(config, LAYOUT, chunk_size=7)(*args)
    assert len(one) > 0
    for name in ("pixels", "point_indices", "scores", "coarse_indices"):
        assert torch.equal(getattr(one, name), getattr(many, name))
    keys = one.flat_pixels(LAYOUT.width) * 100 + one.point_indices
    assert torch.all(keys[1:] > keys[:-1])  # one pair each, in (pixel, point) order


def test_fine_no_coarse_matches():
    matcher = FineMatching(MatchingConfig(), LAYOUT)
    out = matcher(CoarseMatches.empty(), *fine_setup())
    assert len(out) == 0 and out.pixels.shape == (0, 2) and out.points.shape == (0, 3)
