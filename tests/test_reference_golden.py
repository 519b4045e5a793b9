"""BL is 2D3D-MATR: the fixture's reference weights, imported, reproduce its forward pass stage by stage.

The fixture (tests/data/reference_2d3dmatr, see PROVENANCE.md) holds a reduced-width 2D3D-MATR model's
random weights, one preprocessed pair with the reference's point pyramid, and the reference's outputs.
Floats agree within ``reference_fixture.compare``'s tolerance (1e-4 of the largest golden value, plus the
float16 storage rounding where a key is stored so); indices, masks and matches agree exactly. Every test
prints its errors (``pytest -s``): docs/REFERENCE.md reports them.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from b23d.model.b23dnet import B23DNet
from b23d.model.fine_matching import FineMatching
from b23d.model.pose import PnPRansac
from b23d.reference_import import convert_state, our_name
from tests.support.reference_fixture import (
    compare,
    golden_config,
    load_outputs,
    load_reference_weights,
    reference_pyramid,
    reference_sample,
)

LOW_THRESHOLD = 0.5175  # the fixture's variant runs: no fine pair of the random weights passes 0.75
LEVEL2_OFFSET = 960  # first level-2 image node (768 + 192)


@pytest.fixture(scope="module")
def golden():
    config = golden_config()
    model = B23DNet(config)
    model.load_state_dict(convert_state(load_reference_weights(), config, "weights.pth"), strict=True)
    model.eval()
    sample = reference_sample()
    with torch.no_grad():
        output = model(sample, reference_pyramid())
    return model, sample, output, load_outputs()


def report(name: str, errors: tuple[float, float]) -> None:
    print(f"{name}: max abs {errors[0]:.3g}, relative {errors[1]:.3g}")


def test_every_reference_tensor_fills_exactly_one_bl_tensor(golden):
    model, *_ = golden
    reference = load_reference_weights()
    targets = [our_name(name) for name in reference]
    assert len(reference) == 389
    assert len(set(targets)) == len(targets) == len(model.state_dict())
    assert set(targets) == set(model.state_dict())


def test_backbones(golden):
    _, _, out, ref = golden
    report(
        "image fine",
        compare(
            "img_backbone.img_feats_list.0", out.backbone.image_fine, ref["img_backbone.img_feats_list.0"]
        ),
    )
    coarse = ref["transformer.in.img_feats"][0].T.reshape(1, -1, 24, 32)  # row-major tokens -> map
    report("image coarse", compare("transformer.in.img_feats", out.backbone.image_coarse, coarse))
    report(
        "point fine",
        compare(
            "pcd_backbone.pcd_feats_list.0", out.backbone.point_fine, ref["pcd_backbone.pcd_feats_list.0"]
        ),
    )
    report(
        "point coarse",
        compare(
            "pcd_backbone.pcd_feats_list.3", out.backbone.point_coarse, ref["pcd_backbone.pcd_feats_list.3"]
        ),
    )


def test_transformer(golden):
    _, _, out, ref = golden
    report(
        "transformer image",
        compare("transformer.out.img_feats_c", out.transformer.image, ref["transformer.out.img_feats_c"][0]),
    )
    report(
        "transformer points",
        compare("transformer.out.pcd_feats_c", out.transformer.points, ref["transformer.out.pcd_feats_c"][0]),
    )


def test_patch_pyramid_and_normalised_coarse_features(golden):
    _, _, out, ref = golden
    for s in range(3):
        key = f"img_pyramid.all_img_feats_c.{s}"
        report(f"pyramid {s}", compare(key, out.uhmm.pyramid[s], ref[key]))
    report("image tokens", compare("img_feats_c", out.uhmm.image_tokens, ref["img_feats_c"]))
    report("point nodes", compare("pcd_feats_c", out.uhmm.point_feats[0], ref["pcd_feats_c"]))


def test_point_patches(golden):
    _, _, out, ref = golden
    patches = out.point_patches
    prefix = "point_to_node_partition."
    assert np.array_equal(patches.point_to_node.numpy(), ref[prefix + "point_to_node"])
    assert np.array_equal(patches.node_sizes.numpy(), ref[prefix + "pcd_node_sizes"])
    assert np.array_equal(patches.node_masks.numpy(), ref["coarse_matching.pcd_node_masks"])
    knn, golden_knn = patches.knn_indices.numpy(), ref[prefix + "pcd_node_knn_indices"]
    assert knn.shape == golden_knn.shape
    assert np.array_equal(patches.knn_masks.numpy(), ref[prefix + "pcd_node_knn_masks"])
    # Column order may differ only where member distances tie exactly: compare rows as sets, and count.
    assert all(set(a) == set(b) for a, b in zip(knn.tolist(), golden_knn.tolist(), strict=True))
    print(f"point patches: {int((knn != golden_knn).any(1).sum())} rows ordered differently on ties")


def test_token_masks(golden):
    _, _, out, ref = golden
    assert np.array_equal(out.token_masks.numpy(), ref["coarse_matching.img_node_masks"])


def _check_coarse(coarse, ref, prefix: str = "") -> None:
    assert coarse.image_indices.tolist() == ref[prefix + "coarse_matching.img_node_corr_indices"].tolist()
    assert coarse.node_indices.tolist() == ref[prefix + "coarse_matching.pcd_node_corr_indices"].tolist()
    assert coarse.scales.tolist() == ref[prefix + "img_node_corr_levels"].tolist()
    key = prefix + "coarse_matching.node_corr_scores"
    report(f"{prefix}coarse distances", compare(key, coarse.distances, ref[key]))


def _check_fine(fine, ref, prefix: str) -> None:
    assert fine.flat_pixels(320).tolist() == ref[prefix + "img_corr_indices"].tolist()
    assert fine.point_indices.tolist() == ref[prefix + "pcd_corr_indices"].tolist()
    uv = fine.pixels.numpy()
    assert np.array_equal(uv[:, ::-1], ref[prefix + "img_corr_pixels"])  # the reference's (h, w)
    report(f"{prefix}fine scores", compare(prefix + "corr_scores", fine.scores, ref[prefix + "corr_scores"]))


def test_coarse_matches(golden):
    _, _, out, ref = golden
    assert len(out.coarse) == 84
    _check_coarse(out.coarse, ref)


def test_fine_matches_at_the_reference_threshold_are_none(golden):
    _, _, out, ref = golden
    assert len(ref["img_corr_indices"]) == 0
    assert len(out.fine) == 0 and out.pose is None


def _fine(model, out, threshold: float, coarse=None):
    config = replace(model.config.matching, fine_min_similarity=threshold)
    matcher = FineMatching(config, model.config.layout)
    patches = out.point_patches
    return matcher(
        out.coarse if coarse is None else coarse,
        out.backbone.image_fine,
        out.backbone.point_fine,
        out.points,
        patches.knn_indices,
        patches.knn_masks,
    )


def test_fine_matches_at_the_lowered_threshold(golden):
    model, _, out, ref = golden
    fine = _fine(model, out, LOW_THRESHOLD)
    assert len(fine) == 130
    _check_fine(fine, ref, "lowthr.")


def test_level2_coarse_and_fine_matches(golden):
    model, _, out, ref = golden
    token_masks = out.token_masks & (torch.arange(len(out.token_masks)) >= LEVEL2_OFFSET)
    coarse = model.coarse_matching(
        out.uhmm.scores, model.token_scales, out.point_patches.node_masks, token_masks
    )
    assert len(coarse) == 95
    _check_coarse(coarse, ref, "lvl2.")
    fine = _fine(model, out, LOW_THRESHOLD, coarse)
    assert len(fine) == 345
    _check_fine(fine, ref, "lvl2.")


@pytest.mark.parametrize("prefix", ["lowthr.", "lvl2."])
def test_pose_with_the_reference_pnp(golden, prefix):
    # The reference calls OpenCV's P3P RANSAC once (50 000 iterations, 8 px, confidence 0.99), no
    # refinement; the fixture was made with the OpenCV version this project installs.
    model, sample, out, ref = golden
    coarse = out.coarse
    if prefix == "lvl2.":
        token_masks = out.token_masks & (torch.arange(len(out.token_masks)) >= LEVEL2_OFFSET)
        coarse = model.coarse_matching(
            out.uhmm.scores, model.token_scales, out.point_patches.node_masks, token_masks
        )
    fine = _fine(model, out, LOW_THRESHOLD, coarse)
    pose = model.config.pose
    solver = PnPRansac(pose.reprojection_error, pose.iterations, pose.confidence, refine=pose.refine)
    estimate = solver(fine.pixels, fine.points, sample.intrinsics)
    assert estimate.success
    golden_pose = ref[prefix + "estimated_transform"]
    error = np.abs(estimate.transform.double().numpy() - golden_pose).max()
    print(f"{prefix}pose: max abs difference {error:.3g}")
    np.testing.assert_allclose(estimate.transform.double().numpy(), golden_pose, atol=1e-6)
