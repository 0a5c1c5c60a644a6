"""Synthetic RGB-D generator: ground truth is right, files are readable, runs are reproducible.

Scenes here are small (160x120 images, few frames) so that the module runs in well under a
minute; the generator code paths are the same as at 640x480.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from click.testing import CliRunner
from scipy import ndimage
from scipy.spatial import cKDTree

from cli import main
from conftest import require_shared
from pipelines.io_formats import (read_camera_poses_log, read_gt_info, read_gt_log,
                                  read_overlap_log)
from pipelines.synthetic import (Renderer, SynthConfig, build_scene, generate_dataset,
                                 generate_scene, make_trajectory)
from pipelines.synthetic.fragments import FragmentFusion, information_matrix
from pipelines.synthetic.furniture import Placed, mesh_object
from pipelines.synthetic.layout import CELL, LAYOUT_KINDS
from pipelines.synthetic.meshes import MAX_TRIANGLES, load_library
from pipelines.synthetic.noise import noisy_depth
from pipelines.synthetic.primitives import MeshBuilder
from pipelines.synthetic.trajectory import obstacle_mask

SMALL = dict(width=160, height=120, frames=60, frames_per_fragment=15)


def _hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def clean_scene(tmp_path_factory) -> Path:
    """Noise-free scene: exact depth, fragments fused from exact depth."""
    folder = tmp_path_factory.mktemp("clean") / "scene"
    generate_scene(folder, seed=11, config=SynthConfig(noise=False, **SMALL), index=0)
    return folder


@pytest.fixture(scope="module")
def noisy_dataset(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("noisy") / "out"
    generate_dataset(folder, scenes=2, seed=5, config=SynthConfig(noise=True, **SMALL))
    return folder


def _point_to_plane(target: o3d.geometry.PointCloud, source: o3d.geometry.PointCloud,
                    transform: np.ndarray, radius: float = 0.0375) -> np.ndarray:
    """|distance| of transformed source points to the tangent planes of their target match."""
    points, normals = np.asarray(target.points), np.asarray(target.normals)
    moved = np.asarray(source.points) @ transform[:3, :3].T + transform[:3, 3]
    distance, index = cKDTree(points).query(moved)
    close = distance < radius
    return np.abs(np.einsum("ij,ij->i", moved[close] - points[index[close]],
                            normals[index[close]]))


def test_fragments_agree_under_ground_truth(clean_scene):
    fragments = clean_scene / "fragments"
    transforms = read_gt_log(fragments / "gt.log")
    assert transforms.num_fragments == 4 and transforms.matrices
    clouds = {i: o3d.io.read_point_cloud(str(fragments / f"cloud_bin_{i}.ply")) for i in range(4)}
    for (i, j), transform in transforms.matrices.items():
        residual = _point_to_plane(clouds[i], clouds[j], transform)
        assert len(residual) > 500
        assert np.median(residual) < 0.002 and np.percentile(residual, 95) < 0.01, (i, j)
    # the check can fail: 2 cm and 1 degree off ground truth is clearly detected
    (i, j), transform = next(iter(transforms.matrices.items()))
    angle = np.radians(1.0)
    wrong = np.array([[np.cos(angle), -np.sin(angle), 0, 0.02],
                      [np.sin(angle), np.cos(angle), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    assert np.percentile(_point_to_plane(clouds[i], clouds[j], wrong @ transform), 95) > 0.01


def test_depth_back_projects_onto_the_mesh_with_open3d_readers(clean_scene):
    mesh = o3d.io.read_triangle_mesh(str(clean_scene / "mesh.ply"))
    assert len(mesh.triangles) > 500 and mesh.has_vertex_colors()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    intrinsic = o3d.io.read_pinhole_camera_intrinsic(str(clean_scene / "camera_intrinsic.json"))
    trajectory = o3d.io.read_pinhole_camera_trajectory(str(clean_scene / "trajectory.log"))
    assert len(trajectory.parameters) == SMALL["frames"]
    for k in (0, 29, 59):
        depth = o3d.io.read_image(str(clean_scene / "depth" / f"{k:06d}.png"))
        cloud = o3d.geometry.PointCloud.create_from_depth_image(
            depth, intrinsic, trajectory.parameters[k].extrinsic, depth_scale=1000.0,
            depth_trunc=1000.0)
        assert len(cloud.points) > 0.25 * SMALL["width"] * SMALL["height"]  # windows: none
        distance = scene.compute_distance(
            o3d.core.Tensor(np.asarray(cloud.points, dtype=np.float32))).numpy()
        assert distance.max() < 0.0015  # millimetre depth quantisation
    # and a wrong pose would not: the next frame's pose misplaces the points
    cloud = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.io.read_image(str(clean_scene / "depth" / "000000.png")), intrinsic,
        trajectory.parameters[20].extrinsic, depth_scale=1000.0, depth_trunc=1000.0)
    assert np.median(scene.compute_distance(
        o3d.core.Tensor(np.asarray(cloud.points, dtype=np.float32))).numpy()) > 0.01


def test_sequence_folder_is_what_open3d_reads(clean_scene):
    intrinsic = o3d.io.read_pinhole_camera_intrinsic(str(clean_scene / "camera_intrinsic.json"))
    assert (intrinsic.width, intrinsic.height) == (160, 120)
    np.testing.assert_allclose(intrinsic.intrinsic_matrix,
                               [[131.25, 0, 79.5], [0, 131.25, 59.5], [0, 0, 1]])
    color = o3d.io.read_image(str(clean_scene / "color" / "000000.png"))
    depth = o3d.io.read_image(str(clean_scene / "depth" / "000059.png"))
    assert np.asarray(color).shape == (120, 160, 3) and np.asarray(color).dtype == np.uint8
    assert np.asarray(depth).dtype == np.uint16 and np.asarray(depth).max() > 500
    assert len(list((clean_scene / "color").glob("*.png"))) == 60
    poses = read_camera_poses_log(clean_scene / "trajectory.log")
    heights = poses[:, 2, 3]
    assert heights.min() >= 0.5 and heights.max() <= 2.0
    assert np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).max() * 30 < 1.0  # m/s


def test_pair_files_read_back_by_open3d_and_project_readers(clean_scene):
    fragments = clean_scene / "fragments"
    transforms = read_gt_log(fragments / "gt.log")
    infos = read_gt_info(fragments / "gt.info")
    overlaps = read_overlap_log(fragments / "gt_overlap.log")
    assert set(overlaps) == {(i, j) for i in range(4) for j in range(i + 1, 4)}
    assert list(infos.matrices) == list(transforms.matrices)
    assert all(overlaps[pair] > 0.1 for pair in transforms.matrices)
    # Open3D reads gt.log as a trajectory: extrinsic = inverse of each 4x4
    as_trajectory = o3d.io.read_pinhole_camera_trajectory(str(fragments / "gt.log"))
    for parameters, transform in zip(as_trajectory.parameters, transforms.matrices.values()):
        np.testing.assert_allclose(parameters.extrinsic, np.linalg.inv(transform), atol=1e-9)
    # gt.log agrees with the fragment poses and gt.info with Open3D's information matrix
    fragment_poses = read_camera_poses_log(fragments / "fragment_poses.log")
    frame_poses = read_camera_poses_log(clean_scene / "trajectory.log")
    np.testing.assert_allclose(fragment_poses, frame_poses[::15][:4], atol=1e-9)
    (i, j), transform = next(iter(transforms.matrices.items()))
    np.testing.assert_allclose(transform, np.linalg.inv(fragment_poses[i]) @ fragment_poses[j],
                               atol=1e-9)
    target = o3d.io.read_point_cloud(str(fragments / f"cloud_bin_{i}.ply"))
    source = o3d.io.read_point_cloud(str(fragments / f"cloud_bin_{j}.ply"))
    rotation_first = o3d.pipelines.registration.get_information_matrix_from_point_clouds(
        source, target, 0.0375, transform)
    order = [3, 4, 5, 0, 1, 2]
    np.testing.assert_allclose(infos.matrices[(i, j)], rotation_first[np.ix_(order, order)],
                               rtol=1e-3)
    np.testing.assert_allclose(information_matrix(np.zeros((2, 3)))[:3, :3], 2 * np.eye(3))


def test_benchmark_split_folders(noisy_dataset):
    manifest = json.loads((noisy_dataset / "synth_config.json").read_text())
    assert len(manifest["scenes"]) == 2 and manifest["seed"] == 5
    for name in manifest["scenes"]:
        union = read_gt_log(noisy_dataset / name / "fragments" / "gt.log")
        match = read_gt_log(noisy_dataset / "3DMatch" / name / "gt.log")
        lomatch = read_gt_log(noisy_dataset / "3DLoMatch" / name / "gt.log")
        overlaps = read_overlap_log(noisy_dataset / "3DMatch" / name / "gt_overlap.log")
        assert all(overlaps[p] > 0.3 for p in match.matrices)
        assert all(0.1 < overlaps[p] <= 0.3 for p in lomatch.matrices)
        assert set(match.matrices) | set(lomatch.matrices) == set(union.matrices)
        assert set(read_gt_info(noisy_dataset / "3DLoMatch" / name / "gt.info").matrices) == \
            set(lomatch.matrices)
        info = json.loads((noisy_dataset / name / "scene.json").read_text())
        assert info["pairs_3dmatch"] == len(match.matrices)
        assert info["pairs_3dlomatch"] == len(lomatch.matrices)


def test_noisy_depth_is_noisy_but_close(noisy_dataset, tmp_path):
    name = json.loads((noisy_dataset / "synth_config.json").read_text())["scenes"][0]
    clean = tmp_path / "clean"
    generate_scene(clean, seed=5, config=SynthConfig(noise=False, **SMALL), index=0)
    exact = np.stack([np.asarray(o3d.io.read_image(str(clean / "depth" / f"{k:06d}.png")))
                      for k in range(0, 60, 10)]).astype(float) / 1000
    noisy = np.stack([np.asarray(o3d.io.read_image(
        str(noisy_dataset / name / "depth" / f"{k:06d}.png"))) for k in range(0, 60, 10)]
    ).astype(float) / 1000
    both = (exact > 0) & (noisy > 0)
    assert 0.005 < 1 - both.sum() / (exact > 0).sum() < 0.3  # some pixels go missing
    error = np.abs(noisy - exact)[both]
    relative = error / exact[both]
    assert np.median(error) > 0.0005 and np.median(relative) < 0.01
    assert noisy[(noisy > 0) & (exact > 5.0)].size == 0 and noisy[noisy > 0].min() >= 0.4
    # fragments fused from noisy depth still agree under the ground truth
    fragments = noisy_dataset / name / "fragments"
    (i, j), transform = next(iter(read_gt_log(fragments / "gt.log").matrices.items()))
    residual = _point_to_plane(o3d.io.read_point_cloud(str(fragments / f"cloud_bin_{i}.ply")),
                               o3d.io.read_point_cloud(str(fragments / f"cloud_bin_{j}.ply")),
                               transform)
    assert np.median(residual) < 0.006


def test_same_seed_same_bytes_and_resume(noisy_dataset, tmp_path):
    again = tmp_path / "again"
    generate_dataset(again, scenes=2, seed=5, config=SynthConfig(noise=True, **SMALL))
    reference = _hashes(noisy_dataset)
    assert _hashes(again) == reference and len(reference) > 250
    # resume regenerates only the missing scene, and the bytes are the same
    names = json.loads((again / "synth_config.json").read_text())["scenes"]
    first_info = again / names[0] / "scene.json"
    stamp = first_info.stat().st_mtime_ns
    for folder in (again / names[1], again / "3DMatch" / names[1]):
        for path in sorted(folder.rglob("*"), reverse=True):
            path.unlink() if path.is_file() else path.rmdir()
        folder.rmdir()
    generate_dataset(again, scenes=2, seed=5, config=SynthConfig(noise=True, **SMALL),
                     resume=True)
    assert first_info.stat().st_mtime_ns == stamp
    assert _hashes(again) == reference
    # a different seed gives a different scene
    other = tmp_path / "other"
    generate_scene(other, seed=6, config=SynthConfig(noise=True, **SMALL), index=0)
    assert _hashes(other)["color/000000.png"] != reference[f"{names[0]}/color/000000.png"]


def test_cli_generates_refuses_and_overwrites(tmp_path):
    runner = CliRunner()
    out = tmp_path / "out"
    args = ["synth", str(out), "--frames", "4", "--frames-per-fragment", "2", "--no-noise"]
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    scene = next(out.glob("synth-000-*"))
    assert len(list((scene / "depth").glob("*.png"))) == 4
    assert (out / "3DMatch" / scene.name / "gt.log").is_file()
    refused = runner.invoke(main, args)
    assert refused.exit_code == 2 and "not empty" in refused.output and \
        "--overwrite" in refused.output
    assert runner.invoke(main, args + ["--resume"]).exit_code == 0
    other = runner.invoke(main, args[:-1] + ["--noise", "--resume"])
    assert other.exit_code == 2 and "different config" in other.output
    assert runner.invoke(main, args + ["--overwrite"]).exit_code == 0


@pytest.mark.parametrize("options, message", [
    (["--frames", "30", "--frames-per-fragment", "50"], "larger than frames"),
    (["--frames", "0"], "frames must be a positive integer"),
    (["--frames-per-fragment", "-1"], "frames_per_fragment must be a positive integer"),
    (["--scenes", "0"], "scenes must be a positive integer"),
    (["--seed", "-3"], "seed must be a non-negative integer"),
    (["--overwrite", "--resume"], "not both"),
])
def test_cli_rejects_impossible_options(tmp_path, options, message):
    result = CliRunner().invoke(main, ["synth", str(tmp_path / "out")] + options)
    assert result.exit_code == 2 and message in result.output
    assert "Traceback" not in result.output and not (tmp_path / "out").exists()


def test_api_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="larger than frames"):
        SynthConfig(frames=10, frames_per_fragment=11)
    with pytest.raises(ValueError, match="width must be a positive integer"):
        SynthConfig(width=0)
    with pytest.raises(ValueError, match="depth_min"):
        SynthConfig(depth_min=6.0)
    (tmp_path / "keep.txt").write_text("user data")
    with pytest.raises(ValueError, match="not empty"):
        generate_scene(tmp_path, seed=0, config=SynthConfig(**SMALL))
    with pytest.raises(ValueError, match="cannot resume"):
        generate_dataset(tmp_path, resume=True, config=SynthConfig(**SMALL))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]


def _overlaps(a, b, eps: float = 1e-6) -> bool:
    """Axis-aligned boxes (mins..., maxs...) share volume."""
    return all(a[k] < b[k + len(a) // 2] - eps and b[k] < a[k + len(a) // 2] - eps
               for k in range(len(a) // 2))


def _corners(placed) -> np.ndarray:
    w, d, _ = placed.item.size
    return placed.to_world([[-w / 2, -d / 2, 0], [w / 2, -d / 2, 0], [w / 2, d / 2, 0],
                            [-w / 2, d / 2, 0]])[:, :2]


def _solids_overlap(a, b, eps: float = 1e-6) -> bool:
    """Rotated boxes of two placed items share volume (separating axis test)."""
    za, zb = (a.position[2], a.position[2] + a.item.size[2]), \
        (b.position[2], b.position[2] + b.item.size[2])
    if za[1] <= zb[0] + eps or zb[1] <= za[0] + eps:
        return False
    ca, cb = _corners(a), _corners(b)
    for corners in (ca, cb):
        for edge in np.diff(np.vstack([corners, corners[:1]]), axis=0):
            axis = np.array([-edge[1], edge[0]])
            pa, pb = ca @ axis, cb @ axis
            if pa.max() <= pb.min() + eps or pb.max() <= pa.min() + eps:
                return False
    return True


def _stands_on(item, parent, eps: float = 1e-6) -> bool:
    """The item's footprint lies inside the parent's (in the parent's frame)."""
    w, d, _ = parent.item.size
    local = (np.column_stack([_corners(item), np.zeros(4)]) - parent.position) @ \
        np.array([[np.cos(parent.yaw), -np.sin(parent.yaw), 0],
                  [np.sin(parent.yaw), np.cos(parent.yaw), 0], [0, 0, 1]])
    return bool((np.abs(local[:, 0]) <= w / 2 + eps).all() and
                (np.abs(local[:, 1]) <= d / 2 + eps).all() and
                parent.position[2] < item.position[2] <= parent.position[2] +
                parent.item.size[2] + eps)


def _floor_footprints_checked(scene) -> list[tuple[float, float, float, float]]:
    """Footprints of the floor items, after checking that they and the raised objects keep
    apart and that each raised object stands on furniture, under the ceiling."""
    floor = [p for p in scene.items if p.position[2] == 0]
    raised = [p for p in scene.items if p.position[2] > 0]
    feet = [p.footprint() for p in floor]
    assert not any(_overlaps(feet[a], feet[b])
                   for a in range(len(feet)) for b in range(a + 1, len(feet)))
    assert not any(_solids_overlap(raised[a], raised[b])
                   for a in range(len(raised)) for b in range(a + 1, len(raised)))
    for item in raised:
        assert item.position[2] + item.item.size[2] <= scene.plan.height
        assert any(_stands_on(item, parent) for parent in scene.items)
    return feet


@pytest.mark.parametrize("kind", LAYOUT_KINDS)
def test_layouts_keep_objects_apart_and_the_camera_clear(kind):
    for seed in range(3):
        scene = build_scene(np.random.default_rng(seed), kind)
        feet = _floor_footprints_checked(scene)
        assert len(feet) >= 2 or kind == "corridor"
        blocked = obstacle_mask(scene)
        for x0, y0, x1, y1 in feet:  # furniture stands inside the rooms, off the walls
            i0, j0 = scene.grid.to_cell([x0, y0]) + 1
            i1, j1 = scene.grid.to_cell([x1, y1]) - 1
            assert (scene.grid.labels[i0:i1 + 1, j0:j1 + 1] >= 0).all()
        if kind in ("multi_room", "corridor"):
            assert any(o.kind == "door" for w in scene.plan.walls for o in w.openings)
        renderer = Renderer(scene.mesh, scene.light, np.eye(3), 4, 3)
        poses = make_trajectory(scene, renderer, 300, 30.0, np.random.default_rng(seed))
        clearance = ndimage.distance_transform_edt(~blocked) * CELL
        cells = scene.grid.to_cell(poses[:, :2, 3])
        assert clearance[cells[:, 0], cells[:, 1]].min() >= 0.2
        assert 0.5 <= poses[:, 2, 3].min() and poses[:, 2, 3].max() <= 2.0
        np.testing.assert_allclose(poses[:, :3, :3] @ poses[:, :3, :3].transpose(0, 2, 1),
                                   np.broadcast_to(np.eye(3), (300, 3, 3)), atol=1e-9)


def test_noise_model_grows_with_depth_and_drops_grazing_and_edge_pixels():
    rng = np.random.default_rng(0)
    ramp = np.linspace(-0.1, 0.1, 160, dtype=np.float32)[None].repeat(120, 0)  # spans steps
    near, far = 1.0 + ramp, 3.0 + ramp
    facing = np.ones((120, 160), np.float32)
    error_near = noisy_depth(near, facing, rng, 0.4, 5.0) - near
    error_far = noisy_depth(far, facing, rng, 0.4, 5.0) - far
    assert np.abs(error_far).mean() > 5 * np.abs(error_near).mean() > 0  # ~ z^2
    assert len(np.unique(noisy_depth(far, facing, rng, 0.4, 5.0))) < 20  # quantised
    assert not noisy_depth(far, np.full_like(far, 0.05), rng, 0.4, 5.0).any()  # grazing
    assert not noisy_depth(far * 2, facing, rng, 0.4, 5.0).any()  # beyond range
    step = np.full((120, 160), 1.0, np.float32)
    step[:, 80:] = 3.0
    edge = noisy_depth(step, facing, rng, 0.4, 5.0)[:, 78:82]
    assert (edge == 0).mean() > 0.3 and (noisy_depth(step, facing, rng, 0.4, 5.0)[:, :70] > 0).all()


def test_long_trajectories_revisit_places():
    """Loop closures for multiway registration: 1000 frames come back to earlier views."""
    for index, kind in enumerate(LAYOUT_KINDS):
        scene = build_scene(np.random.default_rng(index), kind)
        renderer = Renderer(scene.mesh, scene.light, np.eye(3), 4, 3)
        poses = make_trajectory(scene, renderer, 1000, 30.0, np.random.default_rng(index))
        positions, forward = poses[::10, :3, 3], poses[::10, :3, 2]
        near = np.linalg.norm(positions[:, None] - positions[None], axis=2) < 0.3
        alike = forward @ forward.T > np.cos(np.radians(30))
        apart = np.abs(np.subtract.outer(np.arange(100), np.arange(100))) >= 30  # >= 10 s
        assert (near & alike & apart).any(), kind


def test_fusion_leaves_out_a_frame_without_depth_in_range():
    """A view with nothing nearer than depth_max (seen in a 2000-frame sequence) is left out
    of the fragment instead of aborting Open3D's TSDF; the next frame still fuses."""
    intrinsic = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    fusion = FragmentFusion(intrinsic, voxel_size=0.05, depth_max=3.0)
    color = np.full((48, 64, 3), 128, np.uint8)
    fusion.integrate(np.full((48, 64), 5000, np.uint16), color, np.identity(4))
    assert fusion.frames == 0
    fusion.integrate(np.full((48, 64), 1000, np.uint16), color, np.identity(4))
    assert fusion.frames == 1


def test_kinect_v1_model_follows_nguyen_and_adds_flying_pixels_and_holes():
    """The kinect-v1 sensor: axial spread at 2 m near Nguyen et al.'s sigma_z (6.1 mm)
    beside the disparity steps, depths between the two sides of a jump (flying pixels),
    and blobs without depth; icl-nuim has no pixel between the sides."""
    from pipelines.synthetic.noise import nguyen_axial_sigma
    facing = np.ones((240, 320), np.float32)
    assert nguyen_axial_sigma(np.float32(2.0), np.float32(1.0)) == pytest.approx(0.006064, abs=1e-5)
    plane = np.full((240, 320), 2.0, np.float32)
    kinect = noisy_depth(plane, facing, np.random.default_rng(0), 0.4, 5.0, "kinect-v1")
    icl = noisy_depth(plane, facing, np.random.default_rng(0), 0.4, 5.0, "icl-nuim")
    assert np.std(kinect[kinect > 0]) > 1.3 * np.std(icl[icl > 0])
    assert 0.001 < (kinect == 0).mean() < 0.2 and (icl == 0).mean() == 0   # holes
    step = np.full((240, 320), 1.0, np.float32)
    step[:, 160:] = 3.0
    between = {sensor: ((out > 1.2) & (out < 2.8)).sum() for sensor in ("icl-nuim", "kinect-v1")
               for out in [noisy_depth(step, facing, np.random.default_rng(1), 0.4, 5.0, sensor)]}
    assert between["icl-nuim"] == 0 and between["kinect-v1"] > 20
    with pytest.raises(ValueError, match="sensor"):
        noisy_depth(plane, facing, np.random.default_rng(0), 0.4, 5.0, "lidar")


def _write_quad_box_obj(path: Path, size: tuple[float, float, float]) -> None:
    """A box of six quads as an OBJ file (Open3D's reader would skip every face)."""
    corners = [(x, y, z) for x in (0, size[0]) for y in (0, size[1]) for z in (0, size[2])]
    quads = ["1 2 4 3", "5 7 8 6", "1 5 6 2", "3 4 8 7", "1 3 7 5", "2 6 8 4"]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in corners) +
                    "".join(f"f {q}\n" for q in quads))


def _world_vertices(placed: Placed) -> np.ndarray:
    builder = MeshBuilder()
    placed.add_to(builder)
    return builder.build().vertices


def test_mesh_loader_levels_normalises_and_keeps_colours(tmp_path):
    """y-up groups turn z-up, quad OBJ files triangulate, meshes fill their unit box, vertex
    colours survive; point clouds and flat meshes are left out."""
    root = tmp_path / "meshes"
    scan = o3d.geometry.TriangleMesh.create_box(0.1, 0.4, 0.2)  # tall along y
    scan.paint_uniform_color([1.0, 0.0, 0.0])
    (root / "stanford_scans").mkdir(parents=True)
    o3d.io.write_triangle_mesh(str(root / "stanford_scans" / "tall_scan.ply"), scan)
    _write_quad_box_obj(root / "misc_furniture" / "box_armchair.obj", (2.0, 3.0, 1.0))
    (root / "rgbd_scenes_v2_real").mkdir()
    o3d.io.write_point_cloud(str(root / "rgbd_scenes_v2_real" / "cloud.ply"),
                             scan.sample_points_uniformly(100))
    (root / "modelnet_subset").mkdir()
    (root / "modelnet_subset" / "flat_table.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n"
                                                           "3 0 1 2\n")
    library = load_library(str(root))
    assert [a.name for a in library.floor] == ["misc_furniture/box_armchair"]
    assert [a.name for a in library.small] == ["stanford_scans/tall_scan"]
    chair, figurine = library.floor[0], library.small[0]
    assert len(chair.triangles) == 12
    np.testing.assert_allclose(chair.proportions, [2 / 3, 1 / 3, 1])  # y was up
    np.testing.assert_allclose(figurine.proportions, [0.25, 0.5, 1])
    for asset in (chair, figurine):
        np.testing.assert_allclose(asset.vertices.min(0), [-0.5, -0.5, 0], atol=1e-12)
        np.testing.assert_allclose(asset.vertices.max(0), [0.5, 0.5, 1], atol=1e-12)
    rng = np.random.default_rng(0)
    armchair = mesh_object(rng, chair)
    assert 0.8 <= armchair.size[2] <= 1.0 and max(armchair.size) <= 1.0
    small = mesh_object(rng, figurine, max_height=0.05)
    assert small.size[2] == pytest.approx(0.05)
    soup = MeshBuilder()
    Placed(small, (1.0, 2.0, 0.7), 0.3).add_to(soup)
    np.testing.assert_allclose(soup.build().colors, np.broadcast_to([1.0, 0, 0], (12, 3)))


def test_object_meshes_folder_must_hold_meshes(tmp_path):
    missing, empty = tmp_path / "missing", tmp_path / "empty"
    with pytest.raises(ValueError, match=f"{missing} is not a folder; expected <folder>/<group>"):
        SynthConfig(object_meshes=missing)
    empty.mkdir()
    (empty / "notes.txt").write_text("no meshes here")
    with pytest.raises(ValueError, match="has no .off/.obj/.ply meshes; expected"):
        SynthConfig(object_meshes=empty)
    (empty / "scans").mkdir()
    o3d.io.write_point_cloud(str(empty / "scans" / "cloud.ply"), o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(np.random.default_rng(0).random((10, 3)))))
    with pytest.raises(ValueError, match="no mesh with triangles"):
        load_library(str(empty))
    result = CliRunner().invoke(main, ["synth", str(tmp_path / "out"), "--object-meshes",
                                       str(missing)])
    assert result.exit_code == 2 and "is not a folder" in result.output
    assert not (tmp_path / "out").exists()


def test_real_meshes_stand_upright_on_the_floor_and_supports():
    """ModelNet furniture and chairs on the floor (0.5-2 m), Stanford scans and monitors on
    supports (10-40 cm), each filling its box, apart from everything else."""
    library = load_library(str(require_shared("assets", "object_meshes")))
    assert (len(library.floor), len(library.small)) == (10, 8)  # no point cloud, no tilted scan
    assert all(len(a.triangles) <= 2 * MAX_TRIANGLES for a in library.floor + library.small)
    for kind, seed in (("room", 0), ("multi_room", 1)):
        scene = build_scene(np.random.default_rng(seed), kind, library)
        plain = build_scene(np.random.default_rng(seed), kind)
        assert scene.summary()["triangles"] > plain.summary()["triangles"] + 5000
        _floor_footprints_checked(scene)
        meshes = [p for p in scene.items if p.item.kind.startswith("mesh:")]
        floor = [p for p in meshes if p.position[2] == 0]
        assert floor and len(meshes) > len(floor)
        for placed in meshes:
            vertices, (w, d, h) = _world_vertices(placed), placed.item.size
            assert vertices[:, 2].min() == pytest.approx(placed.position[2])
            assert vertices[:, 2].max() == pytest.approx(placed.position[2] + h)
            x0, y0, x1, y1 = placed.footprint()
            assert (vertices[:, :2] >= [x0 - 1e-9, y0 - 1e-9]).all()
            assert (vertices[:, :2] <= [x1 + 1e-9, y1 + 1e-9]).all()
            assert 0.5 <= max(w, d, h) <= 2.0 if placed in floor else max(w, d, h) <= 0.4


def test_real_meshes_in_the_files_and_the_same_bytes_again(tmp_path):
    folder = str(require_shared("assets", "object_meshes"))
    tiny = dict(width=80, height=60, frames=20, frames_per_fragment=10)
    config = SynthConfig(object_meshes=folder, **tiny)
    first, again = tmp_path / "first" / "scene", tmp_path / "again" / "scene"
    generate_scene(first, seed=3, config=config, index=1)
    load_library.cache_clear()  # the second scene reads and simplifies the meshes again
    generate_scene(again, seed=3, config=config, index=1)
    assert _hashes(first) == _hashes(again)
    info = json.loads((first / "scene.json").read_text())
    assert info["config"]["object_meshes"] == folder
    assert any(kind.startswith("mesh:") for kind in info["scene"]["objects"])
    plain = tmp_path / "plain"
    generate_dataset(plain, seed=3, config=SynthConfig(**tiny))
    assert "object_meshes" not in json.loads((plain / "synth_config.json").read_text())["config"]
    triangles = {name: len(o3d.io.read_triangle_mesh(str(path)).triangles) for name, path in
                 (("meshes", first / "mesh.ply"),
                  ("plain", next(plain.glob("synth-*")) / "mesh.ply"))}
    assert triangles["meshes"] == info["scene"]["triangles"] > triangles["plain"]
    with pytest.raises(ValueError, match="different config"):
        generate_dataset(plain, seed=3, config=config, resume=True)


def test_procedural_rooms_are_unchanged_without_meshes():
    """The random draws without a mesh folder are those of the procedural generator."""
    scene = build_scene(np.random.default_rng(0), "room")
    assert scene.summary()["objects"] == {"books": 6, "box": 21, "cabinet": 1, "chair": 2,
                                          "cylinder": 17, "plant": 1, "shelf": 1, "table": 2,
                                          "table_lamp": 6}
    assert scene.summary()["triangles"] == 3996
