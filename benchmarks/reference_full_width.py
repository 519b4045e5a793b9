"""The reference's full-size setting on the fixture's pair, for what does not depend on weights.

The golden fixture (tests/data/reference_2d3dmatr) holds outputs of a reduced-width model only; its
FIXTURE.md also lists, for the same pair at the reference's 30 000 points, the pyramid sizes, the
calibrated neighbour limits, the node statistics, the valid image patches and the ground-truth patch
count. This script rebuilds those with our code at the paper preset and prints ours beside the
reference's, plus that a full-width 2D3D-MATR state dict fills the paper presets' BL strictly.

    .venv/bin/python benchmarks/reference_full_width.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from b23d.config import get_config  # noqa: E402
from b23d.model.b23dnet import B23DNet  # noqa: E402
from b23d.model.image_patches import token_depth_masks  # noqa: E402
from b23d.model.point_patches import point_to_node_partition  # noqa: E402
from b23d.model.point_pyramid import build_point_pyramid, calibrate_neighbor_limits  # noqa: E402
from b23d.reference_import import convert_state  # noqa: E402
from tests.support.reference_fixture import ROOT as FIXTURE  # noqa: E402
from tests.support.reference_fixture import load_pair, reference_sample  # noqa: E402

# FIXTURE.md section 8, "full widths, 30000 pts (reference)".
REFERENCE = {
    "pyramid sizes": [30000, 15381, 3942, 953],
    "neighbour limits": [19, 48, 50, 39],
    "nodes empty / size 1-5 / valid / largest": [0, 44, 909, 94],
    "image patches valid per level": [763, 192, 48],
}
SEED = 7351  # the reference's numpy seed before its subsampling permutation


def main() -> int:
    pair = load_pair()
    raw = np.load(ROOT / "assets" / "demo" / "data" / str(pair["cloud_file"])).astype(np.float32)
    np.random.seed(SEED)  # noqa: NPY002 -- the reference's own (legacy) recipe
    order = np.random.permutation(len(raw))  # noqa: NPY002
    assert np.array_equal(order[:8000], pair["subsample_indices"]), "the fixture's subsampling recipe"
    points = torch.from_numpy(raw[order[:30000]])
    config = get_config("paper-rgbdv2", "BL", image_size=(240, 320), uhmm__patch_size=10)
    pb = config.point_backbone
    ours: dict[str, object] = {}
    ours["neighbour limits"] = list(
        calibrate_neighbor_limits([points], pb.num_stages, pb.voxel_size, pb.init_radius)
    )
    pyramid = build_point_pyramid(
        points, pb.num_stages, pb.voxel_size, pb.init_radius, tuple(ours["neighbour limits"])
    )
    ours["pyramid sizes"] = pyramid.lengths
    patches = point_to_node_partition(points, pyramid.points[-1], 128, 5)
    sizes = patches.node_sizes
    ours["nodes empty / size 1-5 / valid / largest"] = [
        int((sizes == 0).sum()),
        int(((sizes >= 1) & (sizes <= 5)).sum()),
        int(patches.node_masks.sum()),
        int(sizes.max()),
    ]
    sample = reference_sample()
    masks = token_depth_masks(config.layout, sample.depth)
    offsets = config.layout.offsets
    ours["image patches valid per level"] = [int(masks[offsets[s] : offsets[s + 1]].sum()) for s in range(3)]
    for key, expected in REFERENCE.items():
        mark = "same" if ours[key] == expected else "DIFFERS"
        print(f"{key:42s} ours {ours[key]!s:28s} reference {expected!s:28s} {mark}")

    shapes = json.loads((FIXTURE / "2d3dmatr-state-dict.json").read_text())["tensors"]
    state = {t["name"]: torch.zeros(t["shape"]) for t in shapes}
    for preset in ("paper-7scenes", "paper-rgbdv2"):
        bl = get_config(preset, "BL")
        model = B23DNet(bl)
        model.load_state_dict(convert_state(state, bl, "shape-list"), strict=True)
        print(
            f"{preset} BL: {len(state)} reference tensors -> {len(model.state_dict())} ours, strict load ok"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
