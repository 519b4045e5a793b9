"""The bundled demo assets: what ``python app.py`` opens with no arguments.

The manifest follows the schema of the training issue, every file it names is there, loads without
running code and is what the manifest says it is, and the trained checkpoint has learned something the
untrained one has not (its coarse patch matches are more often right on the demo pairs).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from b23d.checkpoint import load_checkpoint
from b23d.data import PairDataset
from b23d.evaluate import evaluate

pytest_plugins = ["tests.support.viz"]

ASSETS = Path(__file__).resolve().parents[1] / "assets"
NAMES = ("untrained", "in-training", "trained", "BL")


@pytest.fixture(scope="module")
def manifest() -> dict:
    return json.loads((ASSETS / "manifest.json").read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def entries(manifest) -> dict[str, dict]:
    return {entry["name"]: entry for entry in manifest["checkpoints"]}


def test_manifest_names_the_four_checkpoints_with_their_commands(manifest, entries):
    assert set(manifest) >= {"data", "split", "checkpoints"}
    assert sorted(entries) == sorted(NAMES)
    for entry in entries.values():
        assert not Path(entry["path"]).is_absolute() and (ASSETS / entry["path"]).is_file()
        assert entry["ablation"] in ("full", "BL") and isinstance(entry["step"], int)
        assert entry["command"].strip()
    assert entries["BL"]["ablation"] == "BL"
    assert all(entries[name]["ablation"] == "full" for name in NAMES[:3])
    steps = [entries[name]["step"] for name in NAMES[:3]]
    assert steps[0] == 0 < steps[1] < steps[2]


def test_assets_fit_the_size_budget():
    total = sum(path.stat().st_size for path in ASSETS.rglob("*") if path.is_file())
    assert total <= 60 * 2**20, f"assets/ holds {total / 2**20:.1f} MB, the budget is 60 MB"


def test_each_checkpoint_is_what_the_manifest_says(entries):
    for entry in entries.values():
        checkpoint = load_checkpoint(ASSETS / entry["path"])
        assert checkpoint.step == entry["step"], entry["name"]
        assert checkpoint.config.ablation == entry["ablation"], entry["name"]
        assert checkpoint.config.name == "synth-small"


def test_demo_split_holds_six_to_ten_readable_pairs(manifest):
    dataset = PairDataset(ASSETS / manifest["data"], manifest["split"])
    assert 6 <= len(dataset) <= 10
    for index in range(len(dataset)):
        sample = dataset[index]
        assert sample.points.shape[0] > 0 and sample.depth.gt(0).any()


def test_trained_checkpoint_matches_patches_better_than_untrained(manifest, entries, single_thread):
    data = ASSETS / manifest["data"]

    def pir(name: str) -> float:
        result = evaluate(ASSETS / entries[name]["path"], data, manifest["split"], progress=False)
        return result.summary.mean.patch_inlier_ratio

    untrained, trained = pir("untrained"), pir("trained")
    # Measured on the bundled assets: 0.025 untrained, 0.676 trained (full at step 22320, the sixth
    # sitting; 0.637 at step 20552, 0.708 at step 15535, 0.645 at step 10430, 0.582 at step 8008).
    assert trained > untrained + 0.2, (untrained, trained)
