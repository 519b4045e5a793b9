"""Your own image and point cloud in the viewers: a generated pair written out as PNG + PLY + intrinsics
(:mod:`tests.support.user_files`) with no ground truth, with the pose only, and with pose and depth.

The trace (and its file), the app driven without a browser (``App.local_session``), ``python -m viz
record`` read back with Rerun's reader, the pair flags and list file, and the bad inputs. The checkpoint
is a freshly built small one (:mod:`tests.support.app`), so these run whatever the bundled weights are.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from app import main as app_main
from tests.support.app import GOOD, options
from tests.support.rrd import at_stage, rgb
from tests.support.user_files import write_ply, write_user_files
from viz.__main__ import main as viz_main
from viz.app.assets import resolve_sources
from viz.app.server import App
from viz.rerun.record import recording_id
from viz.trace import colors
from viz.trace.probe import Probe
from viz.trace.stages import COARSE, FINE, INPUTS, POSE
from viz.trace.trace import Trace
from viz.trace.user_inputs import (
    UserPairFiles,
    add_user_pair_arguments,
    read_pair_list,
    user_pairs_from_args,
)

pytest_plugins = ["tests.support.viz"]
pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module")
def files(tiny_prepared, tmp_path_factory) -> dict[str, Path]:
    return write_user_files(tiny_prepared, "test", 1, tmp_path_factory.mktemp("user_pair"))


@pytest.fixture(scope="module")
def checkpoint(demo_assets) -> Path:
    """A small checkpoint that keeps every fine match, so random weights still estimate a pose."""
    return demo_assets / f"{GOOD}.safetensors"


def bare(files: dict[str, Path], **extra: Path) -> UserPairFiles:
    return UserPairFiles(files["image"], files["cloud"], files["intrinsics"], **extra)


@pytest.fixture(scope="module")
def traces(files, checkpoint) -> dict[str, Trace]:
    """The probe's trace of the pair without ground truth, with the pose only, and with both."""
    from b23d.checkpoint import model_from_checkpoint

    model, _ = model_from_checkpoint(checkpoint)
    cases = {"none": bare(files), "pose": bare(files, gt=files["gt"])}
    cases["full"] = bare(files, gt=files["gt"], depth=files["depth"])
    out = {}
    for name, pair in cases.items():
        with Probe(model) as probe:
            probe.run(pair.read(model.config).sample)
            out[name] = probe.trace(checkpoint="untrained", step=0)
    return out


# ------------------------------------------------------------------------------------------- traces


def test_a_trace_without_ground_truth_judges_nothing_and_round_trips(traces, tmp_path):
    trace = traces["none"]
    assert trace.truth is None and not trace.has_ground_truth
    assert trace.sample.depth is None and trace.gt_pose is None
    # Only what needs no ground truth; nothing filled in for the rest.
    assert trace.metrics == {
        "num_correspondences": len(trace.output.fine.pixels),
        "pose_success": trace.output.pose is not None,
    }
    loaded = Trace.load(trace.save(tmp_path / "user.npz"))
    assert loaded.truth is None and loaded.sample.depth is None and loaded.sample.cloud_to_image is None
    assert loaded.metrics == trace.metrics
    np.testing.assert_array_equal(loaded.output.fine.scores, trace.output.fine.scores)
    np.testing.assert_array_equal(loaded.points, trace.points)


def test_the_pose_alone_gives_pose_errors_but_no_correctness(traces):
    pose, full = traces["pose"], traces["full"]
    assert pose.truth is None and pose.gt_pose is not None
    assert {"rmse", "rre", "rte", "registered"} <= set(pose.metrics)
    assert not {"inlier_ratio", "feature_matched", "patch_inlier_ratio"} & set(pose.metrics)
    # The same pose errors as the full ground truth gives (same files, same sample).
    for key in ("rmse", "rre", "rte", "registered", "num_correspondences"):
        assert pose.metrics[key] == pytest.approx(full.metrics[key]), key
    assert full.truth is not None and "inlier_ratio" in full.metrics


def test_matches_without_ground_truth_are_coloured_by_score(traces):
    trace = traces["none"]
    for kind in ("coarse", "fine"):
        scores = getattr(trace.output, kind).scores
        expected = colors.score_colors(colors.normalize(scores))
        np.testing.assert_array_equal(trace.match_colors(kind), expected)
        assert scores.min() < scores.max()  # a real ramp, not one colour
        assert "not by correctness" in trace.match_legend(kind)
        assert "no ground truth" in trace.match_legend(kind)
    assert "no depth" in traces["pose"].match_legend("fine")
    full = traces["full"]
    np.testing.assert_array_equal(
        full.match_colors("fine"), colors.correctness_colors(full.truth.fine_correct)
    )


# ---------------------------------------------------------------------------------------------- app


@pytest.fixture(scope="module")
def app(single_thread, demo_assets, checkpoint, files, tmp_path_factory):
    pairs = [bare(files), bare(files, gt=files["gt"])]
    sources = resolve_sources(demo_assets, checkpoints=[str(checkpoint)], user_pairs=pairs)
    app = App(sources, options(tmp_path_factory.mktemp("user_app"), background=True))
    assert app.wait_idle(120)
    yield app
    app.close()


@pytest.fixture(scope="module")
def view(app):
    view = app.local_session()
    assert app.wait_idle(120)
    return view


def show(app, view, pair: int, stage: int):
    view.controls.pair.value = app.results.pairs[pair].label
    assert app.wait_idle(120)
    view.controls.stage.value = stage
    return view.shown[0].geometry


def test_app_lists_your_pairs_with_what_ground_truth_they_have(app, view):
    labels = view.controls.pair.options
    assert len(labels) == 2
    assert labels[0].endswith("photo.png + scan.ply (no ground truth)")
    assert labels[1].endswith("(ground-truth pose)")
    assert "2 pair(s) of your own." in view.messages


def test_app_without_ground_truth_has_no_gt_frustum_and_colours_by_score(app, view):
    geometry = show(app, view, 0, FINE)
    trace = geometry.trace
    scene = view.scenes[0]
    assert geometry.gt_camera is None and trace.output.pose is not None
    assert not scene.gt_frustum.visible  # no ground-truth frustum drawn
    # The picture hangs on the estimated camera.
    np.testing.assert_allclose(scene.gt_frame.position, geometry.est_camera.position, atol=1e-5)
    assert scene.gt_frame.visible and scene.fine.visible
    np.testing.assert_array_equal(scene.fine.colors[:, 0], trace.match_colors("fine"))
    legend = view.panels.image.legend.content
    assert "coloured by match score" in legend and "no ground truth" in legend
    assert "not by correctness" in view.controls.stage_text.content
    view.controls.stage.value = COARSE
    np.testing.assert_array_equal(scene.coarse.colors[:, 0], trace.match_colors("coarse"))
    view.controls.stage.value = POSE
    assert scene.est_frame.visible
    assert "no ground-truth pose" in view.controls.stage_text.content
    view.controls.stage.value = INPUTS
    assert "estimated camera" in view.controls.stage_text.content


def test_app_without_ground_truth_shows_no_ground_truth_metrics(app, view):
    show(app, view, 0, POSE)
    table = view.panels.metrics.pair.content
    assert "| fine correspondences |" in table and "| pose estimated | yes |" in table
    for faked in ("| RMSE", "| IR,", "| RRE", "| PIR,"):
        assert faked not in table
    assert "Not computed (no ground truth for this pair): IR, RMSE, RRE, RTE, registered, PIR." in table
    assert "no ground-truth pose to check it against" in view.messages[-1]
    assert "only for a prepared data set" in view.panels.metrics.demo.content
    assert "prepared data set" in view.panels.gap.info.content


def test_the_gap_tab_says_your_pairs_need_a_prepared_data_set(app, view):
    gap = view.panels.gap
    assert app.wait_idle(60)
    assert "needs a prepared data set" in gap.info.content and "--data" in gap.info.content
    assert "| error |" not in gap.info.content  # no error row per checkpoint
    assert not gap.tsne.visible and not gap.mmd.visible  # no plot that says "computing..." for ever


def test_the_atlas_tab_says_it_needs_ground_truth(app, view):
    tab = view.panels.atlas
    view.request_atlas()  # as its button would; the app runs with background work, which asked too
    assert app.wait_idle(60)
    assert "needs ground truth" in tab.status.content and "--data" in tab.status.content
    assert "NoneType" not in tab.status.content and "measured" not in tab.status.content
    assert not tab.compute.visible and not tab.table.visible and not tab.open.visible
    assert not app.results.atlas.requested and not app.results.atlas.errors  # nothing was run


def test_app_with_the_pose_alone_draws_the_gt_frustum_and_pose_errors(app, view):
    geometry = show(app, view, 1, FINE)
    scene = view.scenes[0]
    assert geometry.gt_camera is not None and scene.gt_frustum.visible
    np.testing.assert_allclose(scene.gt_frame.position, geometry.gt_camera.position, atol=1e-5)
    table = view.panels.metrics.pair.content
    assert "| RMSE (m) |" in table and "Not computed (no depth for this pair): IR, PIR." in table
    assert "no depth" in view.panels.image.legend.content


def test_look_through_names_the_camera_it_goes_to(app, view):
    show(app, view, 1, INPUTS)
    button = view.controls.look_through
    assert button.label == "Look through the ground-truth camera" and not button.disabled
    show(app, view, 0, INPUTS)  # no ground truth: the picture hangs on the estimate, and so does the view
    assert "estimated camera" in button.label and "ground-truth" not in button.label
    assert not button.disabled


def test_app_patch_click_on_a_pair_without_ground_truth(app, view):
    geometry = show(app, view, 0, FINE)
    token = int(geometry.trace.output.coarse.image_indices[0])
    uv = geometry.trace.layout.token_centers[token]
    view.select_pixel(uv)
    assert "correctness unknown: no ground truth" in view.panels.scores.selection.content
    assert view.scenes[0].selection.visible
    view.select_pixel(None)


def test_app_writes_the_recording_of_your_pair(app, view, read_rrd):
    show(app, view, 0, INPUTS)
    view.write_recording()
    assert app.wait_idle(120)
    assert view.recording is not None and view.recording.is_file()
    assert "/depth" not in read_rrd(view.recording)


def test_app_reports_a_cloud_the_model_cannot_take(demo_assets, checkpoint, files, tmp_path):
    few = write_ply(tmp_path / "few.ply", np.random.default_rng(0).normal(size=(5, 3)))
    pair = UserPairFiles(files["image"], few, files["intrinsics"])
    sources = resolve_sources(demo_assets, checkpoints=[str(checkpoint)], user_pairs=[pair])
    app = App(sources, options(tmp_path))
    try:
        assert app.wait_idle(120)
        view = app.local_session()
        assert app.wait_idle(120)
        assert view.shown[0].geometry is None
        assert any(f"{few}: 5 usable points, the model needs at least" in m for m in view.messages)
    finally:
        app.close()


# ------------------------------------------------------------------------------------------- record


def record_args(files: dict[str, Path], checkpoint: Path, out: Path, *extra: str) -> list[str]:
    argv = ["record", "--checkpoint", str(checkpoint), "--image", str(files["image"])]
    argv += ["--cloud", str(files["cloud"]), "--intrinsics", str(files["intrinsics"])]
    return [*argv, *extra, "--out", str(out), "--device", "cpu"]


def test_record_your_pair_without_ground_truth(files, checkpoint, traces, tmp_path, read_rrd):
    out = tmp_path / "mine.rrd"
    assert viz_main(record_args(files, checkpoint, out, "--save-traces")) == 0
    rows = read_rrd(out)
    trace = Trace.load(out.with_suffix(".npz"))
    assert trace.truth is None
    np.testing.assert_array_equal(trace.output.fine.scores, traces["none"].output.fine.scores)
    assert "/depth" not in rows and "/world/camera_gt" not in rows
    assert "/world/camera_est" in rows  # the picture's camera from stage 0 on
    for stage, kind in ((COARSE, "coarse"), (FINE, "fine")):
        logged = at_stage(rows["/world/matches/points"], stage)
        np.testing.assert_array_equal(rgb(logged["Points3D:colors"]), trace.match_colors(kind))
        story = at_stage(rows["/story"], stage)["TextDocument:text"][0]
        assert "coloured by match score" in story and "no ground truth" in story
    metrics = at_stage(rows["/metrics"], POSE)["TextDocument:text"][0]
    assert "| pose estimated | yes |" in metrics and "| RMSE" not in metrics
    assert "Not computed (no ground truth for this pair)" in metrics


def test_record_several_pairs_from_repeated_flags(files, checkpoint, tmp_path, read_rrd):
    out = tmp_path / "recordings"
    argv = record_args(files, checkpoint, out)
    argv += ["--image", str(files["image"]), "--cloud", str(files["cloud"])]
    argv += ["--intrinsics", str(files["intrinsics"]), "--gt", str(files["gt"])]
    assert viz_main(argv) == 0
    names = sorted(p.name for p in out.glob("*.rrd"))
    assert names == ["pair000-untrained-step-0.rrd", "pair001-untrained-step-0.rrd"]
    assert "/world/camera_gt" not in read_rrd(out / names[0])
    assert "/world/camera_gt" in read_rrd(out / names[1])


def test_recording_id_of_an_unindexed_pair_names_its_image(traces):
    assert recording_id(traces["none"]) == "pair-photo-untrained"


# -------------------------------------------------------------------------------------- pair inputs


def parse(argv: list[str]) -> list[UserPairFiles]:
    parser = argparse.ArgumentParser()
    add_user_pair_arguments(parser)
    return user_pairs_from_args(parser.parse_args(argv))


def test_repeated_flags_group_into_pairs_in_any_order():
    pairs = parse(["--cloud", "a.ply", "--image", "a.png", "--intrinsics", "K", "--gt", "g"])
    pairs += parse(["--image", "a.png", "--cloud", "a.ply", "--intrinsics", "K"])
    assert pairs[0] == UserPairFiles(Path("a.png"), Path("a.ply"), Path("K"), gt=Path("g"))
    assert pairs[1].gt is None and pairs[1].depth is None
    two = parse(
        ["--image", "1", "--cloud", "1", "--intrinsics", "K", "--image", "2", "--cloud", "2"]
        + ["--intrinsics", "K", "--depth", "d", "--gt", "g"]
    )
    assert [p.image.name for p in two] == ["1", "2"] and two[1].depth == Path("d") and two[0].depth is None
    assert parse([]) == []


def test_pair_list_file(tmp_path):
    listing = tmp_path / "pairs.txt"
    listing.write_text(
        "# image cloud intrinsics [depth|-] [gt]\n"
        "a.png a.ply K.txt\n"
        "\n"
        "'with space.png' b.ply K.txt - gt.txt  # the pose only\n"
        "/abs/c.png c.ply K.txt d.png gt.txt\n",
        encoding="utf-8",
    )
    a, b, c = read_pair_list(listing)
    assert a == UserPairFiles(tmp_path / "a.png", tmp_path / "a.ply", tmp_path / "K.txt")
    assert b.image == tmp_path / "with space.png" and b.depth is None and b.gt == tmp_path / "gt.txt"
    assert c.image == Path("/abs/c.png") and c.depth == tmp_path / "d.png"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("a.png a.ply\n", "pairs.txt:1: expected IMAGE CLOUD INTRINSICS [DEPTH|-] [GT], got 2 fields"),
        ("a.png a.ply K d.png\n", "pairs.txt:1: --depth"),
        ("# nothing\n", "lists no pair"),
        ("a.png 'a.ply K\n", "pairs.txt:1: No closing quotation"),
    ],
)
def test_pair_list_errors_name_the_line(tmp_path, text, message):
    listing = tmp_path / "pairs.txt"
    listing.write_text(text, encoding="utf-8")
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]").replace("|", r"\|")):
        read_pair_list(listing)


# ---------------------------------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def bad_files(files, tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("bad_user_files")
    empty = folder / "empty.ply"
    empty.write_bytes(b"")
    wrong_k = folder / "K_outside.txt"
    np.savetxt(wrong_k, np.array([[100.0, 0, 900.0], [0, 100.0, 60.0], [0, 0, 1]]))
    noise = folder / "noise.png"
    noise.write_bytes(b"not an image at all")
    return {"empty": empty, "wrong_k": wrong_k, "noise": noise}


@pytest.mark.parametrize(
    ("replace", "extra", "message"),
    [
        ({"intrinsics": "missing"}, [], "K-missing.txt: intrinsics file not found"),
        ({"image": "noise"}, [], "noise.png: unreadable image"),
        ({"cloud": "empty"}, [], "empty.ply"),
        ({"intrinsics": "wrong_k"}, [], "K_outside.txt: principal point"),
        ({}, ["--depth", "DEPTH"], "needs --gt"),
        ({}, ["--image", "IMAGE"], "pair 2 (--image"),
    ],
)
def test_bad_inputs_are_one_line_and_write_nothing(
    files, bad_files, checkpoint, tmp_path, capsys, replace, extra, message
):
    paths = dict(files)
    for key, name in replace.items():
        paths[key] = bad_files.get(name, files["intrinsics"].with_name("K-missing.txt"))
    extra = [files["depth"] if arg == "DEPTH" else files["image"] if arg == "IMAGE" else arg for arg in extra]
    out = tmp_path / "out"
    assert viz_main(record_args(paths, checkpoint, out, *map(str, extra))) == 1
    error = capsys.readouterr().err.strip()
    assert "\n" not in error and message in error, error
    assert not out.exists()
    # The app refuses the same input in the same line, before it serves anything.
    argv = ["--checkpoints", str(checkpoint), "--image", str(paths["image"]), "--cloud", str(paths["cloud"])]
    argv += ["--intrinsics", str(paths["intrinsics"]), *map(str, extra), "--port", "0"]
    assert app_main(argv) == 1
    app_error = capsys.readouterr().err.strip()
    assert "\n" not in app_error and message in app_error, app_error


def test_record_reads_every_pair_before_writing(files, checkpoint, tmp_path, capsys):
    few = write_ply(tmp_path / "few.ply", np.random.default_rng(0).normal(size=(5, 3)))
    out = tmp_path / "recordings"
    argv = record_args(files, checkpoint, out)
    argv += ["--image", str(files["image"]), "--cloud", str(few), "--intrinsics", str(files["intrinsics"])]
    assert viz_main(argv) == 1
    error = capsys.readouterr().err.strip()
    assert "\n" not in error and "few.ply: 5 usable points" in error
    assert not out.exists()  # the first, good pair was not recorded either


def test_record_says_what_reading_did_to_your_files(files, checkpoint, tmp_path, capsys, read_rrd):
    from b23d.data.user_pair import read_cloud

    points, _ = read_cloud(files["cloud"])
    holed = tmp_path / "holed.npy"
    np.save(holed, np.concatenate([points, np.full((7, 3), np.nan)]))
    out = tmp_path / "holed.rrd"
    assert viz_main(record_args({**files, "cloud": holed}, checkpoint, out)) == 0
    printed = capsys.readouterr().out
    assert f"note: {holed}: 7 of {len(points) + 7} points with NaN or infinite coordinates" in printed
    assert np.isfinite(at_stage(read_rrd(out)["/world/fragment"], INPUTS)["Points3D:positions"]).all()


def test_a_pair_with_no_camera_at_all(demo_assets, files, tiny_model_overrides, tmp_path, read_rrd):
    """No ground truth and no pose estimate (a checkpoint that keeps no fine match): the picture has no
    place in 3D, so neither it nor match lines are drawn there; the views still open and say why."""
    from b23d.checkpoint_format import export_compact
    from tests.support.viz import small_model

    model = small_model(tiny_model_overrides, extra={"matching__fine_min_similarity": 1.0})
    checkpoint = export_compact(
        tmp_path / "strict.safetensors", config=model.config, model_state=model.state_dict(), step=0
    )
    sources = resolve_sources(demo_assets, checkpoints=[str(checkpoint)], user_pairs=[bare(files)])
    app = App(sources, options(tmp_path))
    try:
        assert app.wait_idle(120)
        view = app.local_session()
        assert app.wait_idle(120)
        geometry = view.shown[0].geometry
        assert geometry.view_camera is None and geometry.est_camera is None
        scene = view.scenes[0]
        for stage in range(8):
            view.controls.stage.value = stage
            assert not (scene.gt_frame.visible or scene.est_frame.visible)
            assert not (scene.coarse.visible or scene.fine.visible or scene.inliers.visible)
        assert scene.frame.visible  # the fragment is drawn
        view.controls.stage.value = INPUTS
        assert "no camera is known" in view.controls.stage_text.content
        assert view.controls.look_through.disabled and "no camera" in view.controls.look_through.label
        view.look_through()
        view.reset_view()
        assert any("not registered" in m for m in view.messages)
        view.select_pixel(geometry.trace.layout.token_centers[0])
        assert not scene.selection.visible and scene.highlight.visible
    finally:
        app.close()
    out = tmp_path / "nocamera.rrd"
    assert viz_main(record_args(files, checkpoint, out)) == 0
    rows = read_rrd(out)
    assert not {"/world/camera_gt", "/world/camera_est"} & set(rows)
    assert at_stage(rows["/world/matches/lines"], FINE)["LineStrips3D:strips"] == []
    assert "no place in 3D" in at_stage(rows["/story"], INPUTS)["TextDocument:text"][0]
