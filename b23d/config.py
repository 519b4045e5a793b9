"""Typed, frozen configuration of B2-3Dnet: named presets, the paper's ablations, JSON round trip.

Presets:

- ``paper-rgbdv2`` / ``paper-7scenes``: the paper's setting on RGB-D Scenes V2 / 7-Scenes, with the numbers
  of the 2D3D-MATR code B2-3Dnet is built on (docs/DESIGN.md section 3). The paper gives neither the
  uncertainty threshold gamma nor the GRL lambda (only the range 0.001-0.1 for lambda); the values here
  (gamma 10 / 15, lambda 0.003 / 0.01) are those of the authors' released code. ``synth-small`` measures
  its own (gamma -170, lambda 0.001; see its comments).
- ``synth-small``: a narrow network on 240x320 images and <= 8k points, sized for a CPU training step of
  about half a second; for the synthetic scenes, tests and the debugger.

Ablations (the paper's Figure 4a): ``BL`` (2D3D-MATR: no interaction stage, no uncertainty, no AMAM),
``M1`` (interaction stage), ``M2`` (interaction + uncertainty = UHMM), ``M3`` (interaction + AMAM) and
``full``; ``custom`` accepts any combination of the three switches.

Variants: ``variant="paper"`` (the default, every preset) is our reading of the paper; ``variant="released"``
is the authors' released code (Czx-ustc/B23Dnet@034054b, docs/REFERENCE.md), forward pass and losses.
Where the released code departs from the paper, :data:`RELEASED_DEPARTURES` names each departure, the
line of the paper the paper variant follows, the line of the released code the released variant follows,
and the field that carries it. ``get_config(..., variant="released")`` (CLI: ``--override variant=released``)
sets every one of those fields to the released code's value for the preset (:func:`released_updates`);
validation refuses a released config whose structural switches say otherwise. The switches:

- ``variant``: the released variant builds :class:`b23d.model.released_uhmm.ReleasedUHMM` (one Gaussian
  per level from a map-sized variance convolution, one shared 6-layer interaction module, the score map on
  the raw pyramid tokens), gives AMAM the pyramid tokens, and its loss takes one L_sig hinge per level and
  the coarse loss on every patch with 2D3D-MATR's circle-loss padding;
- ``UHMMConfig.score_reduce="min_similarity"`` (the max of distances), ``UHMMConfig.uncertainty_scales=(0,
  1)``, ``UHMMConfig.mean_mode="global"``, ``UHMMConfig.entropy_with_e=False``,
  ``LossConfig.domain_weight=0.0`` (L_d logged, not backpropagated);
- ``UHMMConfig.variance_activation="relu"``, ``UHMMConfig.level2_interaction=True`` and
  ``MatchingConfig.coarse_max_distance=0.8`` (the RGB-D V2 folder);
- ``UHMMConfig.sample_at_eval``: the released code's dropout and sampling at eval time. Off by default
  (only the released variant accepts it on); off, an eval forward is deterministic (dropout is the
  identity, the sample is the mean: the fixture's "mean" run); on, two eval forwards differ unless torch's
  generator is seeded the same before each (one seed gives bitwise-equal outputs on one machine; the
  four draws come in the order dropout 0, sample 0, dropout 1, sample 1). Training always draws.

``UHMMConfig.mean_mode="global"`` is refused in the paper variant, whose score map is built from the
uncertainty features: every level-0 / level-1 row would be the level's mean.

Overrides address nested fields as ``section__field`` keyword arguments (``transformer__hidden=64``) or
dotted keys (``{"transformer.hidden": 64}``), e.g. ``get_config("synth-small", image_size=(120, 160))``.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from b23d.model.image_patches import ImagePatchLayout
from b23d.model.norm import reference_groups


@dataclass(frozen=True)
class ImageBackboneConfig:
    """2D3D-MATR's ResNet-FPN on the grayscale image, :class:`b23d.model.image_backbone.ImageBackbone`."""

    in_channels: int = 1
    base_channels: int = 128  # the 1/2 stage; the 1/4 and 1/8 stages are 2x and 4x as wide
    output_channels: int = 128  # full-resolution fine features
    num_blocks: tuple[int, int, int] = (2, 2, 2)  # residual blocks per stage (reference: 2, 2, 2)

    def __post_init__(self) -> None:
        try:
            reference_groups(self.base_channels)
        except ValueError as error:
            raise ValueError(f"image_backbone.base_channels {self.base_channels}: {error}") from None
        if len(self.num_blocks) != 3 or min(self.num_blocks) < 1:
            raise ValueError(f"image_backbone.num_blocks: expected three counts >= 1, got {self.num_blocks}")
        if self.in_channels < 1 or self.output_channels < 1:
            raise ValueError("image_backbone.in_channels and output_channels must be >= 1")

    @property
    def coarse_channels(self) -> int:
        """Channels of the coarse map (the 1/8 decoder map, resized to the coarse patch grid)."""
        return 4 * self.base_channels


@dataclass(frozen=True)
class PointBackboneConfig:
    """KPConv-FPN and its point pyramid (radii and voxels double per stage), as 2D3D-MATR's.

    GroupNorm groups follow the reference rule (:mod:`b23d.model.norm`), so every width and the residual
    blocks' middle width (a quarter of each stage width) must be a multiple of 2 and at least 16.
    """

    in_channels: int = 1  # a constant-1 feature: geometry only
    num_stages: int = 4
    voxel_size: float = 0.05  # first subsampling; level 0 is the raw points, the last level the nodes
    init_radius: float = 0.0625  # neighbour search / kernel radius at level 0 (2.5 base voxels of 0.025 m)
    init_sigma: float = 0.05  # kernel point influence at level 0 (2 base voxels)
    kernel_size: int = 15
    max_points: int = 30000  # a larger input cloud is subsampled to this many points
    # Per-level neighbour caps. The reference calibrates them on its training set at start-up and stores
    # them nowhere; these are calibrate_neighbor_limits on the 2D3D-MATR demo pair at 30k points.
    # Recalibrate on your data (b23d import --calibrate-on) for the reference's behaviour there.
    neighbor_limits: tuple[int, ...] = (19, 48, 50, 39)
    init_channels: int = 64  # width of the first KPConv block
    widths: tuple[int, ...] = (128, 256, 512, 1024)  # encoder channels per stage (reference: init * 2^(l+1))
    output_channels: int = 128  # fine features on the level-0 points

    @property
    def coarse_channels(self) -> int:
        return self.widths[-1]


@dataclass(frozen=True)
class TransformerConfig:
    """Fourier positional encoding and self/cross attention on coarse image and point features."""

    hidden: int = 256
    heads: int = 4
    blocks: tuple[str, ...] = ("self", "cross") * 3
    pe_frequencies: int = 10  # L in sin/cos(2^l pi x), l < L
    ffn_ratio: int = 2
    dropout: float = 0.0


@dataclass(frozen=True)
class UHMMConfig:
    """Uncertainty-aware Hierarchical Matching Module (:class:`b23d.model.uhmm.UHMM`)."""

    patch_size: int = 20  # scale-s patches are patch_size * 2^s pixels wide; the reference: H / 24
    patch_pixel_stride: int = 2  # a patch's pixels for fine matching and ground truth: every 2nd row / col
    num_scales: int = 3
    use_interaction: bool = True
    use_uncertainty: bool = True
    # L_sig threshold; not in the paper, the released code's value. Its meaning depends on the width D and
    # the number of layers: the per-channel variance floor is hinge_variance(gamma, D, layers).
    gamma: float = 10.0
    variance_eps: float = 1e-6  # added after the softplus so variances never reach zero
    variance_kernel: int = 3  # conv predicting the variance
    mean_kernel: int = 1  # 1: the mean is the patch feature itself; k: its k x k local average
    heads: int = 4  # interaction-stage cross-attention heads
    norm_groups: int = 32  # GroupNorm groups of the patch pyramid CNN
    score_reduce: str = "max_similarity"  # paper; "min_similarity" is the released code's max distance
    uncertainty_scales: tuple[int, ...] = (0, 1, 2)  # paper: every scale; released code: (0, 1)
    mean_mode: str = "patch"  # paper reading: per patch; "global": the level's mean (variant "released" only)
    entropy_with_e: bool = True  # q = 0.5 log det(2 pi e Sigma); the released code omits the e
    # Variant "released" only (RELEASED_DEPARTURES):
    variance_activation: str = "softplus"  # "relu": the RGB-D V2 folder's relu(x) + 1e-6
    level2_interaction: bool = False  # RGB-D V2 folder: q4 = f(raw level-2 tokens, q3) at test
    sample_at_eval: bool = False  # dropout and sampling also in eval mode (nondeterministic, see above)


@dataclass(frozen=True)
class AMAMConfig:
    """Adversarial Modal Alignment Module: GRL then a {hidden..., 2} domain classifier (training only)."""

    enabled: bool = True
    grl_lambda: float = 0.003  # not in the paper (range 0.001-0.1 only); the released code's value
    hidden: tuple[int, ...] = (128, 64)


@dataclass(frozen=True)
class MatchingConfig:
    """Test-time coarse (patch) and fine (pixel-point) matching."""

    coarse_topk: int = 5
    coarse_max_distance: float = 0.85  # on sqrt(2 - 2 cos)
    coarse_min_matches: int = 96  # the best mutual candidates kept even above the distance threshold
    fine_topk: int = 2
    fine_min_similarity: float = 0.75  # on 0.5 (1 + cos) of the fine features, strictly above (reference)
    node_max_points: int = 128  # points per node patch (point-to-node partition)
    node_min_points: int = 5  # a node is valid when it holds MORE than this many points


@dataclass(frozen=True)
class CircleLossConfig:
    positive_margin: float = 0.1
    negative_margin: float = 1.4
    positive_optimal: float = 0.1
    negative_optimal: float = 1.4
    log_scale: float = 40.0


@dataclass(frozen=True)
class LossConfig:
    """Weights of L = L_coarse + L_fine + L_sig + L_d, circle-loss settings (docs/DESIGN.md section 3)."""

    coarse_weight: float = 1.0
    fine_weight: float = 1.0
    sigma_weight: float = 1.0
    domain_weight: float = 1.0  # 0.0 reproduces the released code (L_d logged, never backpropagated)
    coarse: CircleLossConfig = field(default_factory=CircleLossConfig)
    # Fine circle loss on squared L2 distance; margins not published, assumed equal to the coarse ones.
    fine: CircleLossConfig = field(default_factory=lambda: CircleLossConfig(log_scale=24.0))
    # Ground-truth overlap of pixel and point: both radii must hold.
    overlap_radius_3d: float = 0.0375
    overlap_radius_2d: float = 8.0
    coarse_positive_overlap: float = 0.3  # positives weighted by sqrt(overlap)
    coarse_negative_overlap: float = 0.2
    fine_num_correspondences: int = 256
    fine_positive_radius_3d: float = 0.0375
    fine_positive_radius_2d: float = 8.0
    fine_negative_radius_3d: float = 0.1
    fine_negative_radius_2d: float = 12.0
    # Weight of L_fine_patch, each pixel against the points of its own patch (b23d.losses.fine_patch_loss).
    # Not in the paper: 0 in every preset; the term is measured (fine_patch_recall) either way.
    fine_patch_weight: float = 0.0


@dataclass(frozen=True)
class PoseConfig:
    """Robust PnP, refined on the inliers (b23d.model.pose).

    ``solver``: ``"opencv-p3p"`` is the reference (cv2.solvePnPRansac with P3P, then LM); ``"poselib"`` is
    PoseLib's LO-RANSAC with bundle adjustment. Both read the same threshold, cap and confidence.
    """

    reprojection_error: float = 8.0  # pixels
    iterations: int = 50000
    confidence: float = 0.99
    refine: bool = True
    min_correspondences: int = 4
    solver: str = "opencv-p3p"


# (use_interaction, use_uncertainty, amam.enabled) of the paper's Figure 4a.
ABLATIONS: dict[str, tuple[bool, bool, bool]] = {
    "BL": (False, False, False),
    "M1": (True, False, False),
    "M2": (True, True, False),
    "M3": (True, False, True),
    "full": (True, True, True),
}


VARIANTS = ("paper", "released")


@dataclass(frozen=True)
class Departure:
    """One place where the authors' released code departs from the paper."""

    name: str
    paper: str  # what the paper says, and where: the paper variant follows it
    released: str  # the released code's line (B23D.7scenes unless named): the released variant follows it
    fields: tuple[str, ...]  # the config fields that carry it ("variant": the released modules themselves)


# Paper: line numbers of its LaTeX source (b2-3dnet-paper.tex); code: Czx-ustc/B23Dnet@034054b model.py /
# loss.py as docs/REFERENCE.md quotes them.
RELEASED_DEPARTURES: tuple[Departure, ...] = (
    Departure(
        "variance head",
        "l. 267: 'the variance is normalized through a convolutional layer followed by a softplus "
        "activation' (read: a 3x3 convolution, one variance vector per patch)",
        "i0_conv = nn.Conv2d(256, 256, kernel_size=(24, 32)); i1_conv = ... (12, 16); "
        "i{l}_sig2 = softplus(i{l}_sig.squeeze()) + 1e-6 (B23D.rgbdv2: relu): one variance vector a level",
        ("variant", "uhmm.variance_activation"),
    ),
    Departure(
        "mean",
        "l. 267: 'the mean is obtained by averaging the image features at each layer' (read: per patch)",
        "i{l}_mu1 = map.mean(dim=[1, 2], keepdim=True); i{l}_mu2 = F.dropout(i{l}_mu1, p=0.5, training=True)",
        ("uhmm.mean_mode", "uhmm.sample_at_eval"),
    ),
    Departure(
        "uncertainty levels",
        "l. 145: L_sig = max(0, gamma - sum_{x=1}^{3} q^(x)): every level",
        "levels 0 and 1 only (all_img_feats_c[2] is reshaped and not used)",
        ("uhmm.uncertainty_scales",),
    ),
    Departure(
        "entropy",
        "l. 141: q = 1/2 log det(2 pi e Sigma)",
        "entropy{l} = 0.5 * (C * log(torch.tensor(2 pi)) + sum(log(i{l}_sig2))): no e",
        ("uhmm.entropy_with_e",),
    ),
    Departure(
        "L_sig",
        "l. 145: one hinge on the sum of the levels' entropies",
        "loss.lsig{l} = max(0, gamma - entropy{l}): one hinge per level, both added to the coarse loss",
        ("variant",),
    ),
    Departure(
        "sampling at eval",
        "l. 149: the reparameterised sample mu + eps Sigma, for training ('enabling effective "
        "backpropagation'); our eval uses the mean",
        "F.dropout(..., training=True) and Gauss.sample((768,)) / ((192,)) run in eval too",
        ("uhmm.sample_at_eval",),
    ),
    Departure(
        "interaction stage",
        "l. 158-164: f_p1 cross-attends to the scale-1 patches (Q = f_p1 W_q, K, V from f_i1u) -> f_p2, "
        "then f_p2 to scale 2 -> f_p3: one point <- image layer per step",
        "crosstransformer: one module, 6 layers each image <- points then points <- image, shared out_proj; "
        "q2 = f(all_img_feats_c_0, q1), q3 = f(all_img_feats_c_1, q2) with the same weights",
        ("variant",),
    ),
    Departure(
        "level-2 interaction",
        "l. 168: three initial score maps, f_p1..f_p3",
        "B23D.rgbdv2 only, at test: q4 = crosstransformer(all_img_feats_c[2], q3), a fourth map in the fused "
        "max; the coarse loss keeps q1..q3",
        ("uhmm.level2_interaction",),
    ),
    Departure(
        "score-map tokens",
        "l. 158/168: the uncertainty features f_i1u..f_i3u are the image side of the score maps",
        "img_feats_c = normalize(cat(all_img_feats_c)): the raw pyramid tokens; the sampled tokens only feed "
        "the crosstransformer",
        ("variant",),
    ),
    Departure(
        "score-map reduction",
        "l. 170: 'we take the maximum value at each corresponding position' (of the similarities)",
        "the max of the distances sqrt(2 - 2 cos + 1e-8): the minimum similarity",
        ("uhmm.score_reduce",),
    ),
    Departure(
        "AMAM input",
        "l. 202: the extracted features f'_i and f'_p (the transformer's outputs)",
        "classifier(cat(pcd_feats_c, all_img_feats_c)): the 1008 pyramid tokens before normalisation",
        ("variant",),
    ),
    Departure(
        "L_d",
        "l. 212-214: L = L_coarse + L_fine + L_sig + L_d",
        "trainval.py stores classification_loss in the loss dict but backpropagates loss without it",
        ("loss.domain_weight",),
    ),
    Departure(
        "coarse loss",
        "not stated (2D3D-MATR, which ours follows: tokens without depth left out)",
        "circle loss on the fused map over all 1008 x Nc nodes without masks, 2D3D-MATR's logsumexp over "
        "whole rows, negatives by the max overlap",
        ("variant",),
    ),
    Departure(
        "coarse threshold",
        "not stated (2D3D-MATR's RGB-D V2 config: 0.85)",
        "B23D.rgbdv2: coarse_matching threshold 0.8",
        ("matching.coarse_max_distance",),
    ),
)

# The released code's value of every field RELEASED_DEPARTURES names, for all presets, then per preset.
_RELEASED_COMMON: dict[str, Any] = {
    "variant": "released",
    "uhmm.score_reduce": "min_similarity",
    "uhmm.uncertainty_scales": (0, 1),
    "uhmm.mean_mode": "global",
    "uhmm.entropy_with_e": False,
    "loss.domain_weight": 0.0,
}
_RELEASED_PER_PRESET: dict[str, dict[str, Any]] = {
    "paper-rgbdv2": {
        "uhmm.variance_activation": "relu",
        "uhmm.level2_interaction": True,
        "matching.coarse_max_distance": 0.8,
    },
}
# Fields the released modules implement one way only: a released config must hold these values.
_RELEASED_STRUCTURE = (
    "uhmm.score_reduce",
    "uhmm.uncertainty_scales",
    "uhmm.mean_mode",
    "uhmm.entropy_with_e",
)


def released_updates(preset: str) -> dict[str, Any]:
    """Dotted field -> the released code's value, for ``preset`` (gamma and the GRL lambda of the paper
    presets are the released values already)."""
    return _RELEASED_COMMON | _RELEASED_PER_PRESET.get(preset, {})


@dataclass(frozen=True)
class ModelConfig:
    """Everything that defines a B2-3Dnet network, its losses and its test-time matching."""

    name: str = "paper-rgbdv2"
    image_size: tuple[int, int] = (480, 640)  # (H, W)
    ablation: str = "full"  # a key of ABLATIONS, or "custom"
    variant: str = "paper"  # a key of VARIANTS: our reading of the paper, or the authors' released code
    image_backbone: ImageBackboneConfig = field(default_factory=ImageBackboneConfig)
    point_backbone: PointBackboneConfig = field(default_factory=PointBackboneConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    uhmm: UHMMConfig = field(default_factory=UHMMConfig)
    amam: AMAMConfig = field(default_factory=AMAMConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    estimate_pose: bool = True  # run PnP + RANSAC in eval mode (never in training)

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def layout(self) -> ImagePatchLayout:
        """The three-scale image patch tiling of ``image_size``."""
        height, width = self.image_size
        uh = self.uhmm
        return ImagePatchLayout(height, width, uh.patch_size, uh.num_scales, uh.patch_pixel_stride)

    @property
    def coarse_shape(self) -> tuple[int, int]:
        """(h, w) of the finest patch grid, where the coarse image features live."""
        return self.layout.grid_shapes[0]


def _validate(config: ModelConfig) -> None:
    def require(condition: bool, message: str) -> None:
        if not condition:
            raise ValueError(f"config {config.name!r}: {message}")

    height, width = config.image_size
    require(height > 0 and width > 0, f"image_size must be positive, got {config.image_size}")
    try:
        config.layout  # noqa: B018 -- raises when the size does not tile into the coarsest patches
    except ValueError as error:
        require(False, f"image_size: {error}")
    flags = (config.uhmm.use_interaction, config.uhmm.use_uncertainty, config.amam.enabled)
    if config.ablation != "custom":
        require(
            config.ablation in ABLATIONS,
            f"unknown ablation {config.ablation!r}; valid: {', '.join([*ABLATIONS, 'custom'])}",
        )
        require(
            flags == ABLATIONS[config.ablation],
            f"ablation {config.ablation!r} means (use_interaction, use_uncertainty, amam.enabled) = "
            f"{ABLATIONS[config.ablation]}, got {flags}; use ablation='custom' for other combinations",
        )
    pb = config.point_backbone
    require(
        len(pb.neighbor_limits) == pb.num_stages,
        f"point_backbone.neighbor_limits needs {pb.num_stages} entries, got {pb.neighbor_limits}",
    )
    require(
        len(pb.widths) == pb.num_stages,
        f"point_backbone.widths needs {pb.num_stages} entries, got {pb.widths}",
    )
    tr = config.transformer
    require(tr.hidden % tr.heads == 0, f"transformer.hidden {tr.hidden} not divisible by heads {tr.heads}")
    require(
        set(tr.blocks) <= {"self", "cross"}, f"transformer.blocks must be 'self'/'cross', got {tr.blocks}"
    )
    uh = config.uhmm
    require(tr.hidden % uh.heads == 0, f"uhmm.heads {uh.heads} does not divide transformer.hidden")
    require(
        uh.score_reduce in ("max_similarity", "min_similarity"),
        f"uhmm.score_reduce must be 'max_similarity' or 'min_similarity', got {uh.score_reduce!r}",
    )
    require(uh.num_scales == 3, f"uhmm.num_scales: the image patch pyramid has 3 scales, got {uh.num_scales}")
    require(
        uh.mean_mode in ("patch", "global"),
        f"uhmm.mean_mode must be 'patch' or 'global', got {uh.mean_mode!r}",
    )
    require(
        config.variant in VARIANTS, f"variant must be one of {', '.join(VARIANTS)}, got {config.variant!r}"
    )
    require(
        uh.variance_activation in ("softplus", "relu"),
        f"uhmm.variance_activation must be 'softplus' or 'relu', got {uh.variance_activation!r}",
    )
    if config.variant == "paper":
        require(
            uh.mean_mode == "patch" or not uh.use_uncertainty,
            "uhmm.mean_mode='global' with the paper's score map (built from the uncertainty features) gives "
            "every level-0 / level-1 row the scale's mean: 1 distinct row instead of 768 / 192; the "
            "released code's score map takes the raw tokens: variant='released'",
        )
        for name, default in (
            ("variance_activation", "softplus"),
            ("level2_interaction", False),
            ("sample_at_eval", False),
        ):
            require(
                getattr(uh, name) == default,
                f"uhmm.{name}={getattr(uh, name)!r} is the released code's: only with variant='released'",
            )
    else:
        flat = _flatten(to_dict(config))
        for path in _RELEASED_STRUCTURE:
            wanted = _RELEASED_COMMON[path]
            value = tuple(flat[path]) if isinstance(flat[path], list) else flat[path]
            require(
                value == wanted,
                f"variant 'released' implements {path}={wanted!r} only, got {value!r} (get_config(..., "
                "variant='released') sets it)",
            )
    require(
        all(0 <= s < uh.num_scales for s in uh.uncertainty_scales),
        f"uhmm.uncertainty_scales {uh.uncertainty_scales} outside 0..{uh.num_scales - 1}",
    )
    require(
        uh.variance_kernel % 2 == 1 and uh.mean_kernel % 2 == 1,
        "uhmm.variance_kernel and uhmm.mean_kernel must be odd",
    )
    m = config.matching
    require(m.coarse_topk >= 1 and m.fine_topk >= 1, "matching top-k values must be >= 1")
    require(m.coarse_min_matches >= 0, "matching.coarse_min_matches must be >= 0")
    require(m.node_max_points >= 1, "matching.node_max_points must be >= 1")
    require(
        config.pose.reprojection_error > 0 and config.pose.iterations > 0,
        "pose.reprojection_error and pose.iterations must be positive",
    )
    require(0.0 < config.pose.confidence < 1.0, "pose.confidence must be in (0, 1)")
    require(
        config.pose.solver in ("opencv-p3p", "poselib"),
        f"pose.solver must be 'opencv-p3p' or 'poselib', got {config.pose.solver!r}",
    )


# ----------------------------------------------------------------------------- presets


# The reference's PnP: one OpenCV P3P RANSAC, its pose not refined afterwards.
_REFERENCE_POSE = PoseConfig(refine=False)


def _paper_rgbdv2() -> ModelConfig:
    return ModelConfig(name="paper-rgbdv2", pose=_REFERENCE_POSE)


def _paper_7scenes() -> ModelConfig:
    return ModelConfig(
        name="paper-7scenes",
        uhmm=UHMMConfig(gamma=15.0),
        amam=AMAMConfig(grl_lambda=0.01),
        matching=MatchingConfig(coarse_topk=3, coarse_max_distance=0.75, fine_topk=1),
        pose=_REFERENCE_POSE,
    )


def _synth_small() -> ModelConfig:
    return ModelConfig(
        name="synth-small",
        image_size=(240, 320),
        # Base 16: the fine map is full resolution now, and base 16 costs less (147 ms forward + backward,
        # one thread) than the old half-resolution base 32 did (222 ms); base 32 would take 439 ms
        # (benchmarks/bench_image_backbone.py). Fine features stay 32 wide, as the point side's.
        image_backbone=ImageBackboneConfig(base_channels=16, output_channels=32),
        point_backbone=PointBackboneConfig(
            max_points=8000,
            # Twice the reference's voxels and radii, for the point density: with 8k points (the reference
            # trains on 30k) the reference's 0.2 m nodes hold a median 9 points and a quarter of them 5 or
            # fewer (too few to match); 0.4 m nodes hold a median 32, 95 % of them more than 5, as the
            # reference's nodes do at 30k points. It also halves the point branch's step (444 vs 825 ms
            # CPU at these widths) and gives 243 instead of 855 nodes. Measured on the demo clouds with
            # benchmarks/bench_point_backbone.py.
            voxel_size=0.1,
            init_radius=0.125,
            init_sigma=0.1,
            # calibrate_neighbor_limits_on_root on the generated benchmark's train split (reference search)
            neighbor_limits=(37, 36, 36, 34),
            # The reference's width rule at the narrowest init its GroupNorm rule allows (residual middle
            # widths of 16): the golden fixture's point widths.
            init_channels=32,
            widths=(64, 128, 256, 512),
            output_channels=32,
        ),
        transformer=TransformerConfig(hidden=64, heads=4),
        # The generated benchmark uses the 7-Scenes layout: its matching thresholds. Not its gamma:
        # gamma = 15 puts L_sig's floor at a per-channel noise std of 0.26 (hinge_variance), against patch
        # features of RMS 0.7-1.1, and that noise kept the coarse loss at its equal-distance plateau when
        # overfitting one pair (it also undid matches learned without it). gamma = -170 puts the floor at
        # variance 0.01 (std 0.1) for 64 channels x 3 layers. Nor its lambda: with 0.01 the full model's
        # coarse loss stayed at its plateau for 2000 benchmark steps (one flat interaction map won the
        # score map's max everywhere); 0.001, the low end of the paper's range, trained. docs/RESULTS.md.
        # 10 px patches: the reference's fixed 24x32 / 12x16 / 6x8 patch grids at half its image size.
        uhmm=UHMMConfig(gamma=-170.0, patch_size=10),
        amam=AMAMConfig(grl_lambda=0.001),
        matching=MatchingConfig(coarse_topk=3, coarse_max_distance=0.75, fine_topk=1),
        # Pixel radii are the reference's 640x480 values scaled to the half-resolution image.
        # Two departures from the reference's fine loss, chosen by benchmarks/recipe_study.py (RESULTS.md,
        # 600 steps from the collapsed step-8008 weights, val every 2nd pair): (1) in-patch hard negatives,
        # L_fine_patch at weight 1 (in-patch recall 0.080 -> 0.112 where the reference recipe gave 0.083);
        # (2) negative margin and optimum 2.0 on the squared distance instead of 1.4: at initialisation
        # (cosine ~0, squared distance ~2) and in the collapse every negative lay beyond 1.4, so only the
        # positives pulled (fine IR 0.015 -> 0.035 against 0.019). With the clipping of train.OPTIM_PRESETS,
        # fine IR 0.061 (b + e + f), the best of the eight variants measured.
        loss=LossConfig(
            overlap_radius_2d=4.0,
            fine_positive_radius_2d=4.0,
            fine_negative_radius_2d=6.0,
            fine=CircleLossConfig(log_scale=24.0, negative_margin=2.0, negative_optimal=2.0),
            fine_patch_weight=1.0,
        ),
        # PoseLib's LO-RANSAC: on the generated benchmark's 170 test pairs at 4 px, the reference's RR (21.3 %
        # against OpenCV's 21.6 %) in 1/15 of its time (benchmarks/bench_pnp.py, docs/RESULTS.md).
        pose=PoseConfig(reprojection_error=4.0, solver="poselib"),
    )


PRESETS: dict[str, typing.Callable[[], ModelConfig]] = {
    "paper-rgbdv2": _paper_rgbdv2,
    "paper-7scenes": _paper_7scenes,
    "synth-small": _synth_small,
}


def get_config(preset: str, ablation: str = "full", variant: str = "paper", **overrides: Any) -> ModelConfig:
    """The named preset with an ablation and a variant applied, then ``overrides`` (``section__field=value``).

    ``variant="released"`` applies :func:`released_updates` before the overrides. Raises ValueError naming
    the valid presets / ablations / variants / fields when one is unknown.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid: {', '.join(PRESETS)}")
    if ablation not in ABLATIONS and ablation != "custom":
        raise ValueError(f"unknown ablation {ablation!r}; valid: {', '.join([*ABLATIONS, 'custom'])}")
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; valid: {', '.join(VARIANTS)}")
    config = PRESETS[preset]()
    updates: dict[str, Any] = {"ablation": ablation}
    if variant == "released":
        updates |= released_updates(preset)
    if ablation in ABLATIONS:
        interaction, uncertainty, amam = ABLATIONS[ablation]
        updates |= {
            "uhmm.use_interaction": interaction,
            "uhmm.use_uncertainty": uncertainty,
            "amam.enabled": amam,
        }
    updates |= {key.replace("__", "."): value for key, value in overrides.items()}
    return replace_fields(config, updates)


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["a__b=4", "image_size=[120,160]"]`` -> ``{"a__b": 4, "image_size": [120, 160]}``."""
    overrides: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--override {item!r}: expected SECTION__FIELD=VALUE")
        try:
            overrides[key] = json.loads(text)
        except json.JSONDecodeError:
            overrides[key] = text  # a bare string such as a mode name
    return overrides


def replace_fields(config: ModelConfig, updates: Mapping[str, Any]) -> ModelConfig:
    """Copy of ``config`` with dotted-path fields replaced (``{"matching.coarse_topk": 3}``), validated."""
    as_dict = to_dict(config)
    for path, value in updates.items():
        node = as_dict
        *parents, leaf = path.split(".")
        for part in parents:
            if not isinstance(node.get(part), dict):
                raise ValueError(f"unknown config field {path!r}")
            node = node[part]
        if leaf not in node:
            raise ValueError(f"unknown config field {path!r}")
        if dataclasses.is_dataclass(value):
            value = to_dict(value)
        node[leaf] = value
    return from_dict(as_dict)


# ----------------------------------------------------------------------------- (de)serialisation


def to_dict(config: Any) -> dict[str, Any]:
    """JSON-able nested dict of a config dataclass (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def from_dict(data: Mapping[str, Any], cls: type = ModelConfig) -> Any:
    """Inverse of :func:`to_dict`; missing fields take their defaults, unknown ones raise ValueError."""
    return _from_dict(data, cls, prefix="")


def _from_dict(data: Mapping[str, Any], cls: type, prefix: str) -> Any:
    if not isinstance(data, Mapping):
        raise ValueError(f"config field {prefix.rstrip('.') or '<root>'!r}: expected a mapping")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown config field(s) {', '.join(prefix + k for k in unknown)}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = _from_dict(value, hint, prefix=f"{prefix}{name}.")
        elif typing.get_origin(hint) is tuple:
            if not isinstance(value, list | tuple):
                raise ValueError(f"config field {prefix}{name!s}: expected a list, got {value!r}")
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def diff(a: Any, b: Any) -> list[str]:
    """Fields where two configs differ, as ``"path: a_value != b_value"`` lines."""
    flat_a, flat_b = _flatten(to_dict(a)), _flatten(to_dict(b))
    return [
        f"{key}: {flat_a.get(key, '<missing>')!r} != {flat_b.get(key, '<missing>')!r}"
        for key in sorted(set(flat_a) | set(flat_b))
        if flat_a.get(key, "<missing>") != flat_b.get(key, "<missing>")
    ]


def _flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, Mapping):
            flat |= _flatten(value, f"{prefix}{key}.")
        else:
            flat[f"{prefix}{key}"] = value
    return flat


# Longer names for importers that want them unambiguous (b23d.checkpoint).
config_to_dict = to_dict
config_from_dict = from_dict
config_diff = diff

__all__ = [
    "ABLATIONS",
    "PRESETS",
    "RELEASED_DEPARTURES",
    "VARIANTS",
    "AMAMConfig",
    "CircleLossConfig",
    "Departure",
    "ImageBackboneConfig",
    "LossConfig",
    "MatchingConfig",
    "ModelConfig",
    "PointBackboneConfig",
    "PoseConfig",
    "TransformerConfig",
    "UHMMConfig",
    "config_diff",
    "config_from_dict",
    "config_to_dict",
    "diff",
    "from_dict",
    "get_config",
    "released_updates",
    "replace_fields",
    "to_dict",
]
