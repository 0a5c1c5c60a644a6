"""End-to-end multiway reconstruction on the real RGB-D frames of ../shared/data."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import pygltflib
import pytest
from click.testing import CliRunner

from cli import main
from conftest import blank_depth
from pipelines import reconstruct
from pipelines.evaluation.trajectory import evaluate_trajectory_files
from pipelines.io_formats import read_camera_poses_log, read_trajectory_log
from pipelines.reconstruction.fragments import fragment_poses
from pipelines.reconstruction.scene import compose_frame_poses

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
FRAMES = SHARED / "data" / "rgbd_frames"
REPO = Path(__file__).resolve().parents[1]
# 5 frames: fragments of 2 frames give 3 fragments, i.e. 2 odometry edges and 1 loop closure;
# a 1.2 cm TSDF voxel keeps the test quick.
CONFIG = {"global_registration": "fpfh-ransac", "n_frames_per_fragment": 2,
          "tsdf_cubic_size": 6.0}

pytestmark = pytest.mark.skipif(not FRAMES.is_dir(), reason="../shared/data/rgbd_frames absent")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reconstruction")
    return out, reconstruct(FRAMES, out, CONFIG)


def test_fragments_in_worker_processes_equal_one_process(run, tmp_path):
    """`python_multi_threading` (the default) makes fragments in parallel processes; one
    process gives the same files, byte for byte."""
    out, report = run
    assert report["stages"]["fragments"]["workers"] == min(os.cpu_count() or 1, 3)
    single = reconstruct(FRAMES, tmp_path / "single", {**CONFIG, "python_multi_threading": False})
    assert single["stages"]["fragments"]["workers"] == 1
    for path in sorted((out / "fragments").iterdir()):
        assert path.read_bytes() == (tmp_path / "single" / "fragments" / path.name).read_bytes()
    assert ((out / "scene" / "trajectory.log").read_bytes()
            == (tmp_path / "single" / "scene" / "trajectory.log").read_bytes())


def test_a_sequence_shorter_than_one_fragment_reconstructs(tmp_path):
    """5 frames and 100 frames per fragment: one fragment, nothing to register; its frames'
    poses are the fragment's own, and the scene is fused from them."""
    report = reconstruct(FRAMES, tmp_path / "out", {**CONFIG, "n_frames_per_fragment": 100})
    assert report["stages"]["fragments"]["fragments"] == 1
    assert report["stages"]["registration"]["pairs"] == 0
    frame_poses = read_camera_poses_log(tmp_path / "out" / "scene" / "trajectory.log")
    np.testing.assert_allclose(frame_poses, fragment_poses(tmp_path / "out", 0), atol=1e-9)
    assert len(o3d.io.read_triangle_mesh(str(tmp_path / "out" / "scene" / "integrated.ply"))
               .triangles) > 1000


def test_an_error_in_a_worker_is_the_pipeline_error(tmp_path):
    """A fragment whose frames all lack depth fails in its worker process (its warnings
    print there); the error reaches the caller as the same clear ValueError."""
    frames = tmp_path / "frames"
    shutil.copytree(FRAMES, frames)
    for name in ("00002.png", "00003.png"):
        blank_depth(frames / "depth" / name)
    with pytest.raises(ValueError, match=r"fragment 1 \(frames 2-3\) fused to an empty "
                       "point cloud"):
        reconstruct(frames, tmp_path / "out", CONFIG)


def test_mesh_is_non_empty_and_coloured(run):
    out, report = run
    mesh = o3d.io.read_triangle_mesh(str(out / "scene" / "integrated.ply"))
    assert len(mesh.vertices) > 20000 and len(mesh.triangles) > 20000
    assert mesh.has_vertex_colors()
    assert report["stages"]["scene"]["mesh_vertices"] == len(mesh.vertices)
    assert len(o3d.io.read_point_cloud(str(out / "scene" / "integrated_points.ply")).points)


def test_preview_shows_the_scene(run):
    """scene/preview.png is a render of the fused mesh: the scene covers a good part of the
    picture, in more than one shade (a lit surface, not a flat fill)."""
    out, report = run
    assert report["stages"]["preview"]["written"] is True
    image = np.asarray(o3d.io.read_image(str(out / "scene" / "preview.png")))[..., :3]
    assert image.shape == (720, 960, 3)
    background = image[0, 0].astype(int)
    covered = np.abs(image.astype(int) - background).sum(axis=2) > 30
    assert 0.05 < covered.mean() < 0.95
    assert len(np.unique(image[covered].reshape(-1, 3) // 16, axis=0)) > 20


def test_trajectory_matches_given_poses(run):
    out, _ = run
    result = evaluate_trajectory_files(out / "scene" / "trajectory.log",
                                       FRAMES / "odometry.log")
    assert result.summary["frames"] == 5
    assert result.ate_rmse < 0.01  # metres; measured ~0.001
    estimated = read_camera_poses_log(out / "scene" / "trajectory.log")
    given = read_camera_poses_log(FRAMES / "odometry.log")
    for k in range(1, 5):  # relative motion from frame 0, so no alignment is involved
        ours = np.linalg.inv(estimated[0]) @ estimated[k]
        theirs = np.linalg.inv(given[0]) @ given[k]
        assert np.linalg.norm(ours[:3, 3] - theirs[:3, 3]) < 0.01
        cosine = (np.trace(ours[:3, :3].T @ theirs[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(min(cosine, 1.0))) < 1.0


def test_tum_trajectory_agrees_with_log(run):
    out, _ = run
    log = evaluate_trajectory_files(out / "scene" / "trajectory.log", FRAMES / "odometry.log")
    tum = evaluate_trajectory_files(out / "scene" / "trajectory_tum.txt",
                                    FRAMES / "odometry.log")
    assert tum.summary["frames"] == 5
    assert abs(tum.ate_rmse - log.ate_rmse) < 1e-6


def test_glb_loads_back_with_vertex_colours(run):
    out, _ = run
    mesh = o3d.io.read_triangle_mesh(str(out / "scene" / "integrated.ply"))
    gltf = pygltflib.GLTF2.load_binary(str(out / "scene" / "scene.glb"))
    primitive = gltf.meshes[0].primitives[0]
    assert gltf.accessors[primitive.attributes.POSITION].count == len(mesh.vertices)
    assert gltf.accessors[primitive.attributes.COLOR_0].count == len(mesh.vertices)
    assert gltf.accessors[primitive.indices].count == 3 * len(mesh.triangles)
    view = gltf.bufferViews[gltf.accessors[primitive.attributes.POSITION].bufferView]
    positions = np.frombuffer(gltf.binary_blob()[view.byteOffset:view.byteOffset
                                                 + view.byteLength], dtype=np.float32)
    assert np.allclose(positions.reshape(-1, 3), np.asarray(mesh.vertices), atol=1e-6)


def test_outputs_and_report(run):
    out, report = run
    for name in ("global_registration", "global_registration_optimized",
                 "refined_registration", "refined_registration_optimized"):
        assert len(o3d.io.read_pose_graph(str(out / "scene" / f"{name}.json")).nodes) == 3
    assert sorted(p.name for p in (out / "fragments").glob("*.ply")) == [
        "fragment_000.ply", "fragment_001.ply", "fragment_002.ply"]
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk["stages"].keys() == report["stages"].keys() == {
        "fragments", "registration", "optimization", "refinement", "frames", "scene", "preview"}
    frames = o3d.io.read_pose_graph(str(out / "scene" / "frame_registration_optimized.json"))
    assert len(frames.nodes) == on_disk["stages"]["frames"]["frames"] == 5
    assert on_disk["stages"]["frames"]["odometry_between_fragments"] == 2
    # all 5 frames lie within FRAME_PAIR_SPACING of each other: no frame pair is registered
    assert sum(on_disk["stages"]["frames"]["frame_pairs"].values()) == 0
    assert on_disk["frame_level_optimization_used"]
    registration = on_disk["stages"]["registration"]
    assert registration["odometry_edges"] == 2 and registration["loop_closure_candidates"] == 1
    assert registration["loop_closures_kept"] + registration["loop_closures_rejected"] == 1
    assert all("seconds" in stage for stage in on_disk["stages"].values())
    # depth_max "auto" (the default): these frames fit in Open3D's 3 m, which the report states
    assert on_disk["depth_max_auto"] and on_disk["config"]["depth_max"] == 3.0


def test_rerun_resumes_everything(run, tmp_path):
    out, _ = run
    before = (out / "scene" / "trajectory.log").read_bytes()
    stale = out / "scene" / ".integrated.k2j4.tmp.ply"  # what a kill mid-write leaves
    stale.write_bytes(b"half a mesh")
    config_file = tmp_path / "config.json"
    config_file.write_text(json.dumps(CONFIG))
    report = reconstruct(FRAMES, out, config_file)
    assert all(stage["resumed"] for stage in report["stages"].values())
    assert (out / "scene" / "trajectory.log").read_bytes() == before
    assert not stale.exists() and report["stale_temporary_files_removed"] == 1


def test_changed_backend_keeps_fragments_and_redoes_registration(run, tmp_path):
    out, _ = run
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    report = reconstruct(FRAMES, copy, {**CONFIG, "global_registration": "fgr"})
    assert report["stages"]["fragments"]["resumed"]
    assert not report["stages"]["registration"]["resumed"]
    assert report["stages"]["registration"]["backend"] == "fgr"


def test_without_frame_level_optimization_the_scene_is_redone_only(run, tmp_path):
    """Off: the scene takes fragment pose x frame-in-fragment pose, as before the stage."""
    out, _ = run
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    report = reconstruct(FRAMES, copy, {**CONFIG, "frame_level_optimization": False})
    assert all(report["stages"][name]["resumed"]
               for name in ("fragments", "registration", "optimization", "refinement"))
    assert "frames" not in report["stages"] and not report["stages"]["scene"]["resumed"]
    assert not report["frame_level_optimization_used"]
    final = o3d.io.read_pose_graph(str(copy / "scene" / "refined_registration_optimized.json"))
    expected = compose_frame_poses([node.pose for node in final.nodes],
                                   [fragment_poses(copy, i) for i in range(len(final.nodes))])
    written = read_camera_poses_log(copy / "scene" / "trajectory.log")
    np.testing.assert_allclose(np.stack(written), np.stack(expected), atol=1e-6)


def test_loop_closure_discovery_redoes_refinement_only(run, tmp_path):
    out, _ = run
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    report = reconstruct(FRAMES, copy, {**CONFIG, "discover_loop_closures": True})
    stages = report["stages"]
    assert all(stages[name]["resumed"] for name in ("fragments", "registration", "optimization"))
    assert not stages["refinement"]["resumed"]
    discovered = stages["refinement"]["loop_closures_discovered"]
    assert stages["refinement"]["edges_refined"] == stages["optimization"]["edges_out"] + len(
        discovered)
    ate = evaluate_trajectory_files(copy / "scene" / "trajectory.log",
                                    FRAMES / "odometry.log").ate_rmse
    assert ate < 0.01  # metres, as without discovery


@pytest.mark.parametrize("kill_when", ["fragments/fragment_000.json", ".state/fragments.json"])
def test_resume_after_kill_gives_same_trajectory(run, tmp_path, kill_when):
    """Killed while the first fragment is made, or after the "fragments" stage; the rerun ends the same."""
    out, _ = run
    killed = tmp_path / "killed"
    code = (f"import sys; sys.path.insert(0, {str(REPO)!r}); from pipelines import reconstruct; "
            f"reconstruct({str(FRAMES)!r}, {str(killed)!r}, {CONFIG!r})")
    process = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.monotonic() + 120
    while not (killed / kill_when).exists():
        assert process.poll() is None, "the run ended before it could be killed"
        assert time.monotonic() < deadline
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert not (killed / "scene" / "trajectory.log").exists(), "killed too late to test resume"
    report = reconstruct(FRAMES, killed, CONFIG)
    assert report["stages"]["fragments"]["resumed"] == (kill_when == ".state/fragments.json")
    assert ((killed / "scene" / "trajectory.log").read_bytes()
            == (out / "scene" / "trajectory.log").read_bytes())
    assert ((killed / "scene" / "integrated.ply").read_bytes()
            == (out / "scene" / "integrated.ply").read_bytes())


def _write_sphere(path: Path) -> None:
    """A 1.5 m sphere's vertices as a fragment: it matches nothing in a room."""
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=1.5, resolution=100)
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(sphere.vertices))


def test_fragment_folder_input_skips_stage_one(run, tmp_path):
    """Fragments 0, 2, 3 are the RGB-D run's; fragment 1 is a sphere, which matches nothing
    in a room, so it is not placed (named, with the reason) and left out of the trajectory
    (entries 0, 2, 3). With render_preview off no picture is rendered."""
    out, _ = run
    folder = tmp_path / "fragments"
    folder.mkdir()
    for i, k in ((0, 0), (2, 1), (3, 2)):
        shutil.copy(out / "fragments" / f"fragment_{k:03d}.ply", folder / f"cloud_bin_{i}.ply")
    _write_sphere(folder / "cloud_bin_1.ply")
    report = reconstruct(folder, tmp_path / "out", {**CONFIG, "render_preview": False})
    assert report["input_kind"] == "fragments" and "fragments" not in report["stages"]
    assert "preview" not in report["stages"] and report["outputs"]["preview"] is None
    assert not (tmp_path / "out" / "scene" / "preview.png").exists()
    assert report["depth_max_auto"] is None      # no depth is read
    registration = report["stages"]["registration"]
    assert registration["fragments_in_graph"] == [0, 2, 3]
    placed = {str(folder / f"cloud_bin_{i}.ply") for i in (0, 2, 3)}
    assert {entry["fragment"] for entry in registration["fragments_unconfirmed"]} <= placed
    [not_placed] = registration["fragments_not_placed"]
    assert not_placed["fragment"] == str(folder / "cloud_bin_1.ply")
    # the last pass ICPs every pair the placement overlaps, from it (refine_from_placement)
    last_pass = report["stages"]["refinement"]["from_placement"]
    assert last_pass["edges_refined"] >= 2 and last_pass["icp_kept_initial"] == 0
    without = reconstruct(folder, tmp_path / "without", {**CONFIG, "render_preview": False,
                                                         "refine_from_placement": False})
    assert "from_placement" not in without["stages"]["refinement"]
    assert not_placed["reason"].startswith("no pair of it passed the weak-edge rule (best: ")
    entries = read_trajectory_log(tmp_path / "out" / "scene" / "trajectory.log")
    assert [meta[0] for meta, _ in entries] == [0, 2, 3]
    rgbd = o3d.io.read_pose_graph(str(out / "scene" / "refined_registration_optimized.json"))
    for (_, pose), node in zip(entries, rgbd.nodes):
        assert np.linalg.norm(pose[:3, 3] - np.asarray(node.pose)[:3, 3]) < 0.02
    gltf = pygltflib.GLTF2.load_binary(str(tmp_path / "out" / "scene" / "scene.glb"))
    assert gltf.meshes[0].primitives[0].mode == pygltflib.POINTS


def test_a_folder_where_no_pair_registers_is_the_first_fragment_named_so(run, tmp_path):
    """A room and a sphere: their pair fails the weak-edge rule, so the scene is the first
    fragment alone, the sphere is named with its reason, and the console says what to try."""
    out, _ = run
    folder = tmp_path / "fragments"
    folder.mkdir()
    shutil.copy(out / "fragments" / "fragment_000.ply", folder / "cloud_bin_0.ply")
    _write_sphere(folder / "cloud_bin_1.ply")
    config = tmp_path / "config.json"
    config.write_text(json.dumps({**CONFIG, "render_preview": False}))
    result = CliRunner().invoke(main, ["reconstruct", str(folder), "--out", str(tmp_path / "out"),
                                       "--config", str(config), "--quiet"])
    assert result.exit_code == 0, result.output
    assert f"not placed: {folder / 'cloud_bin_1.ply'}: no pair of it passed" in result.output
    assert "the scene is the first fragment alone" in result.output
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["stages"]["registration"]["fragments_in_graph"] == [0]
    entries = read_trajectory_log(tmp_path / "out" / "scene" / "trajectory.log")
    assert [meta[0] for meta, _ in entries] == [0]
    np.testing.assert_allclose(entries[0][1], np.identity(4), atol=1e-9)


@pytest.mark.slow
def test_geotransformer_backend_runs_in_the_pipeline(tmp_path):
    """Plumbing of the default back-end with the reference's deterministic test weights
    (untrained, so the loop closure is expected to fail the weak-edge rule)."""
    torch = pytest.importorskip("torch")
    golden = SHARED / "reference" / "golden_weights.py"
    if not golden.is_file():
        pytest.skip("../shared/reference/golden_weights.py absent")
    sys.path.insert(0, str(golden.parent))
    try:
        from golden_weights import golden_state_dict
    finally:
        sys.path.pop(0)
    weights = tmp_path / "golden.pth"
    torch.save({k: torch.as_tensor(v) for k, v in golden_state_dict("3dmatch").items()}, weights)
    report = reconstruct(FRAMES, tmp_path / "out", {**CONFIG, "global_registration":
                                                    "geotransformer",
                                                    "geotransformer_weights": str(weights)})
    registration = report["stages"]["registration"]
    assert registration["backend"] == "geotransformer"
    loop = [e for e in registration["edges"] if e["kind"] == "loop_closure"]
    assert len(loop) == 1 and loop[0]["overlap"] is not None and loop[0]["reason"]
    assert (tmp_path / "out" / "scene" / "scene.glb").is_file()


def test_geotransformer_cache_key_follows_the_weight_file(tmp_path):
    """Pair results are cached per weight file content: re-exported weights (other inference
    settings) or an updated bundled file give new keys, the same bytes the same key."""
    from o3d_geotr.api import DEFAULT_WEIGHTS
    from pipelines.training.export import export_weights
    from pipelines.reconstruction.backends import backend_settings
    from pipelines.reconstruction.config import load_config
    config = load_config(None, {})
    bundled = backend_settings("geotransformer", config)
    copy = tmp_path / "copy.pth"
    shutil.copy(DEFAULT_WEIGHTS, copy)
    other = export_weights(DEFAULT_WEIGHTS, tmp_path / "one_pass.pth", {"orientations": 1})
    as_copy = backend_settings("geotransformer", config.replace(geotransformer_weights=str(copy)))
    as_other = backend_settings("geotransformer", config.replace(geotransformer_weights=str(other)))
    assert as_copy["weights_digest"] == bundled["weights_digest"]
    assert as_other["weights_digest"] != bundled["weights_digest"]
    # More network passes are other answers; one pass keys pairs as it always did.
    assert "orientations" not in bundled
    assert backend_settings("geotransformer", config.replace(geotransformer_orientations=3)) == {
        **bundled, "orientations": 3}


def test_geotransformer_back_end_runs_the_configured_network_passes():
    """`geotransformer_orientations` reaches the model: the back-end's answer is the one of
    `registration_geotransformer` with that many passes, and it registers the real demo
    pair with its source turned by 150 degrees (one pass of the bundled weights is off by
    metres there)."""
    import o3d_geotr
    from pipelines.reconstruction.backends import geotransformer_model, register_global
    from pipelines.reconstruction.config import load_config
    folder = SHARED / "data" / "demo_pair"
    source, target = (o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.load(folder / name)))
                      for name in ("src.npy", "ref.npy"))
    turn = np.identity(4)
    turn[:3, :3] = o3d.geometry.get_rotation_matrix_from_axis_angle([0.0, 0.0, np.radians(150)])
    source.transform(turn)
    config = load_config(None, {"geotransformer_orientations": 3})
    answer = register_global("geotransformer", source, target, config).transformation
    np.testing.assert_allclose(answer, o3d_geotr.registration_geotransformer(
        source, target, model=geotransformer_model(""), orientations=3).transformation)
    truth = np.load(folder / "gt.npy") @ np.linalg.inv(turn)
    assert np.linalg.norm(answer[:3, 3] - truth[:3, 3]) < 0.2


def test_every_fragment_left_out_is_named_with_its_reason():
    """Fragments 0-1-2 are linked; 3-4 are linked only to each other; 5 has no kept edge."""
    from pipelines.reconstruction.registration import largest_component, not_placed_reasons

    def edge(s, t, kept, overlap):
        return {"source": s, "target": t, "kept": kept, "overlap": overlap,
                "reason": f"overlap {overlap:.3f}" + ("" if kept else " < min_overlap_ratio 0.3")}
    edges = [edge(0, 1, True, 0.6), edge(1, 2, True, 0.5), edge(3, 4, True, 0.4),
             edge(2, 5, False, 0.2), edge(4, 5, False, 0.1)]
    nodes = largest_component(6, edges)
    assert nodes == [0, 1, 2]
    reasons = not_placed_reasons(6, nodes, edges)
    assert sorted(reasons) == [3, 4, 5]
    assert reasons[3].startswith("its kept edges link it only to fragment(s) [4], outside")
    assert reasons[5] == ("no pair of it passed the weak-edge rule (best: with fragment 2, "
                          "overlap 0.200 < min_overlap_ratio 0.3)")


def test_a_fragment_whose_registrations_were_contradicted_is_named_so():
    from pipelines.reconstruction.registration import largest_component, not_placed_reasons
    edges = [{"source": 0, "target": 1, "kept": True, "overlap": 0.6, "reason": "overlap 0.600"},
             {"source": 1, "target": 2, "kept": False, "overlap": 0.5, "contradicted": True,
              "reason": "contradicted: off the placement that 1 other edges agree on by 2.00 m"},
             {"source": 0, "target": 2, "kept": False, "overlap": 0.1,
              "reason": "overlap 0.100 < min_overlap_ratio 0.3"}]
    nodes = largest_component(3, edges)
    assert not_placed_reasons(3, nodes, edges) == {2: (
        "its registrations that passed the weak-edge rule contradict the others (best: with "
        "fragment 1, contradicted: off the placement that 1 other edges agree on by 2.00 m)")}
