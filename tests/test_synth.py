"""b23d synth: layouts, determinism, depth units, poses, geometry against the mesh, errors, sensor models."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from b23d import cli
from b23d.data.synth import SynthConfig, generate, rebuild_scene
from b23d.data.synth.config import CameraIntrinsics, layout_camera
from b23d.data.synth.generate import CLOUD_POINTS
from b23d.data.synth.mesh import Material, MeshBuilder
from b23d.data.synth.render import Renderer, projector_visibility
from b23d.data.synth.sensor_noise import kinect_depth
from b23d.data.synth.textures import texture_library
from b23d.data.synth.trajectory import ROOM, TABLETOP, handheld_trajectory
from b23d.data.synth.writers import encode_depth
from b23d.geometry import (
    apply_transform,
    check_rigid,
    depth_to_points,
    intrinsics_matrix,
    project,
    quaternion_to_rotation,
    rotation_error_deg,
    scale_intrinsics,
)

W, H = 80, 60


def small(layout: str, out: Path, **overrides) -> SynthConfig:
    settings_ = dict(layout=layout, out=out, scenes=1, frames=3, width=W, height=H, progress=False)
    settings_.update(overrides)
    return SynthConfig(**settings_)


def files_under(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def read_pose_txt(path: Path) -> np.ndarray:
    return np.loadtxt(path).reshape(4, 4)


@pytest.fixture(scope="module")
def seven(tmp_path_factory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("seven")
    return out, generate(small("7scenes", out, frames=4, depth_noise="none"))


@pytest.fixture(scope="module")
def rgbdv2(tmp_path_factory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("rgbdv2")
    return out, generate(small("rgbdv2", out, frames=4))


# Smoke / layout ---------------------------------------------------------------------------------------


def test_seven_scenes_layout_names(seven):
    out, summary = seven
    expected = {"synth.json", "synth-00/intrinsics.json", "synth-00/TrainSplit.txt", "synth-00/TestSplit.txt"}
    for seq in ("seq-01", "seq-02"):
        for f in range(4):
            for kind in ("color.png", "depth.png", "pose.txt"):
                expected.add(f"synth-00/{seq}/frame-{f:06d}.{kind}")
    assert set(files_under(out)) == expected
    assert (out / "synth-00/TrainSplit.txt").read_text() == "sequence1\n"
    assert (out / "synth-00/TestSplit.txt").read_text() == "sequence2\n"
    assert [s.name for s in summary.scenes] == ["synth-00"]
    colour = cv2.imread(str(out / "synth-00/seq-01/frame-000000.color.png"), cv2.IMREAD_UNCHANGED)
    assert colour.shape == (H, W, 3) and colour.dtype == np.uint8


def test_rgbdv2_layout_names(rgbdv2):
    out, _ = rgbdv2
    expected = {"synth.json", "imgs/scene_01/intrinsics.json", "pc/01.ply", "pc/01.pose"}
    expected |= {f"imgs/scene_01/{f:05d}-{kind}.png" for f in range(4) for kind in ("color", "depth")}
    assert set(files_under(out)) == expected
    lines = (out / "pc/01.pose").read_text().splitlines()
    assert len(lines) == 4 and all(len(line.split()) == 7 for line in lines)
    cloud = o3d.io.read_point_cloud(str(out / "pc/01.ply"))
    assert len(cloud.points) == CLOUD_POINTS and cloud.has_colors()


@pytest.mark.parametrize(
    ("role", "train", "test", "val"),
    [
        ("train", "sequence1\nsequence2\nsequence3\n", "", None),
        ("test", "", "sequence1\nsequence2\nsequence3\n", None),
        ("val", "", "", "sequence1\nsequence2\nsequence3\n"),
        ("mixed", "sequence1\nsequence2\n", "sequence3\n", None),
    ],
)
def test_roles_write_split_files(tmp_path, role, train, test, val):
    generate(small("7scenes", tmp_path, frames=1, sequences=3, role=role, scene_prefix="r", first_scene=7))
    scene = tmp_path / "r-07"
    assert (scene / "TrainSplit.txt").read_text() == train
    assert (scene / "TestSplit.txt").read_text() == test
    assert ((scene / "ValSplit.txt").read_text() if (scene / "ValSplit.txt").exists() else None) == val


def test_synth_json_records_runs(tmp_path):
    generate(small("7scenes", tmp_path, frames=1, sequences=1, role="train"))
    generate(small("7scenes", tmp_path, frames=1, sequences=1, role="val", first_scene=1))
    record = json.loads((tmp_path / "synth.json").read_text())
    assert [run["config"]["role"] for run in record["runs"]] == ["train", "val"]
    assert [s["name"] for run in record["runs"] for s in run["scenes"]] == ["synth-00", "synth-01"]
    assert not list(tmp_path.rglob("*.tmp")), "atomic writes left temporary files"


# Determinism ------------------------------------------------------------------------------------------


def test_same_seed_same_bytes_in_one_process_or_a_pool(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    generate(small("7scenes", a, frames=10, sequences=1))
    generate(small("7scenes", b, frames=10, sequences=1, workers=2))  # two tasks of 8 and 2 frames
    assert files_under(a) == files_under(b)
    generate(small("7scenes", tmp_path / "c", frames=2, sequences=1, seed=1))
    assert (
        files_under(a)["synth-00/seq-01/frame-000000.color.png"]
        != files_under(tmp_path / "c")["synth-00/seq-01/frame-000000.color.png"]
    )


def test_adding_scenes_keeps_existing_ones(tmp_path):
    generate(small("rgbdv2", tmp_path / "one", frames=2))
    generate(small("rgbdv2", tmp_path / "two", frames=2, scenes=2))
    one, two = files_under(tmp_path / "one"), files_under(tmp_path / "two")
    for name, data in one.items():
        if name != "synth.json":
            assert two[name] == data, name
    assert "pc/02.pose" in two


# Numbers: depth units, poses, geometry -----------------------------------------------------------------


def test_seven_scenes_depth_is_millimetres_with_invalid_65535(tmp_path):
    generate(small("7scenes", tmp_path, frames=2, sequences=1, width=160, height=120))
    depth = cv2.imread(str(tmp_path / "synth-00/seq-01/frame-000001.depth.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (120, 160)
    valid = depth != 65535
    assert 0.005 < (~valid).mean() < 0.5, "Kinect noise should leave some holes, not mostly holes"
    assert 400 <= depth[valid].min() and depth[valid].max() <= 8000  # Kinect range 0.45-8 m, in mm
    assert not (depth == 0).any()


def test_rgbdv2_depth_scale_and_zero_invalid(tmp_path):
    generate(small("rgbdv2", tmp_path / "mm", frames=1, depth_noise="none"))
    generate(small("rgbdv2", tmp_path / "fine", frames=1, depth_noise="none", depth_scale=5000.0))
    mm = cv2.imread(str(tmp_path / "mm/imgs/scene_01/00000-depth.png"), cv2.IMREAD_UNCHANGED).astype(float)
    fine = cv2.imread(str(tmp_path / "fine/imgs/scene_01/00000-depth.png"), cv2.IMREAD_UNCHANGED).astype(
        float
    )
    valid = (mm > 0) & (fine > 0)
    assert valid.mean() > 0.95
    np.testing.assert_allclose(fine[valid] / 5.0, mm[valid], atol=0.51 + 0.1)
    noisy = tmp_path / "noisy"
    generate(small("rgbdv2", noisy, frames=1))
    depth = cv2.imread(str(noisy / "imgs/scene_01/00000-depth.png"), cv2.IMREAD_UNCHANGED)
    assert (depth == 0).any() and (depth > 0).mean() > 0.5


def test_poses_rigid_and_smooth(tmp_path):
    generate(small("7scenes", tmp_path, frames=30, sequences=1, width=16, height=12))
    poses = [read_pose_txt(tmp_path / f"synth-00/seq-01/frame-{f:06d}.pose.txt") for f in range(30)]
    for pose in poses:
        check_rigid(pose, atol=1e-6)
    steps = [np.linalg.norm(a[:3, 3] - b[:3, 3]) for a, b in zip(poses, poses[1:], strict=False)]
    turns = [rotation_error_deg(a[:3, :3], b[:3, :3]) for a, b in zip(poses, poses[1:], strict=False)]
    assert 0.01 < np.median(steps) < 0.045 and max(steps) < 0.06
    assert max(turns) < 4.0
    # Camera axes are OpenCV's: its y axis points roughly down (world z is up).
    assert all(pose[2, 1] < -0.3 for pose in poses)


def test_rgbdv2_pose_file_matches_summary(rgbdv2):
    out, summary = rgbdv2
    for line, pose in zip(
        (out / "pc/01.pose").read_text().splitlines(), summary.scenes[0].poses[0], strict=True
    ):
        qw, qx, qy, qz, tx, ty, tz = map(float, line.split())
        np.testing.assert_allclose(quaternion_to_rotation(qw, qx, qy, qz), pose[:3, :3], atol=1e-7)
        np.testing.assert_allclose([tx, ty, tz], pose[:3, 3], atol=1e-7)


def test_backprojected_depth_lands_on_mesh(seven):
    """Exact depth, written pose and intrinsics -> points on the surface (pixel convention included)."""
    out, summary = seven
    camera = json.loads((out / "synth-00/intrinsics.json").read_text())
    k = intrinsics_matrix(camera["fx"], camera["fy"], camera["cx"], camera["cy"])
    scene = rebuild_scene("7scenes", summary.scenes[0].seed)
    renderer = Renderer(scene, texture_library(), CameraIntrinsics(**camera))
    for seq, frame in (("seq-01", 0), ("seq-02", 3)):
        stem = out / f"synth-00/{seq}/frame-{frame:06d}"
        depth_mm = cv2.imread(str(stem) + ".depth.png", cv2.IMREAD_UNCHANGED)
        assert (depth_mm != 65535).all(), "exact depth has no holes inside a closed room"
        points, _ = depth_to_points(depth_mm / 1000.0, k)
        world = apply_transform(read_pose_txt(Path(str(stem) + ".pose.txt")), points)
        distance = renderer.surface_distance(world)
        assert distance.max() < 0.01
        assert np.quantile(distance, 0.95) < 0.001  # mm rounding only; a half-pixel shift fails this


def test_colour_is_textured(seven):
    out, _ = seven
    rgb = cv2.imread(str(out / "synth-00/seq-01/frame-000001.color.png"))
    gray = cv2.cvtColor(rgb, cv2.COLOR_BGR2GRAY).astype(float)
    assert gray.std() > 15
    # Local texture: few 8x8 blocks are flat.
    blocks = gray[: H // 8 * 8, : W // 8 * 8].reshape(H // 8, 8, W // 8, 8).std(axis=(1, 3))
    assert (blocks < 1.5).mean() < 0.2


def test_intrinsics_json_only_at_non_default_size(tmp_path, seven):
    out, _ = seven
    stored = json.loads((out / "synth-00/intrinsics.json").read_text())
    k = scale_intrinsics(intrinsics_matrix(585.0, 585.0, 320.0, 240.0), W / 640, H / 480)
    assert stored == {"width": W, "height": H, "fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2]}
    generate(SynthConfig(layout="rgbdv2", out=tmp_path, frames=1, progress=False))
    assert (tmp_path / "imgs/scene_01/00000-color.png").exists()
    assert not (tmp_path / "imgs/scene_01/intrinsics.json").exists()
    depth = cv2.imread(str(tmp_path / "imgs/scene_01/00000-depth.png"), cv2.IMREAD_UNCHANGED)
    assert depth.shape == (480, 640)


# Components -----------------------------------------------------------------------------------------


@settings(max_examples=6, deadline=None)
@given(st.integers(0, 2**32), st.sampled_from(["7scenes", "rgbdv2"]))
def test_trajectories_stay_in_free_space_and_look_at_the_scene(seed, layout):
    scene = rebuild_scene(layout, seed)
    style = ROOM if layout == "7scenes" else TABLETOP
    poses = handheld_trajectory(scene, np.random.default_rng(seed), 200, style)
    camera = layout_camera(layout, 32, 24)
    renderer = Renderer(scene, texture_library(), camera)
    positions = poses[:, :3, 3]
    assert (positions > 0.2).all() and (positions < scene.size - 0.2).all()
    assert renderer.surface_distance(positions).min() > 0.05, "the camera must not enter furniture"
    # It looks into the scene at handheld distances, with the focus (the main table's top) often in view.
    focus = np.stack([apply_transform(np.linalg.inv(pose), scene.focus[None])[0] for pose in poses])
    uv, z = project(focus, camera.matrix)
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 32) & (uv[:, 1] >= 0) & (uv[:, 1] < 24)
    assert inside.mean() > 0.3
    median_depth = np.array([np.median(renderer.render(pose).depth) for pose in poses[::10]])
    assert ((median_depth > 0.5) & (median_depth < 5.0)).mean() >= 0.9


def test_texture_library_ships_offline_and_is_textured():
    library = texture_library()
    names = {info.name for info in library.infos}
    assert {"brick", "grass", "gravel", "astronaut", "coffee", "chelsea", "rocket"} <= names
    for k in range(len(library)):
        gray = cv2.cvtColor(library.tile(k, 1), cv2.COLOR_RGB2GRAY)
        assert gray.std() > 8, library.infos[k].name


def test_texture_sampling_mirrors_and_hits_texel_centres():
    library = texture_library()
    names = [i.name for i in library.infos]
    brick, astronaut = names.index("brick"), names.index("astronaut")
    s = library.size
    coords = np.array([[3.0, s + 3.0, -4.0, 2 * s + 3.0], [5.0, 5.0, 5.0, 5.0]])  # (2, 4) u, v
    mirrored = library.sample(np.full(4, brick), coords, np.zeros(4))
    tile = library.tile(brick).astype(np.float32)
    np.testing.assert_allclose(mirrored, tile[5, [3, s - 4, 3, 3]], atol=1.0)
    corners = np.array([[0.0, s - 1.0, 10.0], [0.0, s - 1.0, 20.5]])  # texel centres; one halfway
    picture = library.sample(np.full(3, astronaut), corners, np.zeros(3))
    texels = library.tile(astronaut).astype(np.float32)
    np.testing.assert_allclose(picture[:2], texels[[0, s - 1], [0, s - 1]], atol=1.0)
    np.testing.assert_allclose(picture[2], (texels[20, 10] + texels[21, 10]) / 2, atol=1.0)
    # Level 1 averages 2x2 texels: a level-0 coordinate maps to the matching place one level down.
    coarse = library.sample(np.array([brick]), np.array([[100.5], [60.5]]), np.ones(1))
    np.testing.assert_allclose(coarse[0], library.tile(brick, 1)[30, 50].astype(np.float32), atol=1.0)


def test_box_normals_point_outwards_and_match_winding():
    builder = MeshBuilder(np.random.default_rng(0))
    builder.box((1.0, 2.0, 0.5), (0.4, 0.6, 1.0), Material(0, 500.0), yaw=0.3)
    mesh = builder.build()
    centroid = mesh.corners.mean(axis=1)  # (T, 3)
    outward = ((centroid - [1.0, 2.0, 0.5]) * mesh.normals[:, 0]).sum(1)
    assert (outward > 0).all()
    winding = np.cross(mesh.corners[:, 1] - mesh.corners[:, 0], mesh.corners[:, 2] - mesh.corners[:, 0])
    assert ((winding * mesh.normals[:, 0]).sum(1) > 0).all()
    assert np.isclose(mesh.areas.sum(), 2 * (0.4 * 0.6 + 0.4 * 1.0 + 0.6 * 1.0))


def test_projector_shadows_match_ray_casting():
    scene = rebuild_scene("7scenes", 123)
    camera = layout_camera("7scenes", 160, 120)
    renderer = Renderer(scene, texture_library(), camera)
    pose = handheld_trajectory(scene, np.random.default_rng(0), 1)[0]
    view = renderer.render(pose, projector_baseline=0.075)
    # Ray cast from each surface point to the projector as the reference.
    k = camera.matrix
    points, uv = depth_to_points(view.depth, k)
    world = apply_transform(pose, points)
    projector = pose[:3, 3] + 0.075 * pose[:3, 0]
    direction = projector - world
    start = world + 0.004 * direction / np.linalg.norm(direction, axis=1, keepdims=True)
    blocked = renderer.occluded(start.astype(np.float32), (projector - start)[None].astype(np.float32))[0]
    image_space = view.projector_visible[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    assert blocked.any(), "the view should contain some projector shadow"
    assert (image_space == ~blocked).mean() > 0.98


def test_kinect_noise_statistics():
    rng = np.random.default_rng(0)
    h, w = 240, 320
    for z in (1.0, 2.0, 3.0):
        depth = np.full((h, w), z, np.float32)
        noisy = kinect_depth(depth, np.ones((h, w), np.float32), None, 292.5, rng)
        valid = noisy > 0
        assert 0.95 < valid.mean() < 1.0
        error = noisy[valid] - z
        assert abs(np.median(error)) < 0.01 * z * z
        sigma = np.std(error)
        # ~1.5 mm z^2 axial noise plus a disparity step of z^2 / (8 * b * f) quantisation.
        step = z * z / (8 * 0.075 * 292.5) * (292.5 / 585.0)
        assert 0.5 * 0.0015 * z * z < sigma < 2.0 * np.hypot(0.0015 * z * z, step / np.sqrt(12)) + 1e-4
        assert len(np.unique(noisy[valid])) < 40, "disparity quantisation gives few distinct depths"
    far = kinect_depth(np.full((h, w), 9.0, np.float32), np.ones((h, w), np.float32), None, 292.5, rng)
    assert not (far > 0).any()
    grazing = kinect_depth(
        np.full((h, w), 2.0, np.float32), np.full((h, w), 0.05, np.float32), None, 292.5, rng
    )
    assert not (grazing > 0).any()


def test_projector_visibility_on_a_step():
    depth = np.full((4, 20), 3.0, np.float32)
    depth[:, 10:] = 1.0  # a near surface on the right casts a shadow onto the far one to its left
    visible = projector_visibility(depth, focal=100.0, baseline=0.075)
    shadow = 100 * 0.075 * (1 / 1.0 - 1 / 3.0)  # disparity difference: 5 px
    assert visible[:, 10:].all()
    assert not visible[:, 10 - int(shadow) : 10].any()
    assert visible[:, : 10 - int(np.ceil(shadow))].all()


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(0.0, 80.0, allow_nan=False), min_size=1, max_size=30),
    st.sampled_from([(1000.0, 65535), (1000.0, 0), (5000.0, 0)]),
)
def test_encode_depth_round_trip(values, units):
    scale, invalid = units
    depth = np.array(values, np.float32)[None]
    encoded = encode_depth(depth, scale, invalid)
    # Representable: rounds to a unit in 1..65535, and not onto 65535 when that marks invalid pixels.
    units = np.rint(depth.astype(np.float64) * scale)
    representable = (units >= 1) & (units <= 65535 - (invalid != 0))
    assert ((encoded == invalid) == ~representable).all()
    np.testing.assert_allclose(encoded[representable] / scale, depth[representable], atol=0.5 / scale + 1e-6)


# Exceptions ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--layout", "kitti"], "--layout"),
        (["--layout", "7scenes", "--width", "0"], "--width"),
        (["--layout", "7scenes", "--width", "1.5"], "--width"),
        (["--layout", "7scenes", "--height", "tall"], "--height"),
        (["--layout", "7scenes", "--frames", "-3"], "--frames"),
        (["--layout", "7scenes", "--scenes", "0"], "--scenes"),
        (["--layout", "rgbdv2", "--sequences", "2"], "--sequences"),
        (["--layout", "7scenes", "--role", "dev"], "--role"),
        (["--layout", "7scenes", "--depth-noise", "loud"], "--depth-noise"),
        (["--layout", "rgbdv2", "--depth-scale", "-1"], "--depth-scale"),
    ],
)
def test_bad_arguments_give_one_error_line(tmp_path, capsys, flags, message):
    assert cli.main(["synth", *flags, "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("b23d synth: error: ") and message in err[0]
    assert not (tmp_path / "out").exists(), "nothing may be written for bad arguments"


def test_out_is_a_file(tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("x")
    assert cli.main(["synth", "--layout", "7scenes", "--out", str(target), "--frames", "1"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(target) in err[0]


def test_existing_scene_needs_overwrite(tmp_path, capsys):
    generate(small("7scenes", tmp_path, frames=1, sequences=1))
    args = ["synth", "--layout", "7scenes", "--out", str(tmp_path), "--frames", "1", "--sequences", "1"]
    assert cli.main([*args, "--width", str(W), "--height", str(H)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "synth-00" in err[0] and "--overwrite" in err[0]
    assert cli.main([*args, "--width", str(W), "--height", str(H), "--overwrite"]) == 0


def test_api_rejects_non_integer_sizes(tmp_path):
    with pytest.raises(ValueError, match="--width"):
        generate(small("7scenes", tmp_path, width=80.0))
    with pytest.raises(ValueError, match="--height"):
        generate(small("7scenes", tmp_path, height=True))
