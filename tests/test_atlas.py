"""The failure atlas: class boundaries, the transition matrix, the variance per class, the CLI, its cache."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from viz.analysis.atlas import (
    STAGES,
    STEPPER_STAGE,
    Atlas,
    AtlasThresholds,
    Stage,
    build_atlas,
    build_checkpoint_atlas,
    classify,
    transition,
)
from viz.analysis.atlas_measure import (
    CheckpointMeasurements,
    MeasurementCache,
    PairMeasurement,
    match_variances,
    measure_checkpoint,
)

pytest_plugins = ["tests.support.viz"]

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "assets"
# Thresholds exactly representable in binary, so "at the threshold" is exact.
THRESHOLDS = AtlasThresholds(
    min_overlap_fraction=0.25, min_patch_inlier_ratio=0.5, min_inlier_ratio=0.125, min_correct_matches=8
)


def measurement(**changes) -> PairMeasurement:
    """A pair that passes every stage's threshold by a wide margin but is not registered (class pose)."""
    values = dict(
        index=0,
        scene="s",
        image_file="s/0.png",
        overlap_patches=80,
        grid_patches=100,
        patch_inlier_ratio=0.9,
        inlier_ratio=0.5,
        fine_matches=100,
        correct_matches=50,
        ransac_inliers=40,
        pose_success=True,
        registered=False,
        rmse=0.3,
        rre=5.0,
        rte=0.2,
    )
    return PairMeasurement(**(values | changes))


# ----------------------------------------------------------------------------- class boundaries

BOUNDARIES = [
    # (what varies, the stage it decides, a measurement at the threshold / just below / just above)
    (
        "overlap",
        Stage.NO_OVERLAP,
        dict(overlap_patches=25),
        dict(overlap_patches=24),
        dict(overlap_patches=26),
    ),
    (
        "patch inlier ratio",
        Stage.COARSE,
        dict(patch_inlier_ratio=0.5),
        dict(patch_inlier_ratio=float(np.nextafter(0.5, 0.0))),
        dict(patch_inlier_ratio=float(np.nextafter(0.5, 1.0))),
    ),
    (
        "inlier ratio",
        Stage.FINE,
        dict(inlier_ratio=0.125),
        dict(inlier_ratio=float(np.nextafter(0.125, 0.0))),
        dict(inlier_ratio=float(np.nextafter(0.125, 1.0))),
    ),
    (
        "correct matches",
        Stage.FINE,
        dict(correct_matches=8),
        dict(correct_matches=7),
        dict(correct_matches=9),
    ),
]


@pytest.mark.parametrize("what, stage, at, below, above", BOUNDARIES, ids=[b[0] for b in BOUNDARIES])
def test_a_stage_fails_just_below_its_threshold_and_passes_at_and_above_it(what, stage, at, below, above):
    assert classify(measurement(**below), THRESHOLDS) == stage
    assert classify(measurement(**at), THRESHOLDS) == Stage.POSE
    assert classify(measurement(**above), THRESHOLDS) == Stage.POSE


def test_registration_decides_pose_against_registered():
    assert classify(measurement(registered=False), THRESHOLDS) == Stage.POSE
    assert classify(measurement(registered=True, rmse=0.05), THRESHOLDS) == Stage.REGISTERED


def test_a_registered_pair_is_registered_whatever_its_figures():
    lucky = measurement(
        registered=True, overlap_patches=0, patch_inlier_ratio=0.0, inlier_ratio=0.0, correct_matches=0
    )
    assert classify(lucky, THRESHOLDS) == Stage.REGISTERED


def test_the_first_failing_stage_wins():
    everything_wrong = measurement(overlap_patches=0, patch_inlier_ratio=0.0, inlier_ratio=0.0)
    assert classify(everything_wrong, THRESHOLDS) == Stage.NO_OVERLAP
    assert classify(dataclasses.replace(everything_wrong, overlap_patches=80), THRESHOLDS) == Stage.COARSE
    coarse_ok = measurement(inlier_ratio=0.0, correct_matches=0)
    assert classify(coarse_ok, THRESHOLDS) == Stage.FINE


def test_every_class_opens_a_stage_of_the_pipeline_stepper():
    from viz.rerun.record import STAGES as STEPPER

    assert set(STEPPER_STAGE) == set(STAGES)
    assert all(name in STEPPER for name in STEPPER_STAGE.values())


def test_the_default_thresholds_are_the_documented_ones():
    documented = (ROOT / "docs" / "ATLAS.md").read_text(encoding="utf-8")
    for field in dataclasses.fields(AtlasThresholds):
        option = "--" + field.name.replace("_", "-")
        assert f"`{option}` | {field.default} |" in documented, option


def test_a_pair_without_any_grid_patch_has_no_overlap():
    assert classify(measurement(overlap_patches=0, grid_patches=0), THRESHOLDS) == Stage.NO_OVERLAP


@pytest.mark.parametrize(
    "field, value, option",
    [
        ("min_patch_inlier_ratio", 1.5, "--min-patch-inlier-ratio"),
        ("min_inlier_ratio", -0.1, "--min-inlier-ratio"),
        ("min_overlap_fraction", 2.0, "--min-overlap-fraction"),
        ("min_correct_matches", -1, "--min-correct-matches"),
    ],
)
def test_thresholds_out_of_range_are_refused_naming_the_option(field, value, option):
    with pytest.raises(ValueError, match=option):
        AtlasThresholds(**{field: value})


# ----------------------------------------------------------------------------- counts, variance, transition


def measured(pairs: list[PairMeasurement], label: str = "ck") -> CheckpointMeasurements:
    return CheckpointMeasurements(
        checkpoint=f"{label}.pt", label=label, sha256="0" * 64, step=0, ablation="full", pairs=pairs
    )


def constructed_pairs() -> list[PairMeasurement]:
    """Two scenes; pairs 0-1 fail at the coarse stage, 2 at the fine stage, 3 at the pose, 4 registers.
    Scale 0 variances sit near 1, scale 1 near 10; the coarse failures carry twice as much."""

    def with_matches(pair: PairMeasurement, variances, scales, correct) -> PairMeasurement:
        return dataclasses.replace(
            pair, match_variances=tuple(variances), match_scales=tuple(scales), match_correct=tuple(correct)
        )

    return [
        with_matches(measurement(index=0, scene="a", patch_inlier_ratio=0.1), [2.0, 20.0], [0, 1], [0, 0]),
        with_matches(measurement(index=1, scene="a", patch_inlier_ratio=0.2), [2.0, 20.0], [0, 1], [0, 1]),
        with_matches(measurement(index=2, scene="b", inlier_ratio=0.01), [1.0, 10.0], [0, 1], [1, 1]),
        with_matches(measurement(index=3, scene="b"), [1.0, 10.0], [0, 1], [1, 1]),
        with_matches(measurement(index=4, scene="b", registered=True), [1.0, 10.0], [0, 1], [1, 0]),
    ]


def test_counts_per_scene_and_overall():
    atlas = build_checkpoint_atlas(measured(constructed_pairs()), THRESHOLDS)
    assert [row.stage for row in atlas.rows] == [
        Stage.COARSE,
        Stage.COARSE,
        Stage.FINE,
        Stage.POSE,
        Stage.REGISTERED,
    ]
    assert atlas.counts == {"no_overlap": 0, "coarse": 2, "fine": 1, "pose": 1, "registered": 1}
    assert atlas.counts_per_scene["a"] == {
        "no_overlap": 0,
        "coarse": 2,
        "fine": 0,
        "pose": 0,
        "registered": 0,
    }
    assert atlas.counts_per_scene["b"]["coarse"] == 0 and sum(atlas.counts_per_scene["b"].values()) == 3


def test_mean_variance_per_class_raw_and_normalised_by_the_scale_median():
    atlas = build_checkpoint_atlas(measured(constructed_pairs()), THRESHOLDS)
    u = atlas.uncertainty
    assert u.mean_variance["coarse"] == pytest.approx(11.0)  # (2 + 20) / 2 for both coarse pairs
    assert u.mean_variance["fine"] == pytest.approx(5.5)
    assert u.mean_variance["no_overlap"] is None
    # Medians over the split: 1.0 at scale 0, 10.0 at scale 1; a coarse pair is 2x both.
    assert u.normalised_variance["coarse"] == pytest.approx(2.0)
    assert u.normalised_variance["registered"] == pytest.approx(1.0)
    assert atlas.rows[0].normalised_variance == pytest.approx(2.0)
    # Every coarse failure has more variance than every other pair.
    assert u.coarse_failure_auroc == 1.0
    # Matches, by hand: scale 0, wrong 2, 2 against right 1, 1, 1, separates perfectly; scale 1, wrong
    # 20, 10 against right 20, 10, 10, gives (0.5 + 1 + 1 + 0 + 0.5 + 0.5) / 6; pooled after
    # dividing by the medians (1, 10): wrong 2, 2, 2, 1 against right 2, 1, 1, 1, 1, 1 gives 19 / 24.
    assert u.match_auroc_per_scale == {"0": pytest.approx(1.0), "1": pytest.approx(3.5 / 6)}
    assert u.match_auroc == pytest.approx(19 / 24)
    assert u.match_counts == (4, 6)  # the n of that AUROC: 4 wrong, 6 right
    judged = [r for r in atlas.rows if r.stage != "no_overlap" and r.normalised_variance is not None]
    assert u.pair_counts == (2, len(judged) - 2)  # the two coarse failures against the other judged pairs


def test_a_model_without_uncertainty_has_no_variance_figures():
    pairs = [dataclasses.replace(p, match_variances=()) for p in constructed_pairs()]
    atlas = build_checkpoint_atlas(measured(pairs), THRESHOLDS)
    assert atlas.uncertainty is None
    assert all(row.mean_variance is None and row.normalised_variance is None for row in atlas.rows)


def test_transition_matrix_fixed_broken_moved_unchanged():
    before_pairs = constructed_pairs()
    after_pairs = [
        dataclasses.replace(before_pairs[0], patch_inlier_ratio=0.9, registered=True),  # coarse -> registered
        before_pairs[1],  # coarse -> coarse
        dataclasses.replace(before_pairs[2], inlier_ratio=0.5),  # fine -> pose
        before_pairs[3],  # pose -> pose
        dataclasses.replace(before_pairs[4], registered=False),  # registered -> pose
    ]
    before = build_checkpoint_atlas(measured(before_pairs, "before"), THRESHOLDS)
    after = build_checkpoint_atlas(measured(after_pairs, "after"), THRESHOLDS)
    t = transition(before, after)
    assert (t.before, t.after) == ("before", "after")
    assert t.fixed == [0] and t.broken == [4] and t.moved == [2] and t.unchanged == 2
    assert t.matrix["coarse"] == {"no_overlap": 0, "coarse": 1, "fine": 0, "pose": 0, "registered": 1}
    assert t.matrix["fine"]["pose"] == 1 and t.matrix["registered"]["pose"] == 1
    assert sum(sum(row.values()) for row in t.matrix.values()) == 5
    assert t.regressed == 0  # fine -> pose got further
    back = transition(after, before)  # pose -> fine is a regression
    assert back.moved == [2] and back.regressed == 1


def test_transition_refuses_atlases_of_different_pairs():
    pairs = constructed_pairs()
    with pytest.raises(ValueError, match="different pairs"):
        transition(
            build_checkpoint_atlas(measured(pairs), THRESHOLDS),
            build_checkpoint_atlas(measured(pairs[:3]), THRESHOLDS),
        )


def test_atlas_json_round_trip(tmp_path):
    pairs = constructed_pairs()
    first = build_checkpoint_atlas(measured(pairs, "one"), THRESHOLDS)
    second = build_checkpoint_atlas(measured([dataclasses.replace(p, registered=True) for p in pairs], "two"))
    atlas = Atlas("root", "test", THRESHOLDS, [first, second], transition(first, second))
    assert Atlas.from_dict(json.loads(json.dumps(atlas.to_dict()))) == atlas
    path = atlas.write(tmp_path / "atlas.json")
    back = Atlas.read(path)
    assert back == atlas and back.checkpoints[1].counts["registered"] == 5
    assert json.loads(path.read_text())["stages"] == [s.value for s in STAGES]


def test_reading_a_file_that_is_not_an_atlas_names_it(tmp_path):
    path = tmp_path / "eval.json"
    path.write_text(json.dumps({"scenes": {}, "mean": {}}))
    with pytest.raises(ValueError, match="eval.json: not an atlas file"):
        Atlas.read(path)


# ----------------------------------------------------------------------------- on real (tiny) runs


def test_measurements_are_b23d_evals_per_pair_metrics(viz_checkpoints, tiny_prepared, single_thread):
    from b23d.evaluate import evaluate

    measured_pairs = measure_checkpoint(viz_checkpoints[0], tiny_prepared, limit=3, progress=False).pairs
    evaluated = evaluate(viz_checkpoints[0], tiny_prepared, "test", limit=3, progress=False).pairs
    for pair, (scene, metrics) in zip(measured_pairs, evaluated, strict=True):
        assert pair.scene == scene
        assert pair.inlier_ratio == metrics.inlier_ratio
        assert pair.patch_inlier_ratio == metrics.patch_inlier_ratio
        assert pair.fine_matches == metrics.num_correspondences and pair.registered == metrics.registered
        assert (pair.rmse is None) == (not math.isfinite(metrics.rmse))
        assert pair.correct_matches == round(metrics.inlier_ratio * metrics.num_correspondences)
        assert 0 < pair.overlap_patches <= pair.grid_patches  # the test pairs overlap by construction
        assert len(pair.match_variances) == len(pair.match_scales) == len(pair.match_correct) > 0


def test_each_match_takes_the_variance_of_its_own_patch(viz_model, tiny_prepared, single_thread):
    from b23d.data import PairDataset

    config = viz_model.config
    sample = PairDataset(tiny_prepared, "test", config.image_size, max_points=3000)[0]
    output = viz_model.predict(sample)
    variance, scales = match_variances(output)
    coarse, layout = output.coarse, output.layout
    assert len(variance) == len(coarse) > 0
    for k in range(len(coarse)):
        s = int(scales[k])
        rows, cols = layout.grid_shapes[s]
        r, c = divmod(int(coarse.image_indices[k]) - layout.offsets[s], cols)
        assert variance[k] == pytest.approx(float(output.variance_maps[s][r, c]))


def test_transition_of_two_small_models(viz_checkpoints, tiny_prepared, single_thread, tmp_path):
    seen = []
    atlas = build_atlas(
        viz_checkpoints,
        tiny_prepared,
        "test",
        cache=MeasurementCache(tmp_path),
        limit=4,
        progress=False,
        on_pair=lambda done, count: seen.append((done, count)),
    )
    assert seen == [(done, 4) for done in range(1, 5)] * 2
    first, second = atlas.checkpoints
    t = atlas.transition
    assert sum(first.counts.values()) == sum(second.counts.values()) == 4
    # Row sums are the first checkpoint's classes, column sums the second's.
    assert {a: sum(row.values()) for a, row in t.matrix.items()} == first.counts
    assert {b: sum(t.matrix[a][b] for a in t.matrix) for b in second.counts} == second.counts
    stages = first.stages(), second.stages()
    assert t.unchanged == sum(stages[0][i] == stages[1][i] for i in stages[0])
    assert len(t.fixed) + len(t.broken) + len(t.moved) + t.unchanged == 4
    assert all(stages[1][i] == Stage.REGISTERED != stages[0][i] for i in t.fixed)


def test_trained_checkpoint_moves_untrained_coarse_failures_on(single_thread, tmp_path):
    """The bundled untrained and trained checkpoints on two demo pairs: the trained one's coarse matches
    are right far more often (full at step 22320, the atlas on the demo split: PIR 0.59 / 0.73 on
    these two pairs, above the coarse threshold 0.5, so both move on from coarse to fine failures; at step
    20552 0.51 / 0.69, at 15535 it was 0.62 / 0.79, at 8008 0.53 / 0.74, untrained 0.01 / 0.05)."""
    atlas = build_atlas(
        [ASSETS / "untrained.safetensors", ASSETS / "trained.safetensors"],
        ASSETS / "demo",
        "test",
        cache=MeasurementCache(tmp_path),
        limit=2,
        progress=False,
    )
    untrained, trained = atlas.checkpoints
    by_pair = {row.index: row for row in untrained.rows}
    assert len(trained.rows) == 2
    for row in trained.rows:
        assert row.patch_inlier_ratio > by_pair[row.index].patch_inlier_ratio + 0.1, (row, by_pair[row.index])
    assert untrained.counts["coarse"] == 2 and atlas.transition.broken == []
    assert trained.counts["coarse"] < untrained.counts["coarse"], trained.counts
    assert untrained.uncertainty is not None and trained.uncertainty.match_auroc is not None


# ----------------------------------------------------------------------------- the command line


def run_cli(*argv: str) -> int:
    from viz.__main__ import main

    return main(["atlas", *argv, "--no-progress"])


@pytest.fixture()
def own_data(tiny_prepared, tmp_path) -> Path:
    """A copy of the tiny prepared root that a test may damage."""
    return Path(shutil.copytree(tiny_prepared, tmp_path / "prepared"))


def test_cli_end_to_end_and_a_rerun_reads_the_cache(
    viz_checkpoints, own_data, tmp_path, capsys, single_thread
):
    out, cache = tmp_path / "atlas.json", tmp_path / "cache"
    args = ["--checkpoint", *map(str, viz_checkpoints), "--data", str(own_data), "--limit", "3"]
    assert run_cli(*args, "--out", str(out), "--cache", str(cache)) == 0
    printed = capsys.readouterr().out
    assert "3 pairs measured, 0 from the cache" in printed and "transition" in printed
    first = out.read_text()
    atlas = Atlas.read(out)
    assert len(atlas.checkpoints) == 2 and atlas.transition is not None
    assert all(len(c.rows) == 3 and sum(c.counts.values()) == 3 for c in atlas.checkpoints)

    # Without the pair files the model could not run: a rerun that succeeds read every pair from the cache.
    _delete_pair_files(own_data)
    copy = tmp_path / "renamed.pt"  # the cache is keyed by content, not path
    shutil.copy(viz_checkpoints[1], copy)
    rerun = tmp_path / "again.json"
    args[2] = str(copy)
    assert run_cli(*args, "--out", str(rerun), "--cache", str(cache)) == 0
    assert capsys.readouterr().out.count("0 pairs measured, 3 from the cache") == 2
    again = json.loads(rerun.read_text())
    assert again["checkpoints"][0] == json.loads(first)["checkpoints"][0]
    assert again["checkpoints"][1]["rows"] == json.loads(first)["checkpoints"][1]["rows"]


def _delete_pair_files(root: Path) -> None:
    """Every image, depth map and cloud of a prepared root: a rerun that still works read none of them
    (the data set's own record, data/generation.json, stays, or the root would be refused as foreign)."""
    for path in (root / "data").rglob("*"):
        if path.is_file() and path.name != "generation.json":
            path.unlink()


def test_cli_other_thresholds_reclassify_from_the_cache(viz_checkpoints, own_data, tmp_path, capsys):
    args = ["--checkpoint", str(viz_checkpoints[0]), "--data", str(own_data), "--limit", "2"]
    args += ["--cache", str(tmp_path / "cache")]
    assert run_cli(*args, "--out", str(tmp_path / "a.json")) == 0
    _delete_pair_files(own_data)
    strict = ["--min-patch-inlier-ratio", "1", "--min-overlap-fraction", "0"]
    assert run_cli(*args, *strict, "--out", str(tmp_path / "b.json")) == 0
    assert "0 pairs measured, 2 from the cache" in capsys.readouterr().out
    atlas = Atlas.read(tmp_path / "b.json")
    assert atlas.thresholds.min_patch_inlier_ratio == 1.0
    below = [row for row in atlas.checkpoints[0].rows if not row.registered and row.patch_inlier_ratio < 1]
    assert below and all(row.stage == Stage.COARSE for row in below)


@pytest.mark.parametrize(
    "change, needle",
    [
        ({"--checkpoint": "{tmp}/missing.pt"}, "--checkpoint: {tmp}/missing.pt not found"),
        ({"--split": "nosuch"}, "--split: no split 'nosuch'"),
        ({"--data": "{tmp}"}, "--data: {tmp} is not a prepared root"),
        ({"--min-inlier-ratio": "2"}, "--min-inlier-ratio must be in [0, 1]"),
    ],
    ids=["missing checkpoint", "unknown split", "not a prepared root", "bad threshold"],
)
def test_cli_bad_input_is_one_line_and_keeps_an_existing_out(
    change, needle, viz_checkpoints, tiny_prepared, tmp_path, capsys
):
    out = tmp_path / "atlas.json"
    out.write_text("an earlier atlas")
    options = {"--checkpoint": str(viz_checkpoints[0]), "--data": str(tiny_prepared), "--split": "test"}
    options |= {key: value.format(tmp=tmp_path) for key, value in change.items()}
    argv = [item for pair in options.items() for item in pair]
    assert run_cli(*argv, "--out", str(out), "--cache", str(tmp_path / "cache")) == 1
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("viz atlas: error: "), captured.err
    assert needle.format(tmp=tmp_path) in lines[0]
    assert out.read_text() == "an earlier atlas"


def test_cli_names_an_unreadable_second_checkpoint_before_measuring(
    viz_checkpoints, tiny_prepared, tmp_path, capsys
):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    cache = tmp_path / "cache"
    argv = ["--checkpoint", str(viz_checkpoints[0]), str(junk), "--data", str(tiny_prepared)]
    assert run_cli(*argv, "--cache", str(cache)) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and f"{junk}: " in lines[0], lines
    assert not cache.exists()  # nothing ran


def test_cli_refuses_three_checkpoints(viz_checkpoints, tiny_prepared, capsys):
    argv = ["--checkpoint", *map(str, [*viz_checkpoints, viz_checkpoints[0]]), "--data", str(tiny_prepared)]
    assert run_cli(*argv) == 1
    assert "--checkpoint: give one or two checkpoints, got 3" in capsys.readouterr().err


@pytest.mark.parametrize(
    "corrupt",
    [
        lambda e: e["pair"].update(patch_inlier_ratio="high"),  # a non-number (was a TypeError in classify)
        lambda e: e["pair"].update(match_variances=[0.1, 0.2]),  # one list longer than the others
        lambda e: e["pair"].update(index=3),  # an entry copied into another pair's slot
        lambda e: e["pair"].update(rmse=float("nan")),
        lambda e: e["pair"].update(fine_matches=True),
        lambda e: e.update(pair=[1, 2, 3]),
        lambda e: e["pair"].pop("scene"),
    ],
)
def test_a_hand_corrupted_cache_entry_is_a_miss(tmp_path, corrupt):
    cache = MeasurementCache(tmp_path)
    good = measurement(match_variances=(0.1,), match_scales=(0,), match_correct=(True,))
    path = cache.save("key", good)
    assert cache.load("key", 0) == good
    entry = json.loads(path.read_text())
    corrupt(entry)
    path.write_text(json.dumps(entry))
    assert cache.load("key", 0) is None


def test_a_folder_in_an_entrys_place_is_a_miss_and_does_not_stop_the_run(tmp_path):
    cache = MeasurementCache(tmp_path)
    cache.path("key", 0).mkdir(parents=True)
    assert cache.load("key", 0) is None
    cache.save("key", measurement())  # measured, not cached, no error
    assert cache.path("key", 0).is_dir()
