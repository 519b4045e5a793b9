"""The assembled B2-3Dnet: shapes per preset and ablation, determinism, gradients, the probe contract."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation

from b23d import build_model as package_build_model
from b23d.config import get_config
from b23d.data.sample import PairSample
from b23d.geometry import apply_transform, backproject, invert_transform, make_transform, pixel_grid
from b23d.model.b23dnet import B23DNet, build_model
from b23d.model.container import map_tensors
from b23d.model.outputs import B23DOutput, CoarseMatches, FineMatches

# Tiny widths so a forward pass takes well under a second on two cores.
TINY = dict(
    image_size=(160, 240),  # patch grids 8x12, 4x6, 2x3
    image_backbone__base_channels=16,  # the narrowest the GroupNorm rule allows (blocks: the reference's)
    image_backbone__output_channels=8,
    point_backbone__init_channels=16,
    point_backbone__widths=(64, 64, 64, 64),  # the narrowest the GroupNorm rule allows
    point_backbone__output_channels=8,
    point_backbone__neighbor_limits=(16, 16, 16, 16),
    point_backbone__max_points=3000,
    transformer__hidden=16,
    transformer__heads=2,
    uhmm__heads=2,
    uhmm__norm_groups=4,
    amam__hidden=(16, 8),
    pose__iterations=200,
)


def plane_pair(height: int = 160, width: int = 240, num_points: int = 1500, seed: int = 0) -> PairSample:
    """A camera in front of a back wall, a floor and a left wall with a 3D checker texture."""
    rng = np.random.default_rng(seed)
    focal = 0.9 * width
    intrinsics = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1.0]])
    uv = pixel_grid(height, width)
    rays = np.stack([(uv[:, 0] - intrinsics[0, 2]) / focal, (uv[:, 1] - intrinsics[1, 2]) / focal], 1)
    with np.errstate(divide="ignore"):
        to_floor = np.where(rays[:, 1] > 0, 1.0 / rays[:, 1], np.inf)
        to_wall = np.where(rays[:, 0] < 0, -1.5 / rays[:, 0], np.inf)
    depth = np.minimum(3.0, np.minimum(to_floor, to_wall))  # z of the first plane hit
    camera_points = backproject(uv, depth, intrinsics)
    image = (np.floor(camera_points / 0.25).sum(1) % 2).reshape(height, width)
    chosen = rng.choice(len(camera_points), num_points, replace=False)
    cloud_from_camera = make_transform(
        Rotation.from_rotvec(rng.normal(0, 0.1, 3)).as_matrix(), rng.normal(0, 0.3, 3)
    )
    return PairSample(
        image=torch.from_numpy(image - image.mean()).float(),
        depth=torch.from_numpy(depth.reshape(height, width)).float(),
        points=torch.from_numpy(apply_transform(cloud_from_camera, camera_points[chosen])).float(),
        intrinsics=torch.from_numpy(intrinsics).float(),
        cloud_to_image=torch.from_numpy(invert_transform(cloud_from_camera)).float(),
        scene_name="planes",
        image_file="planes/frame-000000.color.png",
    )


def tiny_model(preset: str = "synth-small", ablation: str = "full", **overrides) -> B23DNet:
    torch.manual_seed(0)
    return build_model(preset, ablation, **(TINY | overrides))


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny models run faster on one intra-op thread than on a pool fighting for two shared cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def sample() -> PairSample:
    return plane_pair()


@pytest.fixture(scope="module")
def model() -> B23DNet:
    return tiny_model()


def tensors_of(obj) -> list[torch.Tensor]:
    found: list[torch.Tensor] = []
    map_tensors(obj, lambda t: found.append(t) or t)
    return found


# --------------------------------------------------------------------------- smoke / shapes


def check_shapes(model: B23DNet, sample: PairSample, out: B23DOutput) -> None:
    config = model.config
    height, width = config.image_size
    layout = config.layout
    h, w = config.coarse_shape
    num_points, num_nodes, num_tokens = len(out.points), len(out.point_pyramid.points[-1]), layout.num_tokens
    assert out.backbone.image_coarse.shape == (1, config.image_backbone.coarse_channels, h, w)
    assert out.backbone.image_fine.shape == (1, config.image_backbone.output_channels, height, width)
    assert out.backbone.point_coarse.shape == (num_nodes, config.point_backbone.coarse_channels)
    assert out.backbone.point_fine.shape == (num_points, config.point_backbone.output_channels)
    assert out.transformer.image.shape == (h * w, config.transformer.hidden)
    assert out.transformer.points.shape == (num_nodes, config.transformer.hidden)
    assert out.scores.shape == (num_tokens, num_nodes)
    num_maps = 3 if config.uhmm.use_interaction else 1
    assert len(out.initial_scores) == num_maps
    assert torch.allclose(out.scores, torch.stack(out.initial_scores).amax(0))
    assert [tuple(m.shape[-2:]) for m in out.uhmm.pyramid] == list(layout.grid_shapes)
    # Coarse matches: valid nodes, scales from the layout, sorted.
    coarse = out.coarse
    assert isinstance(coarse, CoarseMatches)
    assert len(coarse) >= min(config.matching.coarse_min_matches, 1)
    assert bool(out.point_patches.node_masks[coarse.node_indices].all())
    assert torch.equal(coarse.scales, torch.from_numpy(layout.token_scales)[coarse.image_indices])
    assert torch.all(coarse.scores[:-1] >= coarse.scores[1:])
    # Fine matches: inside the image and inside their coarse match's patch, consistent points.
    fine = out.fine
    assert isinstance(fine, FineMatches)
    assert fine.pixels.shape == (len(fine), 2) and fine.points.shape == (len(fine), 3)
    if len(fine):
        boxes = torch.from_numpy(layout.token_boxes)[coarse.image_indices[fine.coarse_indices]]
        assert torch.all((fine.pixels >= boxes[:, :2]) & (fine.pixels < boxes[:, 2:]))
        assert torch.equal(fine.points, out.points[fine.point_indices])
        # scores are cosines; the threshold applies to 0.5 (1 + cos), strictly
        assert bool(torch.all(0.5 * (1 + fine.scores) > config.matching.fine_min_similarity))


def test_forward_shapes_synth_small(model, sample):
    check_shapes(model, sample, model.predict(sample))


@pytest.mark.parametrize("preset", ["paper-rgbdv2", "paper-7scenes"])
def test_forward_shapes_paper_presets_at_reduced_size(preset, sample):
    model = tiny_model(preset)
    assert model.config.matching == get_config(preset).matching  # the preset's own matching numbers
    check_shapes(model, sample, model.predict(sample))


@pytest.mark.parametrize("ablation", ["BL", "M1", "M2", "M3", "full"])
def test_ablations_switch_the_modules(ablation, sample):
    model = tiny_model(ablation=ablation)
    interaction, uncertainty, amam = (
        model.config.uhmm.use_interaction,
        model.config.uhmm.use_uncertainty,
        model.config.amam.enabled,
    )
    assert (model.amam is not None) == amam
    assert (model.uhmm.interaction is not None) == interaction
    out = model.train()(sample)
    check_shapes(model, sample, out)
    assert (out.amam is not None) == amam
    assert all((v is not None) == uncertainty for v in out.variance_maps)
    if amam:
        num = model.config.coarse_shape[0] * model.config.coarse_shape[1] + len(out.point_pyramid.points[-1])
        assert out.amam.logits.shape == (num, 2)
    if uncertainty:
        assert [tuple(v.shape) for v in out.variance_maps] == list(model.config.layout.grid_shapes)


def test_package_build_model_delegates():
    model = package_build_model("synth-small", "M1", **TINY)
    assert isinstance(model, B23DNet) and model.config.ablation == "M1"


# --------------------------------------------------------------------------- modes, determinism


def test_predict_is_deterministic_and_restores_the_mode(model, sample):
    model.train()
    first, second = model.predict(sample), model.predict(sample)
    assert model.training
    assert torch.equal(first.scores, second.scores)
    assert torch.equal(first.coarse.image_indices, second.coarse.image_indices)
    assert torch.equal(first.fine.pixels, second.fine.pixels)
    assert first.amam is None  # inference does not run AMAM
    assert first.pose_estimate is not None  # eval mode runs PnP + RANSAC
    assert all(not t.requires_grad for t in tensors_of(first))


def test_training_mode_samples_the_uncertainty(model, sample):
    model.train()
    torch.manual_seed(1)
    first = model(sample)
    torch.manual_seed(2)
    second = model(sample)
    assert not torch.equal(first.scores, second.scores)  # reparameterised samples differ
    assert first.pose is None and first.pose_estimate is None  # no RANSAC in training
    assert first.amam is not None


@pytest.mark.parametrize("gamma", [15.0, -170.0])
def test_untrained_model_starts_at_the_uncertainty_hinge(gamma, sample):
    # The variance conv's weights start near zero, so every patch sits at L_sig's hinge: total entropy
    # gamma, L_sig ~ 0 (a start below it made Adam overshoot to variances that stall the matching).
    model = tiny_model(uhmm__gamma=gamma)
    out = model.predict(sample)
    assert abs(out.uhmm.entropies.sum().item() - gamma) < 0.5


def test_estimate_pose_flag(sample):
    out = tiny_model(estimate_pose=False).predict(sample)
    assert out.pose_estimate is None and out.pose is None


# --------------------------------------------------------------------------- gradients


def test_every_parameter_gets_a_gradient(model, sample):
    model.train()
    model.zero_grad()
    out = model(sample)
    loss = (
        out.scores.square().mean()
        + out.backbone.image_fine.square().mean()
        + out.backbone.point_fine.square().mean()
        + F.cross_entropy(out.amam.logits, out.amam.labels)
        + out.entropies.sum()
    )
    loss.backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None]
    assert missing == []
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())


def test_domain_loss_gradient_is_reversed_into_the_transformer(model, sample):
    """The GRL flips the domain loss's gradient on the transformer, the classifier's stays as is."""
    model.train()
    weight = model.transformer.image_proj.weight
    grads = []
    for lambda_ in (1.0, -1.0):
        model.zero_grad()
        model.amam.grl.lambda_ = lambda_
        torch.manual_seed(0)
        out = model(sample)
        F.cross_entropy(out.amam.logits, out.amam.labels).backward()
        grads.append(weight.grad.clone())
    model.amam.grl.lambda_ = model.config.amam.grl_lambda
    assert grads[0].abs().sum() > 0
    assert torch.allclose(grads[0], -grads[1], atol=1e-6)


# --------------------------------------------------------------------------- probe contract


def test_hooks_see_what_the_output_holds(model, sample):
    model.train()
    captured: dict[str, object] = {}
    names = ["image_backbone", "point_backbone", "transformer", "amam", "uhmm", "coarse_matching"]
    names += ["fine_matching"]
    handles = [
        getattr(model, name).register_forward_hook(
            lambda _m, _i, output, name=name: captured.__setitem__(name, output)
        )
        for name in names
    ]
    try:
        out = model(sample, match_fine=True)  # training mode skips fine matching unless asked
    finally:
        for handle in handles:
            handle.remove()
    assert captured["image_backbone"][0] is out.backbone.image_coarse
    assert captured["image_backbone"][1] is out.backbone.image_fine
    assert captured["point_backbone"].coarse is out.backbone.point_coarse
    assert captured["point_backbone"].fine is out.backbone.point_fine
    assert captured["transformer"][0] is out.transformer.image
    assert captured["transformer"][1] is out.transformer.points
    assert captured["amam"] is out.amam
    assert captured["uhmm"] is out.uhmm
    assert captured["coarse_matching"] is out.coarse
    assert captured["fine_matching"] is out.fine


def test_pose_estimator_hook_sees_the_pose(model, sample):
    captured = {}
    handle = model.pose_estimator.register_forward_hook(
        lambda _m, _i, output: captured.setdefault("p", output)
    )
    try:
        out = model.predict(sample)
    finally:
        handle.remove()
    assert captured["p"] is out.pose_estimate


def test_detach_cpu_drops_the_graph(model, sample):
    model.train()
    out = model(sample)
    assert any(t.requires_grad for t in tensors_of(out))
    kept = out.detach().cpu()
    assert all(not t.requires_grad for t in tensors_of(kept))
    assert torch.equal(kept.scores, out.scores.detach())
    assert kept.layout == out.layout


# --------------------------------------------------------------------------- exceptions, edge cases


def test_wrong_image_size_is_a_clear_error(model, sample):
    bad = dataclasses.replace(sample, image=sample.image[:80])
    with pytest.raises(ValueError, match=r"planes/frame-000000.color.png.*\(160, 240\)"):
        model.predict(bad)


def test_empty_cloud_is_a_clear_error(model, sample):
    with pytest.raises(ValueError, match="non-empty"):
        model.predict(dataclasses.replace(sample, points=torch.zeros(0, 3)))


def test_large_cloud_is_subsampled_deterministically(sample):
    model = tiny_model(point_backbone__max_points=1000)
    first, second = model.predict(sample), model.predict(sample)
    assert len(first.points) == 1000
    assert torch.equal(first.point_input_indices, second.point_input_indices)
    assert torch.equal(first.points, sample.points[first.point_input_indices])
    small = dataclasses.replace(sample, points=sample.points[:900])
    out = model.predict(small)
    assert out.point_input_indices is None and len(out.points) == 900


def test_state_dict_holds_only_weights_and_round_trips(model, sample):
    keys = set(model.state_dict())
    assert not any(k.endswith(("token_coords", "token_scales", "token_pixels")) for k in keys)
    copy = tiny_model()
    copy.load_state_dict(model.state_dict())
    assert torch.equal(copy.predict(sample).scores, model.predict(sample).scores)


# --------------------------------------------------------------------------- overfitting one pair


# A 2000-point fragment is sparse for 5 cm voxels (nodes would hold ~4 points): double every radius.
OVERFIT = {
    "point_backbone__max_points": 2000,
    "point_backbone__voxel_size": 0.1,
    "point_backbone__init_radius": 0.125,
    "point_backbone__init_sigma": 0.1,
}


@pytest.fixture(scope="module")
def overfit_run(tiny_prepared, tiny_model_overrides) -> dict:
    """150 Adam steps on one generated pair; losses and match quality before and after."""
    from b23d.data.dataset import PairDataset
    from b23d.losses.total import B23DLoss
    from b23d.metrics import inlier_ratio, patch_inlier_ratio

    model = tiny_model(**(tiny_model_overrides | OVERFIT))
    config = model.config
    pair = PairDataset(tiny_prepared, "train", image_size=config.image_size, max_points=2000)[0]
    criterion = B23DLoss(config)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    generator = torch.Generator().manual_seed(0)

    def match_quality() -> tuple[float, float]:
        # An untrained net's fine features rarely pass the threshold: count weaker matches too.
        model.fine_matching.threshold = 0.65  # 0.5 (1 + cos) > 0.65: cos > 0.3
        out = model.predict(pair)
        model.fine_matching.threshold = config.matching.fine_min_similarity
        fine = inlier_ratio(
            out.fine.pixels, out.fine.points, pair.depth, pair.intrinsics, pair.cloud_to_image
        )
        patch_targets, _ = criterion.targets(out, pair)
        return fine, patch_inlier_ratio(out.coarse.image_indices, out.coarse.node_indices, patch_targets)

    before = match_quality()
    history = []
    model.train()
    for _ in range(150):
        optimizer.zero_grad()
        terms = criterion(model(pair), pair, generator=generator)
        terms.total.backward()
        optimizer.step()
        history.append([terms.total.item(), terms.coarse.item(), terms.fine.item()])
    after = match_quality()
    return {
        "first": history[0],
        "last": np.mean(history[-10:], axis=0).tolist(),  # (total, coarse, fine)
        "fine_ir": (before[0], after[0]),
        "patch_ir": (before[1], after[1]),
    }


@pytest.mark.slow
def test_overfitting_one_pair_lowers_the_loss_and_improves_patch_matches(overfit_run):
    first, last = overfit_run["first"], overfit_run["last"]
    # The two circle losses; the total also holds L_d, which the adversary keeps near log 2. Measured on
    # the reference architecture: coarse + fine 2.87 -> 1.45.
    assert last[1] + last[2] <= 0.6 * (first[1] + first[2]), overfit_run
    assert last[1] < first[1] and last[2] < first[2], overfit_run  # coarse and fine circle losses
    assert overfit_run["patch_ir"][1] > overfit_run["patch_ir"][0], overfit_run


@pytest.mark.slow
def test_overfitting_one_pair_raises_the_fine_inlier_ratio(overfit_run):
    # Measured: 0.0 -> 0.09 in 150 steps (it stayed at 0 while L_sig's floor noise was std 0.26).
    assert overfit_run["fine_ir"][1] > overfit_run["fine_ir"][0] + 0.02, overfit_run


@pytest.mark.parametrize("variant", ["paper", "released"])
def test_fine_heads_are_exactly_the_parameters_only_the_fine_features_depend_on(sample, variant):
    """What ``--fine-lr-scale`` speeds up: found by autograd, not by name."""
    model = tiny_model(variant=variant).train()
    backbone = model(sample).backbone
    params = dict(model.named_parameters())

    def reached(total: torch.Tensor) -> set[str]:
        grads = torch.autograd.grad(total, list(params.values()), retain_graph=True, allow_unused=True)
        return {name for name, g in zip(params, grads, strict=True) if g is not None and bool(g.any())}

    fine = reached(backbone.image_fine.sum() + backbone.point_fine.sum())
    coarse = reached(backbone.image_coarse.sum() + backbone.point_coarse.sum())
    heads = {name for name, p in params.items() if any(p is q for q in model.fine_head_parameters())}
    assert heads and heads == fine - coarse


def test_training_mode_skips_fine_matching_unless_asked(model, sample):
    model.train()
    try:
        skipped, asked = model(sample), model(sample, match_fine=True)
    finally:
        model.eval()
    assert len(skipped.fine) == 0 and skipped.fine.pixels.shape == (0, 2)
    assert len(asked.fine) > 0 and len(model.predict(sample).fine) > 0
