"""Circle, coarse, fine and total losses (b23d.losses)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from b23d.config import CircleLossConfig, LossConfig, get_config, replace_fields
from b23d.data.sample import PairSample
from b23d.geometry import apply_transform, backproject, intrinsics_matrix, invert_transform, make_transform
from b23d.losses.circle_loss import circle_loss
from b23d.losses.coarse_loss import coarse_distances, coarse_loss
from b23d.losses.fine_loss import fine_loss
from b23d.losses.fine_patch_loss import fine_patch_loss
from b23d.losses.targets import FineTargets, PatchTargets, build_fine_targets, build_patch_candidates
from b23d.losses.total import B23DLoss, LossTerms
from b23d.model.amam import AMAM
from b23d.model.image_patches import ImagePatchLayout
from b23d.model.outputs import B23DOutput, BackboneFeatures, CoarseMatches, FineMatches, TransformerFeatures
from b23d.model.point_patches import point_to_node_partition
from b23d.model.uhmm import UHMM

# float() of a loss that requires grad warns; harmless in assertions.
pytestmark = pytest.mark.filterwarnings("ignore:Converting a tensor with requires_grad")

COARSE = CircleLossConfig()
LOSS = LossConfig()


def direct_circle(d, pos, neg, cfg, pos_scale=None, padding=False):
    """The paper's formula with loops in float64: rows and columns, then the mean of the two means."""
    d = d.double().numpy()
    pos_scale = np.ones_like(d) if pos_scale is None else pos_scale.double().numpy()

    def anchor(values, p, n, scales):
        if not p.any() or not n.any():
            return None
        pos_terms = [
            math.exp(
                cfg.log_scale
                * scales[j]
                * max(values[j] - cfg.positive_optimal, 0)
                * (values[j] - cfg.positive_margin)
            )
            for j in range(len(values))
            if p[j]
        ]
        neg_terms = [
            math.exp(
                cfg.log_scale * max(cfg.negative_optimal - values[k], 0) * (cfg.negative_margin - values[k])
            )
            for k in range(len(values))
            if n[k]
        ]
        if padding:  # the reference's logsumexp also sums exp(0) = 1 for every non-member
            pos_terms += [1.0] * int((~p).sum())
            neg_terms += [1.0] * int((~n).sum())
        return math.log1p(sum(pos_terms) * sum(neg_terms)) / cfg.log_scale

    pos, neg = pos.numpy(), neg.numpy()
    rows = [a for i in range(d.shape[0]) if (a := anchor(d[i], pos[i], neg[i], pos_scale[i])) is not None]
    cols = [
        a
        for j in range(d.shape[1])
        if (a := anchor(d[:, j], pos[:, j], neg[:, j], pos_scale[:, j])) is not None
    ]
    means = [np.mean(x) for x in (rows, cols) if x]
    return float(np.mean(means)) if means else 0.0


def random_problem(seed=0, rows=7, cols=9):
    g = torch.Generator().manual_seed(seed)
    d = torch.rand(rows, cols, generator=g, dtype=torch.float64) * 1.6
    label = torch.randint(0, 3, (rows, cols), generator=g)  # 0 positive, 1 negative, 2 ignored
    scales = torch.rand(rows, cols, generator=g, dtype=torch.float64)
    return d, label == 0, label == 1, scales


# ----------------------------------------------------------------------------- circle loss: numbers


@pytest.mark.parametrize("padding", [False, True])
def test_circle_loss_matches_direct_formula(padding):
    d, pos, neg, scales = random_problem()
    got = circle_loss(d, pos, neg, COARSE, positive_scales=scales, reference_padding=padding)
    assert float(got) == pytest.approx(direct_circle(d, pos, neg, COARSE, scales, padding), rel=1e-9)


def test_circle_loss_hand_computed_single_row():
    # One positive at 0.5 and one negative at 0.6: logits 40*0.4*0.4 = 6.4 and 40*0.8*0.8 = 25.6; the
    # columns hold only one kind each, so only the row counts.
    d = torch.tensor([[0.5, 0.6]])
    loss = circle_loss(d, torch.tensor([[True, False]]), torch.tensor([[False, True]]), COARSE)
    assert float(loss) == pytest.approx(math.log1p(math.exp(32.0)) / 40, rel=1e-6)


def test_circle_loss_is_small_when_margins_hold():
    d = torch.tensor([[0.05, 1.5], [1.5, 0.05]])
    eye = torch.eye(2, dtype=torch.bool)
    assert float(circle_loss(d, eye, ~eye, COARSE)) == pytest.approx(math.log(2.0) / 40, rel=1e-6)


# ----------------------------------------------------------------------------- circle loss: gradients, edges


def test_circle_loss_gradient_signs():
    d, pos, neg, scales = random_problem(seed=1)
    d.requires_grad_(True)
    circle_loss(d, pos, neg, COARSE, positive_scales=scales).backward()
    grad = d.grad
    active_pos = pos & (d.detach() > COARSE.positive_optimal)
    active_neg = neg & (d.detach() < COARSE.negative_optimal)
    assert torch.all(grad[active_pos] > 0)  # pulls positives closer
    assert torch.all(grad[active_neg] < 0)  # pushes negatives apart
    assert torch.all(grad[~pos & ~neg] == 0)  # ignored pairs get nothing
    assert torch.all(grad[(pos & ~active_pos) | (neg & ~active_neg)] == 0)  # satisfied pairs neither


def test_circle_loss_without_positives_is_zero_with_graph():
    d = torch.rand(4, 5, requires_grad=True)
    nothing = torch.zeros(4, 5, dtype=torch.bool)
    loss = circle_loss(d, nothing, ~nothing, COARSE)
    assert float(loss.detach()) == 0.0 and loss.requires_grad
    loss.backward()
    assert torch.equal(d.grad, torch.zeros_like(d))


def test_circle_loss_zero_even_with_nan_distances():
    d = torch.full((2, 2), float("nan"), requires_grad=True)
    loss = circle_loss(d, torch.zeros(2, 2, dtype=torch.bool), torch.ones(2, 2, dtype=torch.bool), COARSE)
    loss.backward()
    assert float(loss) == 0.0 and not torch.isnan(d.grad).any()


def test_circle_loss_rows_without_members_do_not_poison_gradients():
    d = torch.rand(3, 4, requires_grad=True)
    pos = torch.zeros(3, 4, dtype=torch.bool)
    neg = torch.zeros(3, 4, dtype=torch.bool)
    pos[0, 0], neg[0, 1] = True, True  # only row 0 is an anchor; rows 1-2 are empty
    circle_loss(d, pos, neg, COARSE).backward()
    assert torch.isfinite(d.grad).all() and d.grad[0, :2].abs().sum() > 0


def test_circle_loss_shape_mismatch_raises():
    with pytest.raises(ValueError, match="masks"):
        circle_loss(
            torch.rand(2, 3), torch.zeros(3, 2, dtype=torch.bool), torch.zeros(2, 3, dtype=torch.bool), COARSE
        )


# ----------------------------------------------------------------------------- coarse loss


def patch_targets(pairs, num_tokens, num_nodes):
    """PatchTargets from [(token, node, image_ratio, point_ratio)]."""
    t, n, i, p = (list(x) for x in zip(*pairs, strict=True))
    image_ratio, point_ratio = torch.tensor(i), torch.tensor(p)
    return PatchTargets(
        torch.tensor(t),
        torch.tensor(n),
        torch.minimum(image_ratio, point_ratio),
        image_ratio,
        point_ratio,
        num_tokens,
        num_nodes,
    )


def test_coarse_loss_matches_circle_loss_with_sqrt_overlap():
    targets = patch_targets([(0, 0, 0.9, 0.5), (1, 1, 0.4, 0.35), (2, 0, 0.25, 0.15)], 4, 3)
    scores = torch.rand(4, 3, dtype=torch.float64) * 2 - 1
    out = coarse_loss(scores, targets, LOSS)
    overlap = targets.dense().double()
    expected = direct_circle(
        coarse_distances(scores),
        overlap > 0.3,
        targets.dense(targets.max_overlaps) < 0.2,
        COARSE,
        overlap.sqrt(),
    )
    assert float(out.loss) == pytest.approx(expected, rel=1e-6)
    assert out.num_positives == 2  # (2, 0) has min 0.15: neither positive ...
    assert out.num_negatives == 4 * 3 - 3  # ... nor negative (its max is 0.25)


def test_coarse_negatives_from_min_reproduces_reference():
    targets = patch_targets([(0, 0, 1.0, 0.1)], 2, 2)  # a small patch wholly inside a big one
    scores = torch.zeros(2, 2)
    assert coarse_loss(scores, targets, LOSS).num_negatives == 3
    assert coarse_loss(scores, targets, LOSS, negatives_from_min=True).num_negatives == 4


def test_coarse_loss_training_separates_positives():
    torch.manual_seed(0)
    targets = patch_targets([(i, i, 0.8, 0.6) for i in range(6)], 10, 8)
    image = torch.randn(10, 16, requires_grad=True)
    point = torch.randn(8, 16, requires_grad=True)
    optimiser = torch.optim.Adam([image, point], lr=0.05)
    losses = []
    for _ in range(60):
        scores = F.normalize(image, dim=1) @ F.normalize(point, dim=1).T
        loss = coarse_loss(scores, targets, LOSS).loss
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(float(loss))
    assert losses[-1] < 0.3 * losses[0]
    final = (F.normalize(image, dim=1) @ F.normalize(point, dim=1).T).detach()
    assert torch.all(
        final.diagonal()[:6] > final[:6, :].masked_fill(torch.eye(6, 8, dtype=torch.bool), -1).max(1).values
    )


def test_coarse_loss_no_positive_pairs_is_zero_with_graph():
    scores = torch.rand(4, 3, requires_grad=True)
    out = coarse_loss(scores, patch_targets([(0, 0, 0.1, 0.1)], 4, 3), LOSS)
    out.loss.backward()
    assert float(out.loss) == 0.0 and out.num_positives == 0 and torch.isfinite(scores.grad).all()


def test_coarse_loss_shape_mismatch_raises():
    with pytest.raises(ValueError, match="score map"):
        coarse_loss(torch.rand(3, 3), patch_targets([(0, 0, 0.5, 0.5)], 4, 3), LOSS)


# ----------------------------------------------------------------------------- fine loss

HEIGHT, WIDTH = 80, 160
K = intrinsics_matrix(100.0, 100.0, 80.0, 40.0)
CLOUD_TO_IMAGE = make_transform(np.eye(3), np.array([0.1, 0.0, 0.2]))


def plane_sample(num_points=600, seed=0) -> PairSample:
    """A plane 2 m away filling the view; the cloud samples it (and a margin outside the view)."""
    rng = np.random.default_rng(seed)
    uv = np.stack([rng.uniform(-20, WIDTH + 20, num_points), rng.uniform(0, HEIGHT - 1, num_points)], axis=-1)
    camera = backproject(uv, np.full(num_points, 2.0), K)
    return PairSample(
        image=torch.zeros(HEIGHT, WIDTH),
        depth=torch.full((HEIGHT, WIDTH), 2.0),
        points=torch.as_tensor(
            apply_transform(invert_transform(CLOUD_TO_IMAGE), camera), dtype=torch.float32
        ),
        intrinsics=torch.as_tensor(K, dtype=torch.float32),
        cloud_to_image=torch.as_tensor(CLOUD_TO_IMAGE, dtype=torch.float32),
        scene_name="plane",
        image_file="plane.png",
    )


@pytest.fixture(scope="module")
def plane():
    sample = plane_sample()
    return sample, build_fine_targets(sample, sample.points)


def feature_pair(targets: FineTargets, channels=8, seed=0, perfect=False):
    """Random image (1, C, H, W) and point (N, C) features; ``perfect`` copies each point's feature into its
    pixel (so every ground-truth pair is identical in feature space)."""
    g = torch.Generator().manual_seed(seed)
    image = torch.randn(1, channels, HEIGHT, WIDTH, generator=g)
    point = torch.randn(600, channels, generator=g)
    if perfect:
        flat = image[0].flatten(1)  # (C, H*W) view
        flat[:, targets.flat_pixels] = point[targets.point_indices].T
    return image.requires_grad_(True), point.requires_grad_(True)


def test_fine_loss_samples_at_most_256(plane):
    _, targets = plane
    assert len(targets) > 256
    image, point = feature_pair(targets)
    out = fine_loss(image, point, targets, LOSS, generator=torch.Generator().manual_seed(0))
    assert out.num_sampled == 256 and out.num_positives >= 256  # the diagonal at least
    again = fine_loss(image, point, targets, LOSS, generator=torch.Generator().manual_seed(0))
    assert float(again.loss) == float(out.loss)  # the generator fixes the sample


def test_fine_loss_matches_direct_formula(plane):
    _, targets = plane
    image, point = feature_pair(targets)
    small = FineTargets(
        **{
            **targets.__dict__,
            **{
                k: getattr(targets, k)[:40]
                for k in ("pixels", "point_indices", "pixel_points", "point_points", "point_pixels")
            },
        }
    )
    out = fine_loss(image, point, small, LOSS)
    a = F.normalize(image[0].flatten(1).T[small.flat_pixels], dim=1)
    b = F.normalize(point[small.point_indices], dim=1)
    d = torch.cdist(a, b) ** 2
    d3 = torch.cdist(small.pixel_points, small.point_points)
    d2 = torch.cdist(small.pixels.float(), small.point_pixels)
    pos = (d3 < 0.0375) & (d2 < 8.0)
    neg = (d3 > 0.1) | (d2 > 12.0)
    assert out.num_sampled == 40 and out.num_positives == int(pos.sum())
    assert float(out.loss) == pytest.approx(direct_circle(d.detach(), pos, neg, LOSS.fine), rel=1e-4)


def test_fine_loss_perfect_features_are_better(plane):
    _, targets = plane
    random = fine_loss(*feature_pair(targets), targets, LOSS, generator=torch.Generator().manual_seed(1))
    perfect = fine_loss(
        *feature_pair(targets, perfect=True), targets, LOSS, generator=torch.Generator().manual_seed(1)
    )
    assert perfect.recall > 0.95 and random.recall < 0.5  # (two points on one pixel share its feature)
    assert float(perfect.loss) < float(random.loss)


def test_fine_loss_gradients_reach_both_modalities(plane):
    _, targets = plane
    image, point = feature_pair(targets)
    fine_loss(image, point, targets, LOSS).loss.backward()
    assert image.grad.abs().sum() > 0 and point.grad.abs().sum() > 0
    assert torch.isfinite(image.grad).all() and torch.isfinite(point.grad).all()


def test_fine_loss_image_layouts_agree(plane):
    _, targets = plane
    image, point = feature_pair(targets)
    losses = [
        float(fine_loss(x, point, targets, LOSS, generator=torch.Generator().manual_seed(2)).loss)
        for x in (image, image[0], image[0].flatten(1).T)
    ]
    assert losses[0] == pytest.approx(losses[1]) == pytest.approx(losses[2])


def test_fine_loss_without_correspondences_is_zero_with_graph(plane):
    _, targets = plane
    image, point = feature_pair(targets)
    empty = FineTargets(
        **{
            **targets.__dict__,
            **{
                k: getattr(targets, k)[:0]
                for k in ("pixels", "point_indices", "pixel_points", "point_points", "point_pixels")
            },
        }
    )
    out = fine_loss(image, point, empty, LOSS)
    out.loss.backward()
    assert float(out.loss) == 0.0 and out.num_sampled == 0 and math.isnan(out.recall)


def test_fine_loss_bad_features_raise(plane):
    _, targets = plane
    image, point = feature_pair(targets)
    with pytest.raises(ValueError, match="channels"):
        fine_loss(image, point[:, :4], targets, LOSS)
    with pytest.raises(ValueError, match="image features"):
        fine_loss(image[None], point, targets, LOSS)


def test_circle_loss_without_columns_is_the_row_mean():
    d, pos, neg, scales = random_problem(seed=4)
    rows_only = circle_loss(d, pos, neg, COARSE, scales, columns=False)
    # Repeating every column of a one-row problem leaves its row term unchanged: the rows' own mean.
    per_row = [
        float(
            circle_loss(
                d[i : i + 1], pos[i : i + 1], neg[i : i + 1], COARSE, scales[i : i + 1], columns=False
            )
        )
        for i in range(len(d))
        if pos[i].any() and neg[i].any()
    ]
    assert float(rows_only) == pytest.approx(np.mean(per_row), rel=1e-9)
    assert float(rows_only) != pytest.approx(float(circle_loss(d, pos, neg, COARSE, scales)), rel=1e-3)


@pytest.fixture(scope="module")
def plane_patches(plane):
    sample, targets = plane
    patches = point_to_node_partition(sample.points, sample.points[::30], max_points=64, min_points=2)
    return patches, build_patch_candidates(sample, sample.points, patches, targets)


def test_fine_patch_loss_rewards_features_that_tell_neighbours_apart(plane, plane_patches):
    _, targets = plane
    patches, candidates = plane_patches
    sampled = torch.arange(256)
    image, point = feature_pair(targets, perfect=True)  # each pixel equals its own point, all distinct
    sharp = fine_patch_loss(image, point, targets, candidates, LOSS, sampled)
    assert sharp.recall == 1.0
    sharp.loss.backward()
    assert point.grad is not None and point.grad.abs().sum() > 0
    # Every point of a patch shares one feature: the patch is matched, its points are not told apart.
    blurred = point.detach().clone()
    for node in range(len(patches.node_masks)):
        members = patches.knn_indices[node][patches.knn_masks[node]]
        if len(members):
            blurred[members] = blurred[members[0]].clone()
    image_b, _ = feature_pair(targets)
    flat = image_b.detach()[0].flatten(1)
    flat[:, targets.flat_pixels] = blurred[targets.point_indices].T
    flat_loss = fine_patch_loss(image_b, blurred, targets, candidates, LOSS, sampled)
    assert float(flat_loss.loss) > float(sharp.loss) + 0.1
    # The paper's L_fine, over the whole image, barely sees the difference: its negatives are far away.
    paper_sharp = fine_loss(image, point, targets, LOSS, generator=torch.Generator().manual_seed(0))
    paper_flat = fine_loss(image_b, blurred, targets, LOSS, generator=torch.Generator().manual_seed(0))
    assert float(paper_flat.loss) - float(paper_sharp.loss) < float(flat_loss.loss) - float(sharp.loss)


def test_fine_patch_loss_edge_cases(plane, plane_patches):
    _, targets = plane
    _, candidates = plane_patches
    image, point = feature_pair(targets)
    with pytest.raises(ValueError, match="candidate rows"):
        fine_patch_loss(image, point, targets, candidates.__class__(
            **{k: v[:5] for k, v in candidates.__dict__.items()}
        ), LOSS, torch.arange(3))  # fmt: skip
    none = fine_patch_loss(image, point, targets, candidates, LOSS, torch.zeros(0, dtype=torch.long))
    none.loss.backward()
    assert float(none.loss) == 0.0 and math.isnan(none.recall)


# ----------------------------------------------------------------------------- total loss


def make_output(
    sample: PairSample, use_uncertainty=True, with_amam=True, dim=16, seed=0
) -> tuple[B23DOutput, list]:
    """A training-mode output built from the real UHMM and AMAM on leaf features (no backbones)."""
    torch.manual_seed(seed)
    layout = ImagePatchLayout(HEIGHT, WIDTH)
    points = sample.points
    patches = point_to_node_partition(points, points[::40], max_points=64, min_points=2)
    num_nodes = len(patches.node_masks)
    image_tokens = torch.randn(layout.grid_shapes[0][0] * layout.grid_shapes[0][1], dim, requires_grad=True)
    node_feats = torch.randn(num_nodes, dim, requires_grad=True)
    image_fine = torch.randn(1, 8, HEIGHT, WIDTH, requires_grad=True)
    point_fine = torch.randn(len(points), 8, requires_grad=True)
    uhmm = UHMM(dim, num_heads=2, use_uncertainty=use_uncertainty, norm_groups=4)
    amam = AMAM(dim)(image_tokens, node_feats) if with_amam else None
    output = B23DOutput(
        layout=layout,
        points=points,
        point_input_indices=None,
        point_pyramid=None,
        point_patches=patches,
        token_masks=torch.ones(layout.num_tokens, dtype=torch.bool),
        backbone=BackboneFeatures(torch.zeros(1, 1, 4, 8), image_fine, torch.zeros(num_nodes, 1), point_fine),
        transformer=TransformerFeatures(image_tokens, node_feats),
        amam=amam,
        uhmm=uhmm(image_tokens, node_feats, grid_shape=layout.grid_shapes[0]),
        coarse=CoarseMatches.empty(),
        fine=FineMatches.empty(),
        pose_estimate=None,
        pose=None,
    )
    return output, [image_tokens, node_feats, image_fine, point_fine]


@pytest.fixture(scope="module")
def config():
    # gamma 10: the standalone UHMM below starts at zero entropy, so L_sig is positive and testable.
    # The paper's four-term total: synth-small's in-patch term (weight 1 in the preset) off here.
    return get_config("synth-small", uhmm__gamma=10.0, loss__fine_patch_weight=0.0)


def test_total_loss_smoke_and_gradients(config):
    sample = plane_sample()
    output, leaves = make_output(sample)
    terms = B23DLoss(config)(output, sample)
    assert isinstance(terms, LossTerms)
    for name in ("total", "coarse", "fine", "sigma", "domain"):
        value = getattr(terms, name)
        assert value.shape == () and torch.isfinite(value), name
    assert float(terms.coarse) > 0 and float(terms.fine) > 0 and float(terms.domain) > 0
    assert float(terms.sigma) > 0  # gamma 10 above the initial entropy
    assert float(terms.total) == pytest.approx(
        float(terms.coarse + terms.fine + terms.sigma + terms.domain), rel=1e-6
    )
    assert terms.num_positive_patch_pairs > 0 and terms.num_patch_pairs >= terms.num_positive_patch_pairs
    assert terms.num_fine_sampled == min(256, terms.num_fine_correspondences)
    assert sum(terms.score_map_shares) == pytest.approx(1.0)
    assert "score_map_share_0" in terms.scalars()
    terms.total.backward()
    for leaf in leaves:
        assert leaf.grad is not None and leaf.grad.abs().sum() > 0 and torch.isfinite(leaf.grad).all()


def test_total_loss_weights(config):
    sample = plane_sample()
    output, _ = make_output(sample)
    weighted = replace_fields(
        config,
        {
            "loss.coarse_weight": 2.0,
            "loss.fine_weight": 0.5,
            "loss.sigma_weight": 0.0,
            "loss.domain_weight": 3.0,
        },
    )
    targets = B23DLoss(config).targets(output, sample)
    generator = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    plain = B23DLoss(config)(output, sample, targets, generator())
    terms = B23DLoss(weighted)(output, sample, targets, generator())
    expected = 2.0 * plain.coarse + 0.5 * plain.fine + 3.0 * plain.domain
    assert float(terms.total) == pytest.approx(float(expected), rel=1e-6)
    assert float(terms.sigma) == pytest.approx(float(plain.sigma))  # logged even with weight 0


def test_fine_patch_term_is_measured_at_weight_zero_and_added_when_weighted(config):
    sample = plane_sample()
    output, _ = make_output(sample)
    targets = B23DLoss(config).targets(output, sample)
    generator = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    paper = B23DLoss(config)(output, sample, targets, generator())
    assert config.loss.fine_patch_weight == 0.0
    assert get_config("synth-small").loss.fine_patch_weight == 1.0  # the preset's recipe-study departure
    assert get_config("paper-7scenes").loss.fine_patch_weight == 0.0  # the paper presets: the paper's loss
    assert not paper.fine_patch.requires_grad and float(paper.fine_patch) > 0
    assert 0.0 <= paper.fine_patch_recall <= 1.0
    assert float(paper.total) == pytest.approx(float(paper.coarse + paper.fine + paper.sigma + paper.domain))
    weighted = B23DLoss(replace_fields(config, {"loss.fine_patch_weight": 2.0}))(
        output, sample, targets, generator()
    )
    assert weighted.fine_patch.requires_grad
    assert float(weighted.fine_patch) == pytest.approx(float(paper.fine_patch))  # same sample, same term
    assert float(weighted.total) == pytest.approx(float(paper.total + 2.0 * paper.fine_patch), rel=1e-6)


def test_total_loss_ablation_terms_are_zero_not_missing(config):
    sample = plane_sample()
    output, _ = make_output(sample, use_uncertainty=False, with_amam=False)
    terms = B23DLoss(config)(output, sample)
    assert float(terms.sigma) == 0.0 and float(terms.domain) == 0.0
    assert math.isnan(terms.domain_accuracy)
    full = B23DLoss(config)(make_output(sample)[0], sample).scalars()
    assert set(terms.scalars()) == set(full)  # one log schema across ablations
    assert all(isinstance(v, float) for v in full.values())


def test_score_map_shares_count_where_each_initial_map_wins():
    from b23d.losses.total import _winner_shares

    maps = torch.zeros(3, 2, 4)
    maps[1, :, :3] = 1.0  # map 1 wins 6 of 8 entries
    maps[2, :, 3] = 2.0  # map 2 the other 2
    assert _winner_shares(maps) == pytest.approx((0.0, 0.75, 0.25))
    shares = _winner_shares(torch.zeros(3, 5, 0))
    assert len(shares) == 3 and all(math.isnan(x) for x in shares)
