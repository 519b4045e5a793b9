"""Copy what the tests need of the released B2-3Dnet golden fixture into tests/data/reference_b23dnet/.

The fixture (46.7 MB: weights 26.1 MB, pair 2.6 MB, outputs 17.9 MB) is made by the harness that ran the
authors' code; nothing here computes a reference value. This script only selects and re-packs, and checks
that what it keeps is bitwise what the fixture holds:

- weights: the 371 tensors bitwise equal to tests/data/reference_2d3dmatr/weights.pth (image and point
  backbones, transformer) are not stored again; the 134 others (crosstransformer, i0_conv, i1_conv,
  classifier, img_pyramid) go to ``weights-b23dnet-only.npz`` as float32, with the key order and the
  metadata (the file's and the state dict's ``_metadata``) in ``weights-index.json``. ``torch.save`` of
  the rebuilt dict to a file named ``weights.pth`` reproduces the fixture's file byte for byte (its
  sha256 is checked here and in the tests);
- pair: every key of the fixture's pair.npz but ``train_gt.*`` is bitwise equal to
  tests/data/reference_2d3dmatr/pair.npz (checked); the three ``train_gt.*`` keys go to ``train_gt.npz``;
- outputs: every key but the backbone / patch / back-projection intermediates the 2D3D-MATR fixture
  already holds, and the per-run s_2 / s_3 score maps (recomputable from q2 / q3 and img_feats_c, which are
  kept): see DROPPED_OUTPUTS. Kept arrays are bitwise the fixture's;
- config.json, README.md (as FIXTURE.md) and ../b23dnet-state-dict.json, unchanged.

Usage: ``python scripts/copy_b23dnet_fixture.py /work/shared/reference/golden-b23dnet``
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "tests" / "data" / "reference_b23dnet"
MATR = REPO / "tests" / "data" / "reference_2d3dmatr"
DROPPED_PREFIXES = (
    "img_backbone.",
    "pcd_backbone.",
    "patchify.",
    "point_to_node_partition.",
    "transformer.in.",
)
DROPPED_KEYS = ("img_points", "img_masks", "pcd_pixels_f") + tuple(
    f"{run}.coarse_matching.score_mat{k}" for run in ("mean", "noise") for k in (2, 3)
)
FIXED_TIME = (1980, 1, 1, 0, 0, 0)


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Deflated .npz with fixed member timestamps: the same arrays give the same bytes."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, array in arrays.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asarray(array), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=FIXED_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            archive.writestr(info, buffer.getvalue())
    with np.load(path, allow_pickle=False) as written:  # bitwise, shape and dtype included
        assert written.files == list(arrays)
        for name, array in arrays.items():
            stored = written[name]
            assert stored.shape == array.shape and stored.dtype == array.dtype, name
            assert stored.tobytes() == np.asarray(array).tobytes(), name


def main(source: Path) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    # Weights.
    original = (source / "weights.pth").read_bytes()
    payload = torch.load(source / "weights.pth", map_location="cpu", weights_only=True)
    shared = torch.load(MATR / "weights.pth", map_location="cpu", weights_only=True)["model"]
    state = payload["model"]
    own = {
        name: tensor.numpy()
        for name, tensor in state.items()
        if not (name in shared and torch.equal(shared[name], tensor) and shared[name].dtype == tensor.dtype)
    }
    write_npz(OUT / "weights-b23dnet-only.npz", own)
    index = {
        "source_sha256": sha256(original),
        "metadata": payload["metadata"],
        "order": list(state),
        # The state dict's _metadata (module versions): torch.save pickles it, so the bytes need it.
        "state_dict_metadata": [[prefix, entry] for prefix, entry in state._metadata.items()],
        "from_2d3dmatr_fixture": [name for name in state if name not in own],
        "from_this_folder": list(own),
    }
    (OUT / "weights-index.json").write_text(json.dumps(index, indent=1) + "\n")
    with tempfile.TemporaryDirectory() as tmp:  # the rebuilt file, named as the original
        rebuilt = type(state)(
            (name, torch.from_numpy(own[name]) if name in own else shared[name]) for name in state
        )
        rebuilt._metadata = type(state)((k, v) for k, v in index["state_dict_metadata"])
        torch.save({"metadata": payload["metadata"], "model": rebuilt}, Path(tmp) / "weights.pth")
        assert sha256((Path(tmp) / "weights.pth").read_bytes()) == index["source_sha256"], "weights differ"
    # Pair: the 2D3D-MATR fixture's, plus the training ground truth.
    with np.load(source / "pair.npz", allow_pickle=False) as pair, np.load(MATR / "pair.npz") as matr:
        extra = [k for k in pair.files if k not in matr.files]
        assert extra == [k for k in pair.files if k.startswith("train_gt.")], extra
        for key in matr.files:
            assert pair[key].dtype == matr[key].dtype and np.array_equal(pair[key], matr[key]), key
        write_npz(OUT / "train_gt.npz", {k: pair[k] for k in extra})
    # Outputs.
    with np.load(source / "outputs.npz", allow_pickle=False) as outputs:
        kept = {
            k: outputs[k]
            for k in outputs.files
            if not k.startswith(DROPPED_PREFIXES) and k not in DROPPED_KEYS
        }
    write_npz(OUT / "outputs.npz", kept)
    shutil.copyfile(source / "config.json", OUT / "config.json")
    shutil.copyfile(source / "README.md", OUT / "FIXTURE.md")
    shutil.copyfile(source.parent / "b23dnet-state-dict.json", OUT / "b23dnet-state-dict.json")
    for path in sorted(OUT.iterdir()):
        print(f"{path.name}: {path.stat().st_size} bytes, sha256 {sha256(path.read_bytes())[:16]}")
    print(f"weights: {len(own)} tensors stored, {len(state) - len(own)} from the 2D3D-MATR fixture")
    print(f"outputs: {len(kept)} keys kept")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("/work/shared/reference/golden-b23dnet"))
