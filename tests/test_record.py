"""Per-pair Rerun recordings read back with ``rerun.chunk.RrdReader``; the record CLI; loopback serving."""

from __future__ import annotations

import copy
import dataclasses
import socket
import urllib.request
from collections import defaultdict
from pathlib import Path

import numpy as np
import psutil
import pytest

from b23d.geometry import apply_transform, invert_transform, project
from tests.support.rrd import at_stage, rgb
from viz.__main__ import main as viz_main
from viz.rerun.record import OVERLAY_ALPHA, STAGES, record_trace, recording_id, recording_name
from viz.rerun.serve import serve
from viz.trace import colors
from viz.trace.trace import Trace

pytest_plugins = ["tests.support.viz"]
pytestmark = pytest.mark.usefixtures("single_thread")


# ------------------------------------------------------------------------------------------ reading


def image_array(row: dict, prefix: str = "Image") -> np.ndarray:
    fmt = row[f"{prefix}:format"][0]
    buffer = np.asarray(row[f"{prefix}:buffer"][0], dtype=np.uint8)
    return buffer.reshape(fmt["height"], fmt["width"], -1)


# ------------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def trace(viz_trace) -> Trace:
    """The probed trace with a known mix of correct / wrong matches and RANSAC inliers, so that every
    colour and subset has both kinds to check (the untrained model gets almost nothing right)."""
    trace = copy.deepcopy(viz_trace)
    truth = trace.truth
    assert len(truth.coarse_correct) > 3 and len(truth.fine_correct) > 3
    truth.coarse_correct = np.arange(len(truth.coarse_correct)) % 3 == 0
    truth.fine_correct = np.arange(len(truth.fine_correct)) % 2 == 0
    trace.output.pose_estimate.inliers = np.arange(len(truth.fine_correct)) % 4 != 1
    return trace


@pytest.fixture(scope="module")
def recording(trace, tmp_path_factory) -> Path:
    return record_trace(trace, tmp_path_factory.mktemp("record") / "pair.rrd")


@pytest.fixture(scope="module")
def rows(recording, read_rrd) -> dict[str, list[dict]]:
    return read_rrd(recording)


# ------------------------------------------------------------------------------------------ smoke


def test_one_named_recording_with_a_blueprint(recording, rows, trace):
    import rerun.chunk

    reader = rerun.chunk.RrdReader(recording)
    (entry,) = reader.recordings()
    assert entry.application_id == "b23d" and entry.recording_id == recording_id(trace)
    assert reader.blueprints()
    (name,) = rows["/__properties"][0]["RecordingInfo:name"]
    assert name == recording_name(trace)
    assert name.startswith("pair 001 (synth-") and name.endswith("@ run step 0")
    assert [p.name for p in recording.parent.iterdir()] == ["pair.rrd"]  # written atomically


def test_default_blueprint_lays_out_the_story(recording, trace):
    import rerun.chunk

    reader = rerun.chunk.RrdReader(recording)
    views: dict[str, dict] = defaultdict(dict)
    timeline = None
    for chunk in reader.stream(store=reader.blueprints()[0]).to_chunks():
        batch = chunk.to_record_batch()
        path = chunk.entity_path.removesuffix("/ViewContents")
        for name in batch.schema.names:
            if name.startswith("ViewBlueprint:"):
                views[path][name.split(":")[1]] = batch.column(name).to_pylist()[0][0]
            if name == "ViewContents:query":
                views[path]["query"] = batch.column(name).to_pylist()[0]
            if name == "TimePanelBlueprint:timeline":
                timeline = batch.column(name).to_pylist()[0][0]
    assert timeline == "stage"
    by_name = {view["display_name"]: view for view in views.values() if "display_name" in view}
    assert by_name["image"]["space_origin"] == "image" and by_name["image"]["class_identifier"] == "2D"
    assert by_name["3D (cloud frame)"]["space_origin"] == "world"
    for s in range(3):
        view = by_name[f"variance, scale {s} ({trace.layout.patch_pixels(s)} px patches)"]
        assert view["query"] == ["$origin/picture", f"$origin/variance/s{s}/**"]
    tensors = sorted(name for name, view in by_name.items() if view["class_identifier"] == "Tensor")
    assert tensors == ["final score map", "initial score map 1", "initial score map 2", "initial score map 3"]


def test_every_stage_is_present(rows):
    stages = {row["stage"] for entity in rows.values() for row in entity if "stage" in row}
    assert stages == set(range(len(STAGES))) == set(range(8))
    story = sorted(rows["/story"], key=lambda row: row["stage"])
    assert [row["TextDocument:text"][0].split(".")[0] for row in story] == [f"## {k}" for k in range(8)]


# ------------------------------------------------------------------------------------------ numbers


def test_variance_maps_equal_the_trace(rows, trace):
    layout = trace.layout
    for s, variance in enumerate(trace.output.uhmm.variance_maps):
        (tensor,) = at_stage(rows[f"/variance/s{s}"], 2)["Tensor:data"]
        logged = np.asarray(tensor["buffer"], dtype=np.float32).reshape(tensor["shape"])
        np.testing.assert_array_equal(logged, variance)
        overlay = image_array(at_stage(rows[f"/image/variance/s{s}/map"], 2))  # (H, W, 4)
        assert overlay.shape == (layout.height, layout.width, 4)
        expected = colors.uncertainty_colors(colors.normalize(variance))
        size = layout.patch_pixels(s)
        np.testing.assert_array_equal(overlay[..., :3], np.repeat(np.repeat(expected, size, 0), size, 1))
        assert (overlay[..., 3] == OVERLAY_ALPHA).all()
        # The most uncertain patch is red, the most certain green.
        high, low = (
            np.unravel_index(variance.argmax(), variance.shape),
            np.unravel_index(variance.argmin(), variance.shape),
        )
        assert (
            overlay[high[0] * size, high[1] * size, 0] > 200
            and overlay[low[0] * size, low[1] * size, 1] > 150
        )


def test_score_maps_equal_the_trace(rows, trace):
    for k, initial in enumerate(trace.output.uhmm.initial_scores):
        (tensor,) = at_stage(rows[f"/scores/initial/{k + 1}"], 3)["Tensor:data"]
        np.testing.assert_array_equal(
            np.asarray(tensor["buffer"], np.float32).reshape(tensor["shape"]), initial
        )
    (tensor,) = at_stage(rows["/scores/final"], 3)["Tensor:data"]
    np.testing.assert_array_equal(
        np.asarray(tensor["buffer"], np.float32).reshape(tensor["shape"]), trace.output.uhmm.scores
    )


def test_match_colours_follow_ground_truth_correctness(rows, trace):
    inliers = trace.ransac_inliers
    cases = {
        4: trace.truth.coarse_correct,
        5: trace.truth.fine_correct,
        6: trace.truth.fine_correct[inliers],
    }
    for stage, correct in cases.items():
        expected = colors.correctness_colors(correct)
        assert 0 < correct.sum() < len(correct)
        for entity in ("/image/matches/pixels", "/world/matches/lines", "/world/matches/points"):
            logged = at_stage(rows[entity], stage)
            component = next(k for k in logged if k.endswith(":colors"))
            np.testing.assert_array_equal(rgb(logged[component]), expected, err_msg=f"{entity} @ {stage}")
    boxes = at_stage(rows["/image/matches/boxes"], 4)
    np.testing.assert_array_equal(
        rgb(boxes["Boxes2D:colors"]), colors.correctness_colors(trace.truth.coarse_correct)
    )
    assert at_stage(rows["/image/matches/boxes"], 5) == {"stage": 5, "Clear:is_recursive": [False]}


def test_each_match_set_is_one_batch(rows, trace):
    counts = {
        4: len(trace.truth.coarse_correct),
        5: len(trace.truth.fine_correct),
        6: int(trace.ransac_inliers.sum()),
    }
    for entity in ("/image/matches/pixels", "/world/matches/lines"):
        logged = [row for row in rows[entity]]
        assert sorted(row["stage"] for row in logged) == [4, 5, 6]
        for row in logged:
            component = next(k for k in row if k.endswith((":positions", ":strips")))
            assert len(row[component]) == counts[row["stage"]]


def test_2d_matches_use_the_viewer_pixel_convention(rows, trace):
    """Rerun puts pixel centres at +0.5; the lines end where the ground truth projects the point."""
    fine = trace.output.fine
    pixels = at_stage(rows["/image/matches/pixels"], 5)["Points2D:positions"]
    np.testing.assert_allclose(pixels, fine.pixels + 0.5, atol=1e-5)
    uv, z = project(
        apply_transform(trace.sample.cloud_to_image, fine.points.astype(np.float64)), trace.sample.intrinsics
    )
    strips = np.asarray(at_stage(rows["/image/matches/lines"], 5)["LineStrips2D:strips"])  # (F', 2, 2)
    np.testing.assert_allclose(strips[:, 0], (fine.pixels + 0.5)[z > 0], atol=1e-4)
    np.testing.assert_allclose(strips[:, 1], (uv + 0.5)[z > 0], rtol=1e-5, atol=1e-3)
    camera = at_stage(rows["/world/camera_gt"], 0)
    k = np.asarray(camera["Pinhole:image_from_camera"][0]).reshape(3, 3).T  # column-major
    np.testing.assert_allclose(k[:2, 2], trace.sample.intrinsics[:2, 2] + 0.5, atol=1e-4)


def test_3d_lines_start_on_the_frustum_image_plane(rows, trace):
    camera = at_stage(rows["/world/camera_gt"], 0)
    distance = camera["Pinhole:image_plane_distance"][0]
    np.testing.assert_allclose(
        camera["Transform3D:translation"][0], invert_transform(trace.sample.cloud_to_image)[:3, 3], atol=1e-5
    )
    strips = np.asarray(at_stage(rows["/world/matches/lines"], 5)["LineStrips3D:strips"])  # (F, 2, 3)
    start = apply_transform(
        trace.sample.cloud_to_image, strips[:, 0].astype(np.float64)
    )  # into the camera frame
    np.testing.assert_allclose(start[:, 2], distance, rtol=1e-4)
    uv, _ = project(start, trace.sample.intrinsics)
    np.testing.assert_allclose(uv, trace.output.fine.pixels, atol=1e-2)
    np.testing.assert_allclose(strips[:, 1], trace.output.fine.points, atol=1e-6)


def test_fragment_coloured_by_the_variance_of_its_matched_patch(rows, trace):
    logged = rgb(at_stage(rows["/world/fragment"], 2)["Points3D:colors"])
    coarse, layout = trace.output.coarse, trace.layout
    token, node, scale = coarse.image_indices[0], coarse.node_indices[0], coarse.scales[0]  # the best match
    t = colors.normalize(trace.output.uhmm.variance_maps[scale]).ravel()[token - layout.offsets[scale]]
    members = trace.point_to_node == node
    assert members.any()
    np.testing.assert_array_equal(
        logged[members], np.broadcast_to(colors.uncertainty_colors(t), (members.sum(), 3))
    )
    unmatched = ~np.isin(trace.point_to_node, coarse.node_indices)
    assert (logged[unmatched] == colors.NEUTRAL).all()


def test_stage_7_cameras_and_metrics(rows, trace):
    text = at_stage(rows["/metrics"], 7)["TextDocument:text"][0]
    assert f"| IR (inlier ratio) | {trace.metrics['inlier_ratio']:.4g} |" in text
    assert recording_name(trace) in text
    if trace.output.pose is None:
        assert "/world/camera_est" not in rows
    else:
        est = at_stage(rows["/world/camera_est"], 7)
        np.testing.assert_allclose(
            est["Transform3D:translation"][0], invert_transform(trace.output.pose)[:3, 3], atol=1e-4
        )


# ------------------------------------------------------------------------------------------ command line


def test_record_cli_one_recording_per_pair_and_checkpoint(
    viz_checkpoints, tiny_prepared, tmp_path, capsys, read_rrd
):
    out = tmp_path / "recordings"
    argv = ["record", "--checkpoint", *map(str, viz_checkpoints), "--data", str(tiny_prepared)]
    assert viz_main([*argv, "--pair", "0", "--out", str(out), "--save-traces", "--device", "cpu"]) == 0
    files = sorted(out.glob("*.rrd"))
    assert [f.name for f in files] == ["pair000-run-step-0.rrd", "pair000-run-step-100.rrd"]
    names = [read_rrd(f)["/__properties"][0]["RecordingInfo:name"][0] for f in files]
    assert names[0].endswith("@ run step 0") and names[1].endswith("@ run step 100")
    assert names[0].split(" @ ")[0] == names[1].split(" @ ")[0]  # the same pair
    # Replay a saved trace without the model.
    single = tmp_path / "replay.rrd"
    assert viz_main(["record", "--trace", str(files[1].with_suffix(".npz")), "--out", str(single)]) == 0
    assert read_rrd(single)["/__properties"][0]["RecordingInfo:name"][0] == names[1]
    assert "replay.rrd" in capsys.readouterr().out


def test_record_cli_errors_are_one_line(viz_checkpoints, tiny_prepared, tmp_path, capsys):
    argv = [
        "record",
        "--checkpoint",
        str(viz_checkpoints[0]),
        "--data",
        str(tiny_prepared),
        "--out",
        str(tmp_path),
    ]
    assert viz_main([*argv, "--pair", "99"]) == 1
    error = capsys.readouterr().err.strip()
    assert "\n" not in error and "--pair 99" in error
    assert viz_main(["record", "--trace", str(tmp_path / "nope.npz")]) == 1
    assert "nope.npz: trace not found" in capsys.readouterr().err
    assert viz_main(["record", "--pair", "0"]) == 1
    assert "need --checkpoint" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ serving


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_listens_on_loopback_only(recording):
    grpc_port, web_port = _free_port(), _free_port()
    with serve([recording], grpc_port=grpc_port, web_port=web_port, quiet=True) as server:
        listening = [
            c.laddr
            for c in psutil.Process(server.process.pid).net_connections(kind="inet")
            if c.status == psutil.CONN_LISTEN
        ]
        assert {address.port for address in listening} >= {grpc_port, web_port}
        assert {address.ip for address in listening} == {"127.0.0.1"}
        assert server.url.startswith(
            f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}"
        )
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10) as response:
            assert response.status == 200
        process = server.process
    assert process.poll() is not None  # stopped on exit


def test_serve_rejects_missing_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.rrd"):
        serve([tmp_path / "missing.rrd"])


# ------------------------------------------------------------------------------------------ edge cases


def test_records_a_trace_without_matches_pose_uncertainty_or_colour(viz_trace, tmp_path, read_rrd):
    """The baseline ablation (no uncertainty layer), a pair with no matches and a failed pose."""
    trace = copy.deepcopy(viz_trace)
    output = trace.output
    for part in (output.coarse, output.fine):
        for f in dataclasses.fields(part):
            setattr(part, f.name, getattr(part, f.name)[:0])
    trace.truth = dataclasses.replace(
        trace.truth,
        coarse_correct=np.zeros(0, bool),
        coarse_overlaps=np.zeros(0),
        fine_correct=np.zeros(0, bool),
    )
    output.pose_estimate, output.pose = None, None
    output.uhmm.means = [None] * 3
    output.uhmm.variances = [None] * 3
    output.uhmm.variance_maps = [None] * 3
    trace.sample.rgb = None
    trace.metrics.update(rmse=float("inf"), rre=float("nan"), patch_inlier_ratio=None)
    rows = read_rrd(record_trace(trace, tmp_path / "empty.rrd"))
    stages = {row["stage"] for entity in rows.values() for row in entity if "stage" in row}
    assert stages == set(range(8))
    assert not [entity for entity in rows if entity.startswith(("/variance", "/image/variance"))]
    assert "/world/camera_est" not in rows
    for stage in (4, 5, 6):
        assert at_stage(rows["/image/matches/pixels"], stage)["Points2D:positions"] == []
    picture = image_array(at_stage(rows["/image/picture"], 0))  # the grayscale input, stretched
    assert picture.shape[2] == 3 and picture.min() == 0 and picture.max() == 255
    text = at_stage(rows["/metrics"], 7)["TextDocument:text"][0]
    assert "| RMSE (m) | inf |" in text and "| PIR (patch inlier ratio) | - |" in text
    assert "No pose estimate" in at_stage(rows["/story"], 7)["TextDocument:text"][0]
