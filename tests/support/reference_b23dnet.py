"""The released B2-3Dnet golden fixture in tests/data/reference_b23dnet/ (FIXTURE.md, PROVENANCE.md).

Plain loaders, nothing of ours is built here. The fixture's pair is the 2D3D-MATR fixture's, bitwise
(:func:`tests.support.reference_fixture.reference_sample` / ``reference_pyramid`` feed it); its weights are
rebuilt from the 2D3D-MATR fixture's shared tensors plus this folder's own, into the authors' checkpoint
file byte for byte (:func:`write_released_weights`). ``compare`` is the 2D3D-MATR fixture's (float16
keys are stored as float16, which it recognises).
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from functools import cache
from pathlib import Path

import numpy as np
import torch

from tests.support.reference_fixture import ROOT as MATR_ROOT
from tests.support.reference_fixture import load_reference_weights

ROOT = Path(__file__).resolve().parents[1] / "data" / "reference_b23dnet"
FINE_THRESHOLD = 0.53  # the fixture's: no fine pair of the random weights passes the released 0.75


@cache
def fixture_config() -> dict:
    """config.json: the reduced config, the width edits, the noise control, the run facts."""
    return json.loads((ROOT / "config.json").read_text())


@cache
def _index() -> dict:
    return json.loads((ROOT / "weights-index.json").read_text())


@cache
def _npz(name: str) -> dict[str, np.ndarray]:
    with np.load(ROOT / name, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def released_state() -> OrderedDict[str, torch.Tensor]:
    """The fixture's released state dict (505 tensors, the released names and order, its ``_metadata``)."""
    index, own, shared = _index(), _npz("weights-b23dnet-only.npz"), load_reference_weights()
    state = OrderedDict(
        (name, torch.from_numpy(own[name].copy()) if name in own else shared[name]) for name in index["order"]
    )
    state._metadata = OrderedDict((prefix, entry) for prefix, entry in index["state_dict_metadata"])
    return state


def write_released_weights(folder: Path, name: str = "weights.pth") -> Path:
    """The fixture's ``weights.pth`` written into ``folder``; named ``weights.pth`` it is the authors' file
    byte for byte (checked against the recorded sha256)."""
    path = Path(folder) / name
    torch.save({"metadata": _index()["metadata"], "model": released_state()}, path)
    if name == "weights.pth":
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        assert digest == _index()["source_sha256"], "rebuilt weights.pth differs from the fixture's"
    return path


def load_outputs() -> dict[str, np.ndarray]:
    """outputs.npz: the released forward, stage by stage (shared keys, then ``mean.`` and ``noise.``)."""
    return dict(_npz("outputs.npz"))


def load_train_gt() -> dict[str, np.ndarray]:
    """train_gt.npz: the dataset's training correspondences (pixel (h, w), flat pixel, level-0 point)."""
    return dict(_npz("train_gt.npz"))


def golden_config(**overrides):
    """Our variant "released" of the fixture's model: paper-7scenes (its folder is B23D.7scenes) ``full``,
    at the fixture's widths, image size, point count and neighbour limits, with its fine threshold."""
    from tests.support.reference_fixture import golden_config as matr_config

    fields = {"matching__fine_min_similarity": FINE_THRESHOLD} | overrides
    return matr_config("paper-7scenes", "full", variant="released", **fields)


__all__ = [
    "FINE_THRESHOLD",
    "MATR_ROOT",
    "ROOT",
    "fixture_config",
    "golden_config",
    "load_outputs",
    "load_train_gt",
    "released_state",
    "write_released_weights",
]
