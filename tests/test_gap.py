"""MMD against closed forms; the modality-gap analysis (t-SNE + MMD, cached by content hash) and its
recording and JSON."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from viz.__main__ import main as viz_main
from viz.analysis.gap import (
    IMAGE_LABEL,
    POINT_LABEL,
    GapSettings,
    analyse,
    analyse_checkpoint,
    embed,
    pair_indices,
)
from viz.analysis.mmd import gaussian_mmd2, median_bandwidth, mmd2_unbiased

pytest_plugins = ["tests.support.viz"]
pytestmark = pytest.mark.usefixtures("single_thread")

SETTINGS = GapSettings(pairs=2, max_per_modality=120, perplexity=10.0)


# ------------------------------------------------------------------------------------------ MMD numbers


def test_mmd_of_one_distribution_is_near_zero():
    rng = np.random.default_rng(0)
    result = mmd2_unbiased(rng.normal(size=(500, 8)), rng.normal(size=(500, 8)))
    assert abs(result.mmd2) < 0.005
    assert result.num_x == result.num_y == 500


@pytest.mark.parametrize("shift", [0.5, 1.0, 2.0])
def test_mmd_of_shifted_gaussians_matches_the_closed_form(shift):
    """The mean of independent unbiased estimates is within 4 standard errors of the closed form."""
    rng = np.random.default_rng(1)
    dim, std, bandwidth, repeats = 4, 1.0, 2.0, 12
    mean_y = np.zeros(dim)
    mean_y[0] = shift
    estimates = [
        mmd2_unbiased(
            rng.normal(0.0, std, (600, dim)), mean_y + rng.normal(0.0, std, (600, dim)), bandwidth
        ).mmd2
        for _ in range(repeats)
    ]
    expected = gaussian_mmd2(np.zeros(dim), mean_y, std, bandwidth)
    standard_error = np.std(estimates, ddof=1) / np.sqrt(repeats)
    assert abs(np.mean(estimates) - expected) < 4 * standard_error
    assert standard_error < 0.1 * expected  # the test has the power to see a wrong closed form


def test_closed_form_limits():
    assert gaussian_mmd2(np.zeros(3), np.zeros(3), 1.0, 1.0) == 0.0
    # Far apart: MMD^2 -> 2 * E k(X, X') = 2 (sigma^2 / (sigma^2 + 2 s^2))^(d / 2).
    assert gaussian_mmd2(np.zeros(2), np.full(2, 100.0), 1.0, 1.0) == pytest.approx(2.0 / 3.0)


def test_median_bandwidth_is_the_pooled_median_distance():
    rng = np.random.default_rng(2)
    x, y = rng.normal(size=(40, 3)), rng.normal(2.0, 1.0, size=(30, 3))
    pooled = np.concatenate([x, y])
    brute = [np.linalg.norm(pooled[i] - pooled[j]) for i in range(70) for j in range(i + 1, 70)]
    assert median_bandwidth(x, y) == pytest.approx(float(np.median(brute)))
    assert mmd2_unbiased(x, y).bandwidth == pytest.approx(float(np.median(brute)))
    # Above max_points a subsample gives nearly the same median.
    big_x, big_y = rng.normal(size=(1500, 3)), rng.normal(size=(1500, 3))
    full = float(np.median(pdist(np.concatenate([big_x, big_y]))))
    assert median_bandwidth(big_x, big_y, max_points=1000) == pytest.approx(full, rel=0.03)


def test_mmd_is_symmetric_and_grows_with_the_shift():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(200, 5))
    values = [
        mmd2_unbiased(x, rng.normal(shift, 1.0, size=(200, 5)), bandwidth=2.0).mmd2 for shift in (0.5, 1, 2)
    ]
    assert values == sorted(values)
    y = rng.normal(1.0, 1.0, size=(150, 5))
    assert mmd2_unbiased(x, y).mmd2 == pytest.approx(mmd2_unbiased(y, x).mmd2)


def test_mmd_bad_input():
    with pytest.raises(ValueError, match="same width|expected"):
        mmd2_unbiased(np.zeros((5, 3)), np.zeros((5, 4)))
    with pytest.raises(ValueError, match="at least 2"):
        mmd2_unbiased(np.zeros((1, 3)), np.ones((5, 3)))
    with pytest.raises(ValueError, match="NaN"):
        mmd2_unbiased(np.full((3, 2), np.nan), np.ones((3, 2)))
    with pytest.raises(ValueError, match="coincide"):
        mmd2_unbiased(np.ones((3, 2)), np.ones((3, 2)))


# ------------------------------------------------------------------------------------------ analysis


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("gap_cache")


@pytest.fixture(scope="module")
def results(viz_checkpoints, tiny_prepared, cache):
    return analyse(viz_checkpoints, tiny_prepared, SETTINGS, cache_dir=cache)


def test_pair_indices_spread_over_the_split():
    assert pair_indices(8, 2) == [0, 7]
    assert pair_indices(9, 3) == [0, 4, 8]
    assert pair_indices(3, 10) == [0, 1, 2]
    with pytest.raises(ValueError, match="no pairs"):
        pair_indices(0, 2)


def test_analysis_shapes_and_values(results, viz_checkpoints):
    assert [r.label for r in results] == ["run step 0", "run step 100"]
    for result in results:
        assert not result.cached
        assert result.pair_indices == [0, 7]
        image, point = (result.modality == IMAGE_LABEL).sum(), (result.modality == POINT_LABEL).sum()
        assert image == min(result.num_image, SETTINGS.max_per_modality)
        assert point == min(result.num_point, SETTINGS.max_per_modality)
        assert result.embedding.shape == (image + point, 2) and np.isfinite(result.embedding).all()
        assert np.abs(result.embedding).max() == pytest.approx(1.0)
        assert result.mmd == pytest.approx(np.sqrt(max(result.mmd2, 0.0)))
        assert result.bandwidth > 0
    assert results[0].sha256 != results[1].sha256


def test_embedding_is_deterministic():
    rng = np.random.default_rng(4)
    image, points = rng.normal(size=(150, 16)), rng.normal(0.5, 1.0, size=(80, 16))
    first, second = embed(image, points, SETTINGS), embed(image, points, SETTINGS)
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])
    assert first[2] == second[2]


def test_results_are_cached_by_content(results, viz_checkpoints, tiny_prepared, cache, tmp_path):
    assert len(list(cache.glob("*.npz"))) == 2
    again = analyse_checkpoint(viz_checkpoints[1], tiny_prepared, SETTINGS, cache_dir=cache)
    assert again.cached
    np.testing.assert_array_equal(again.embedding, results[1].embedding)
    assert again.mmd2 == results[1].mmd2
    # The same bytes under another name hit the cache too, and take that file's label.
    copy = shutil.copy(viz_checkpoints[1], tmp_path / "exported.pt")
    moved = analyse_checkpoint(copy, tiny_prepared, SETTINGS, cache_dir=cache)
    assert moved.cached and moved.label == "exported step 100" and moved.mmd2 == results[1].mmd2
    # Other settings are another entry.
    assert len(list(cache.glob("*.npz"))) == 2


def test_gap_cli_writes_json_and_recording(
    results, viz_checkpoints, tiny_prepared, cache, tmp_path, capsys, read_rrd
):
    out, report = tmp_path / "gap.rrd", tmp_path / "gap.json"
    argv = ["gap", "--checkpoints", *map(str, viz_checkpoints), "--data", str(tiny_prepared)]
    argv += ["--pairs", "2", "--max-per-modality", "120", "--perplexity", "10"]
    assert viz_main([*argv, "--out", str(out), "--json", str(report), "--cache", str(cache)]) == 0
    assert "(cached)" in capsys.readouterr().out
    payload = json.loads(report.read_text())
    assert [c["mmd"] for c in payload["checkpoints"]] == [r.mmd for r in results]
    assert [c["step"] for c in payload["checkpoints"]] == [0, 100]
    assert payload["settings"]["pairs"] == 2

    rows = read_rrd(out)
    mmd_rows = sorted(rows["/gap/mmd"], key=lambda row: row.get("checkpoint", -1))
    scalars = [row["Scalars:scalars"][0] for row in mmd_rows if "Scalars:scalars" in row]
    assert scalars == pytest.approx([r.mmd for r in results])
    tsne = sorted(rows["/gap/tsne"], key=lambda row: row["checkpoint"])
    assert [row["checkpoint"] for row in tsne] == [0, 1]
    for row, result in zip(tsne, results, strict=True):
        np.testing.assert_allclose(row["Points2D:positions"], result.embedding, atol=1e-6)
        np.testing.assert_array_equal(row["Points2D:class_ids"], result.modality)
    (name,) = rows["/__properties"][0]["RecordingInfo:name"]
    assert name == "modality gap over 2 checkpoints"


def test_gap_cli_errors(tiny_prepared, tmp_path, capsys):
    assert viz_main(["gap", "--checkpoints", str(tmp_path / "none.pt"), "--data", str(tiny_prepared)]) == 1
    assert "none.pt not found" in capsys.readouterr().err
    assert viz_main(["gap", "--checkpoints", "x.pt", "--data", str(tiny_prepared), "--pairs", "0"]) == 1
    assert "--pairs must be >= 1" in capsys.readouterr().err
