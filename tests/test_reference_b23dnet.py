"""Variant "released" is the authors' released B2-3Dnet code: its fixture's weights, imported, reproduce its
forward pass and losses stage by stage, in the deterministic "mean" run and the "noise" run.

The fixture (tests/data/reference_b23dnet, PROVENANCE.md) holds the released model's reduced-width random
weights and its outputs on the 2D3D-MATR fixture's pair. The "mean" run replaces dropout by the identity
and the sample by the mean (our eval mode with ``uhmm.sample_at_eval`` off); the "noise" run recorded the
released code's dropout masks and eps, injected here (:meth:`ReleasedUHMM.injected`). Floats agree within
``reference_fixture.compare``'s tolerance (1e-4 of the largest golden value, plus float16 storage rounding);
indices, masks and matches exactly; scalars within 1e-5 relative. ``pytest -s`` prints the errors
(docs/REFERENCE.md reports them).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from b23d.geometry import apply_transform, backproject, make_transform, project
from b23d.losses.coarse_loss import coarse_loss
from b23d.losses.targets import FineTargets, PatchTargets
from b23d.losses.total import B23DLoss
from b23d.model.amam import domain_loss
from b23d.model.b23dnet import B23DNet
from b23d.model.coarse_matching import mutual_topk_mask
from b23d.model.released_uncertainty import ReleasedDraws
from b23d.model.score_maps import patch_distances
from b23d.released_import import convert_released_state, read_released_state, released_to_ours
from tests.support.reference_b23dnet import (
    fixture_config,
    golden_config,
    load_outputs,
    load_train_gt,
    write_released_weights,
)
from tests.support.reference_fixture import compare, reference_pyramid, reference_sample

RUNS = ("mean", "noise")


def report(name: str, errors: tuple[float, float]) -> None:
    print(f"{name}: max abs {errors[0]:.3g}, relative {errors[1]:.3g}")


def scalar(name: str, ours: torch.Tensor | float, golden: np.ndarray) -> None:
    ours, golden = float(ours), float(golden)
    error = abs(ours - golden)
    print(f"{name}: {ours:.7g} (golden {golden:.7g}), abs {error:.3g}")
    assert error <= 1e-5 * max(abs(golden), 1e-3), name


def report_float16(name: str, ours: torch.Tensor, golden: np.ndarray) -> None:
    """The error once ours is rounded to float16 as the fixture stored it (what is left of the storage)."""
    rounded = ours.detach().numpy().astype(np.float16).astype(np.float32)
    print(f"{name}, ours rounded to float16: max abs {np.abs(rounded - golden.astype(np.float32)).max():.3g}")


def draws(ref: dict[str, np.ndarray]) -> list[ReleasedDraws]:
    return [
        ReleasedDraws(
            torch.from_numpy(ref[f"noise.uhmm.i{level}_dropout_mask"]),
            torch.from_numpy(ref[f"noise.uhmm.all_img_feats_c_{level}_sample"]),
        )
        for level in (0, 1)
    ]


@pytest.fixture(scope="module")
def golden(tmp_path_factory):
    config = golden_config()
    path = write_released_weights(tmp_path_factory.mktemp("b23dnet"))  # the authors' file, byte for byte
    state, _ = read_released_state(path)
    model = B23DNet(config)
    model.load_state_dict(convert_released_state(state, config, path)[0], strict=True)
    model.eval()
    ref = load_outputs()
    calls: list = []
    blocks: list = []
    model.uhmm.interaction.register_forward_hook(lambda m, args, out: calls.append(out))
    model.uhmm.interaction.layers[0].register_forward_hook(lambda m, args, out: blocks.append(out))
    outputs = {}
    for run in RUNS:
        calls.clear()
        blocks.clear()
        with torch.no_grad():
            if run == "noise":
                with model.uhmm.injected(draws(ref)):
                    out = model(reference_sample(), reference_pyramid())
            else:
                out = model(reference_sample(), reference_pyramid())
        outputs[run] = (out, list(calls), list(blocks))
    return model, state, outputs, ref


def test_every_released_tensor_fills_exactly_one_of_ours(golden):
    model, state, *_ = golden
    targets = [released_to_ours(name) for name in state]
    assert len(state) == 505 == len(model.state_dict())
    assert len(set(targets)) == len(targets) and set(targets) == set(model.state_dict())


def test_stages_shared_by_both_runs(golden):
    _, _, outputs, ref = golden
    out = outputs["mean"][0]
    noise = outputs["noise"][0]
    transformer = {"img_feats_c": out.transformer.image, "pcd_feats_c": out.transformer.points}
    for name, ours in transformer.items():  # the fusion transformer's image tokens and nodes
        key = f"transformer.out.{name}"
        report(key, compare(key, ours, ref[key][0]))
    for s in range(3):
        key = f"img_pyramid.all_img_feats_c.{s}"
        report(f"pyramid {s}", compare(key, out.uhmm.pyramid[s], ref[key]))
    report("img_feats_c", compare("img_feats_c", out.uhmm.image_tokens, ref["img_feats_c"]))
    report("q1", compare("q1", out.uhmm.point_feats[0], ref["q1"]))
    for level in (0, 1):
        mean, variance = out.uhmm.means[level].flatten(), out.uhmm.variances[level].flatten()
        layer = golden[0].uhmm.uncertainty[str(level)]  # its raw convolution output, recomputed
        with torch.no_grad():
            raw = layer(out.uhmm.pyramid[level]).raw_variance.flatten()
        report(f"mean {level}", compare(f"uhmm.i{level}_mu1", mean, ref[f"uhmm.i{level}_mu1"]))
        report(f"variance conv {level}", compare(f"uhmm.i{level}_sig", raw, ref[f"uhmm.i{level}_sig"]))
        report(f"variance {level}", compare(f"uhmm.i{level}_sig2", variance, ref[f"uhmm.i{level}_sig2"]))
        compare(f"uhmm.i{level}_sig2sqrt", variance.sqrt(), ref[f"uhmm.i{level}_sig2sqrt"])
        scalar(f"entropy {level}", out.entropies[level], ref[f"entropy{level}"])
        assert torch.equal(out.entropies[level], noise.entropies[level])
    assert np.array_equal(out.token_masks.numpy(), ref["coarse_matching.img_node_masks"])
    assert np.array_equal(out.point_patches.node_masks.numpy(), ref["coarse_matching.pcd_node_masks"])
    rows, cols = out.token_masks, out.point_patches.node_masks
    s1 = patch_distances(out.uhmm.initial_scores[0])[rows][:, cols]
    report("s_1", compare("coarse_matching.score_mat1", s1, ref["coarse_matching.score_mat1"]))
    report_float16("s_1", s1, ref["coarse_matching.score_mat1"])


@pytest.mark.parametrize("run", RUNS)
def test_uncertainty_tokens(golden, run):
    _, _, outputs, ref = golden
    out = outputs[run][0]
    for level in (0, 1):
        key = f"{run}.uhmm.all_img_feats_c_{level}"
        report(f"{run} tokens {level}", compare(key, out.uhmm.interaction_tokens[level], ref[key]))
        if run == "mean":  # every token is the mean after the identity dropout
            compare(
                f"{run}.uhmm.i{level}_mu2",
                out.uhmm.interaction_tokens[level][0],
                ref[f"{run}.uhmm.i{level}_mu2"],
            )


@pytest.mark.parametrize("run", RUNS)
def test_shared_interaction_calls(golden, run):
    _, _, outputs, ref = golden
    out, calls, blocks = outputs[run]
    assert len(calls) == 2 and len(blocks) == 4  # one module, two calls; block 0 updates image then points
    for k, (img, pts) in enumerate(calls):
        prefix = f"{run}.crosstransformer.call{k}"
        report(f"{prefix} image", compare(f"{prefix}.out.img_feats", img, ref[f"{prefix}.out.img_feats"][0]))
        report(f"{prefix} points", compare(f"{prefix}.out.pcd_feats", pts, ref[f"{prefix}.out.pcd_feats"][0]))
        compare(f"{prefix}.block0.img_tokens", blocks[2 * k], ref[f"{prefix}.block0.img_tokens"][0])
        compare(f"{prefix}.block0.pcd_tokens", blocks[2 * k + 1], ref[f"{prefix}.block0.pcd_tokens"][0])
    report(f"{run} q2", compare(f"{run}.q2", out.uhmm.point_feats[1], ref[f"{run}.q2"]))
    report(f"{run} q3", compare(f"{run}.q3", out.uhmm.point_feats[2], ref[f"{run}.q3"]))


@pytest.mark.parametrize("run", RUNS)
def test_fused_score_map_and_coarse_matches(golden, run):
    model, _, outputs, ref = golden
    out = outputs[run][0]
    rows, cols = out.token_masks, out.point_patches.node_masks
    fused = patch_distances(out.scores)[rows][:, cols]  # the max of the three distances
    report(
        f"{run} fused map",
        compare(f"{run}.coarse_matching.score_mat", fused, ref[f"{run}.coarse_matching.score_mat"]),
    )
    report_float16(f"{run} fused map", fused, ref[f"{run}.coarse_matching.score_mat"])
    # Mutual top-k candidates, in the masked row / column indices, row-major.
    k = model.config.matching.coarse_topk
    cand_rows, cand_cols = torch.nonzero(mutual_topk_mask(-fused, k, k), as_tuple=True)
    prefix = f"{run}.coarse_matching"
    assert cand_rows.tolist() == ref[f"{prefix}.candidates.img_indices"].tolist()
    assert cand_cols.tolist() == ref[f"{prefix}.candidates.pcd_indices"].tolist()
    compare(f"{prefix}.candidates.scores", fused[cand_rows, cand_cols], ref[f"{prefix}.candidates.scores"])
    coarse = out.coarse
    assert coarse.image_indices.tolist() == ref[f"{prefix}.img_node_corr_indices"].tolist()
    assert coarse.node_indices.tolist() == ref[f"{prefix}.pcd_node_corr_indices"].tolist()
    assert coarse.scales.tolist() == ref[f"{run}.img_node_corr_levels"].tolist()
    report(
        f"{run} coarse distances",
        compare(f"{prefix}.node_corr_scores", coarse.distances, ref[f"{prefix}.node_corr_scores"]),
    )
    print(f"{run}: {len(coarse)} coarse matches, indices exact")


@pytest.mark.parametrize("run", RUNS)
def test_fine_matches(golden, run):
    _, _, outputs, ref = golden
    fine = outputs[run][0].fine
    assert len(fine) == len(ref[f"{run}.img_corr_indices"]) == {"mean": 62, "noise": 50}[run]
    assert fine.flat_pixels(320).tolist() == ref[f"{run}.img_corr_indices"].tolist()
    assert fine.point_indices.tolist() == ref[f"{run}.pcd_corr_indices"].tolist()
    assert np.array_equal(
        fine.pixels.numpy()[:, ::-1], ref[f"{run}.img_corr_pixels"]
    )  # the reference's (h, w)
    compare(f"{run}.pcd_corr_points", fine.points, ref[f"{run}.pcd_corr_points"])
    report(f"{run} fine scores", compare(f"{run}.corr_scores", fine.scores, ref[f"{run}.corr_scores"]))


def _opencv_pose(fine, intrinsics: torch.Tensor) -> np.ndarray:
    """The released eval.py's call: cv2.solvePnPRansac, P3P, 50 000 iterations, 8 px, confidence 0.99."""
    found, rvec, tvec, _ = cv2.solvePnPRansac(
        fine.points.double().numpy(),
        fine.pixels.double().numpy(),
        intrinsics.double().numpy(),
        None,
        iterationsCount=50000,
        reprojectionError=8.0,
        confidence=0.99,
        flags=cv2.SOLVEPNP_P3P,
    )
    assert found
    return make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())


@pytest.mark.parametrize("run", RUNS)
def test_pose(golden, run):
    _, _, outputs, ref = golden
    out = outputs[run][0]
    golden_pose = ref[f"{run}.estimated_transform"]
    np.testing.assert_allclose(_opencv_pose(out.fine, reference_sample().intrinsics), golden_pose, atol=1e-6)
    if run == "mean":
        error = np.abs(out.pose.double().numpy() - golden_pose).max()
        print(f"{run} pose: max abs difference {error:.3g}")
        assert error <= 1e-6
    else:
        # The same RANSAC pose keeps 2 of 50 matches within 8 px: our PnP step reports a failure below
        # 4 final-pose inliers (b23d.model.pose), the released eval.py keeps the pose.
        assert out.pose is None and "2 final-pose inliers" in out.pose_estimate.failure


def _patch_targets(ref: dict[str, np.ndarray]) -> PatchTargets:
    def t(key: str) -> torch.Tensor:
        return torch.from_numpy(ref[key])

    return PatchTargets(
        t("gt_img_node_corr_indices"),
        t("gt_pcd_node_corr_indices"),
        t("gt_node_corr_min_overlaps"),
        t("gt_img_node_corr_overlaps"),
        t("gt_pcd_node_corr_overlaps"),
        num_tokens=int(ref["img_num_nodes"]),
        num_nodes=int(ref["pcd_num_nodes"]),
    )


def _fine_targets(ref: dict[str, np.ndarray], points: torch.Tensor) -> FineTargets:
    """The fixture's training correspondences, subsampled as its loss did (``loss.fine_sel_indices``)."""
    gt, sample = load_train_gt(), reference_sample()
    uv = gt["train_gt.img_corr_pixels"][:, ::-1].copy()  # (h, w) -> (u, v)
    point_index = gt["train_gt.pcd_corr_indices"]
    intrinsics = sample.intrinsics.double().numpy()
    depth = sample.depth.double().numpy()[uv[:, 1], uv[:, 0]]
    camera = apply_transform(sample.cloud_to_image.double().numpy(), points.double().numpy()[point_index])
    projected, _ = project(camera, intrinsics)
    targets = FineTargets(
        pixels=torch.from_numpy(uv),
        point_indices=torch.from_numpy(point_index),
        pixel_points=torch.from_numpy(backproject(uv.astype(np.float64), depth, intrinsics)).float(),
        point_points=torch.from_numpy(camera).float(),
        point_pixels=torch.from_numpy(projected).float(),
        image_width=320,
    )
    return targets.select(torch.from_numpy(ref["loss.fine_sel_indices"]))


@pytest.mark.parametrize("run", RUNS)
def test_losses_on_the_fixtures_ground_truth(golden, run):
    model, _, outputs, ref = golden
    out = outputs[run][0]
    patches = _patch_targets(ref)
    assert np.array_equal(patches.max_overlaps.numpy(), ref["gt_node_corr_max_overlaps"])
    terms = B23DLoss(model.config)(out, reference_sample(), targets=(patches, _fine_targets(ref, out.points)))
    scalar(f"{run} loss.circle", terms.coarse, ref[f"{run}.loss.circle"])
    scalar(f"{run} loss.lsig0 + lsig1", terms.sigma, ref["loss.lsig0"] + ref["loss.lsig1"])
    scalar(f"{run} loss.coarse", terms.coarse + terms.sigma, ref[f"{run}.loss.coarse"])
    scalar(f"{run} loss.fine", terms.fine, ref["loss.fine"])
    scalar(f"{run} loss.total", terms.total, ref[f"{run}.loss.total"])
    assert terms.fine_recall == float(ref["loss.fine_recall"])
    # The coarse loss sees every patch: the same value from coarse_loss without a mask.
    direct = coarse_loss(out.uhmm.coarse_loss_scores, patches, model.config.loss, reference_padding=True)
    assert direct.num_positives == fixture_config()["golden_run"]["losses"]["circle_pos_pairs"]
    assert direct.num_negatives == fixture_config()["golden_run"]["losses"]["circle_neg_pairs"]


def test_domain_classifier_on_the_pyramid_tokens(golden):
    model, _, outputs, ref = golden
    out = outputs["mean"][0]
    with torch.no_grad():
        amam = model.amam(*model.amam_inputs(out.transformer, out.uhmm))
    tokens = out.uhmm.image_tokens.shape[0]
    # Ours lists the image tokens first; the released code the point nodes (label 0) first.
    logits = torch.cat([amam.logits[tokens:], amam.logits[:tokens]])
    labels = torch.cat([amam.labels[tokens:], amam.labels[:tokens]])
    report("class_preds", compare("class_preds", logits, ref["class_preds"]))
    assert np.array_equal(labels.numpy(), ref["all_labels"])
    scalar("loss.classification", domain_loss(amam.logits, amam.labels), ref["loss.classification"])


@pytest.mark.skipif(
    torch.__version__ != fixture_config()["golden_run"]["versions"]["torch"],
    reason="torch's CPU generator draws of another version may differ",
)
def test_the_seeded_draws_are_the_released_codes(golden):
    # The noise run seeded torch with 1 at the start of the forward; with sample_at_eval on, our layers
    # draw the same four times in the same order, so the same seed gives the same run without injection.
    model, _, _, ref = golden
    noisy = B23DNet(golden_config(uhmm__sample_at_eval=True))
    noisy.load_state_dict(model.state_dict())
    noisy.eval()
    torch.manual_seed(1)
    with torch.no_grad():
        out = noisy(reference_sample(), reference_pyramid())
    for level in (0, 1):
        key = f"noise.uhmm.all_img_feats_c_{level}"
        compare(key, out.uhmm.interaction_tokens[level], ref[key])
    assert out.coarse.image_indices.tolist() == ref["noise.coarse_matching.img_node_corr_indices"].tolist()
    assert out.coarse.node_indices.tolist() == ref["noise.coarse_matching.pcd_node_corr_indices"].tolist()
