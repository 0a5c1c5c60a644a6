"""Bad input and settings give clear errors naming the file (Python and CLI)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from click.testing import CliRunner

from cli import main
from conftest import blank_depth, require_shared
from pipelines import reconstruct
from pipelines.reconstruction.cli import metres_or_auto
from pipelines.reconstruction.config import (DEFAULT_CONFIG, STAGE_SETTINGS,
                                            ReconstructionConfig, load_config)
from pipelines.reconstruction.depth_range import auto_depth_max, sample_frame_indices
from pipelines.reconstruction.inputs import FragmentSet, RGBDSequence, discover_input, read_fragment
from pipelines.reconstruction.workers import worker_count

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
FRAMES = SHARED / "data" / "rgbd_frames"
needs_frames = pytest.mark.skipif(not FRAMES.is_dir(), reason="../shared/data absent")


@pytest.fixture
def frames(tmp_path):
    copy = tmp_path / "frames"
    shutil.copytree(FRAMES, copy)
    for path in copy.rglob("*"):
        path.chmod(0o644 if path.is_file() else 0o755)
    return copy


def error_of(path, config=None) -> str:
    with pytest.raises(ValueError) as info:
        discover_input(path, load_config(None, config))
    return str(info.value)


@needs_frames
def test_valid_folder_is_discovered(frames):
    sequence = discover_input(frames, load_config())
    assert isinstance(sequence, RGBDSequence) and len(sequence) == 5
    assert sequence.intrinsic.get_focal_length() == (525.0, 525.0)
    assert sequence.intrinsic_source.endswith("camera_intrinsic.json")


@needs_frames
def test_primesense_default_without_intrinsics(frames):
    (frames / "camera_intrinsic.json").unlink()
    sequence = discover_input(frames, load_config())
    assert "PrimeSense" in sequence.intrinsic_source


@needs_frames
def test_image_folder_layout_is_accepted(frames):
    (frames / "color").rename(frames / "image")
    assert len(discover_input(frames, load_config())) == 5


@needs_frames
def test_missing_depth_names_the_colour_file(frames):
    (frames / "depth" / "00003.png").unlink()
    message = error_of(frames)
    assert "00003.jpg" in message and "no depth image" in message


@needs_frames
def test_extra_depth_names_the_depth_file(frames):
    shutil.copy(frames / "depth" / "00004.png", frames / "depth" / "00005.png")
    message = error_of(frames)
    assert "00005.png" in message and "no colour image" in message


@needs_frames
def test_unreadable_image_is_named(frames):
    (frames / "color" / "00002.jpg").write_bytes(b"not an image at all")
    message = error_of(frames)
    assert "00002.jpg" in message and "not a readable" in message


@needs_frames
def test_truncated_depth_is_named(frames):
    path = frames / "depth" / "00000.png"
    path.write_bytes(path.read_bytes()[:200])
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        message = error_of(frames)
    assert "00000.png" in message and "truncated" in message


@needs_frames
def test_wrong_depth_scale_is_explained(frames):
    message = error_of(frames, {"depth_scale": 1.0})
    assert "00000.png" in message and "depth_scale" in message and "1000" in message


@needs_frames
def test_first_view_beyond_depth_max_warns_and_goes_on(frames):
    """Plausible units but a far first view (a large room): a warning naming the file and the
    setting, with a value to raise it to, not an error; fusion keeps the pixels nearer than
    depth_max."""
    with pytest.warns(UserWarning, match=r"00000.png: 100% of its depth is beyond depth_max "
                      r"0.5 m.*raise depth_max, e.g. to \d\.\d m"):
        sequence = discover_input(frames, load_config(None, {"depth_max": 0.5}))
    assert len(sequence) == 5


@needs_frames
def test_a_frame_without_depth_is_left_out_with_a_warning(frames, tmp_path):
    """A sensor dropout (one all-zero depth image) in a real scan: the reconstruction goes
    on. The frame is named in one warning (made in a worker process, given in the caller's),
    counted in the report, not fused, and its odometry fails (identity, weak edge) instead
    of aborting Open3D's ICP or TSDF."""
    blank_depth(frames / "depth" / "00002.png")
    with pytest.warns(UserWarning) as caught:
        report = reconstruct(frames, tmp_path / "out", {
            "global_registration": "fpfh-ransac", "n_frames_per_fragment": 2,
            "tsdf_cubic_size": 6.0})
    named = [str(w.message) for w in caught if "no depth within depth_max" in str(w.message)]
    assert len(named) == 1 and named[0].startswith("1 frame(s)")
    assert named[0].endswith("depth/00002.png")
    assert report["stages"]["fragments"]["workers"] == worker_count(3)   # 3 fragments
    assert report["stages"]["fragments"]["frames_without_depth"] == 1
    assert report["stages"]["fragments"]["odometry_failures"] == 1
    assert report["stages"]["scene"]["frames_without_depth"] == 1
    assert report["stages"]["scene"]["mesh_vertices"] > 0
    trajectory = (tmp_path / "out" / "scene" / "trajectory.log").read_text().splitlines()
    assert len(trajectory) == 5 * 5


@needs_frames
def test_eight_bit_depth_is_refused(frames):
    path = frames / "depth" / "00000.png"
    depth = np.asarray(o3d.io.read_image(str(path)))
    o3d.io.write_image(str(path), o3d.geometry.Image((depth // 16).astype(np.uint8)))
    message = error_of(frames)
    assert "00000.png" in message and "16-bit" in message


@needs_frames
def test_colour_depth_size_mismatch_names_both(frames):
    path = frames / "color" / "00000.jpg"
    color = np.asarray(o3d.io.read_image(str(path)))
    o3d.io.write_image(str(path), o3d.geometry.Image(np.ascontiguousarray(color[:240, :320])))
    message = error_of(frames)
    assert "00000.jpg" in message and "00000.png" in message and "320x240" in message


@needs_frames
def test_intrinsics_of_another_size_are_refused(frames):
    intrinsic = json.loads((frames / "camera_intrinsic.json").read_text())
    intrinsic["width"] = 320
    (frames / "camera_intrinsic.json").write_text(json.dumps(intrinsic))
    assert "320x480" in error_of(frames)


def test_empty_folder(tmp_path):
    assert "is empty" in error_of(tmp_path)


def test_unrelated_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("x")
    assert "no depth/ folder and no *.ply" in error_of(tmp_path)


def test_depth_without_colour_says_what_to_add(tmp_path):
    (tmp_path / "depth").mkdir()
    message = error_of(tmp_path)
    assert "has depth/ but no colour folder (color/, image/, rgb/)" in message
    assert "put the colour images in one of them" in message


def test_fragment_folder_with_one_file(tmp_path):
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.rand(10, 3)))
    o3d.io.write_point_cloud(str(tmp_path / "cloud_bin_0.ply"), cloud)
    message = error_of(tmp_path)
    assert "cloud_bin_0.ply" in message and "at least two" in message


@pytest.mark.parametrize("ascii", [False, True])
def test_cut_short_fragment_is_a_clear_error_and_nothing_is_written(tmp_path, ascii):
    """The first 3000 bytes of a PLY file: Open3D would return the header's point count of
    made-up points; `reconstruct` names the file and writes nothing."""
    rng = np.random.default_rng(0)
    fragments = tmp_path / "fragments"
    fragments.mkdir()
    for i in range(3):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.random((16000, 3))))
        o3d.io.write_point_cloud(str(fragments / f"cloud_bin_{i}.ply"), cloud, write_ascii=ascii)
    cut = fragments / "cloud_bin_1.ply"
    cut.write_bytes(cut.read_bytes()[:3000])
    result = CliRunner().invoke(main, ["reconstruct", str(fragments), "--out",
                                       str(tmp_path / "out"), "--quiet"])
    assert result.exit_code == 2, result.output
    assert "cloud_bin_1.ply is cut short" in result.output and "16000" in result.output
    assert result.output.strip().count("\n") == 0
    assert not (tmp_path / "out").exists()


def test_fragments_lose_their_nan_points_with_a_warning(tmp_path):
    """Fragments saved from organised scans hold NaN rows; Open3D's KD-trees and voxel grids
    return nothing useful for them, so they are dropped on reading and the count is named."""
    points = np.random.default_rng(0).random((100, 3))
    points[::10] = np.nan
    path = tmp_path / "cloud_bin_0.ply"
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    with pytest.warns(UserWarning, match="cloud_bin_0.ply: dropped 10 points with NaN/inf"):
        cloud = read_fragment(path)
    np.testing.assert_allclose(np.asarray(cloud.points), points[np.isfinite(points).all(1)])


def test_fragment_with_no_finite_point_is_a_clear_error_and_nothing_is_written(tmp_path):
    fragments = tmp_path / "fragments"
    fragments.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        points = rng.random((2000, 3)) if i != 1 else np.full((2000, 3), np.nan)
        o3d.io.write_point_cloud(str(fragments / f"cloud_bin_{i}.ply"),
                                 o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    result = CliRunner().invoke(main, ["reconstruct", str(fragments), "--out",
                                       str(tmp_path / "out"), "--quiet"])
    assert result.exit_code == 2, result.output
    assert "cloud_bin_1.ply: only 0 of 2000 points have finite coordinates" in result.output
    assert not (tmp_path / "out").exists()


def test_a_fragment_too_small_to_register_is_a_clear_error_and_nothing_is_written(tmp_path):
    """A 5-point fragment beside two real ones: every back-end needs 16 points, so the run
    names the file before it writes anything, whichever back-end it would use."""
    folder = require_shared("data", "real_validation", "7-scenes-redkitchen_0-1")
    fragments = tmp_path / "fragments"
    fragments.mkdir()
    for i, points in enumerate((np.load(folder / "target.npy"), np.load(folder / "source.npy"),
                                np.random.default_rng(0).random((5, 3)))):
        o3d.io.write_point_cloud(str(fragments / f"cloud_bin_{i}.ply"),
                                 o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    for backend in ("geotransformer", "fpfh-ransac"):
        result = CliRunner().invoke(main, ["reconstruct", str(fragments), "--out",
                                           str(tmp_path / "out"), "--backend", backend, "--quiet"])
        assert result.exit_code == 2, result.output
        assert "cloud_bin_2.ply has only 5 points" in result.output, result.output
        assert not (tmp_path / "out").exists()


def test_fragments_in_millimetres_are_a_clear_error_and_nothing_is_written(tmp_path):
    """Two real fragments written in millimetres: the run names the first file and the unit,
    and writes nothing; with a voxel_size to suit them (5 units) the same files pass."""
    folder = require_shared("data", "real_validation", "7-scenes-redkitchen_0-1")
    fragments = tmp_path / "fragments"
    fragments.mkdir()
    for i, name in enumerate(("target.npy", "source.npy")):
        points = np.load(folder / name) * 1000.0
        o3d.io.write_point_cloud(str(fragments / f"cloud_bin_{i}.ply"),
                                 o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    result = CliRunner().invoke(main, ["reconstruct", str(fragments), "--out",
                                       str(tmp_path / "out"), "--quiet"])
    assert result.exit_code == 2, result.output
    assert "cloud_bin_0.ply spans" in result.output and "looks like millimetres" in result.output
    assert not (tmp_path / "out").exists()
    assert discover_input(fragments, load_config(None, {"voxel_size": 5.0})).files


def test_fragment_folder_natural_order(tmp_path):
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.rand(20, 3)))
    for i in (10, 2, 1):
        o3d.io.write_point_cloud(str(tmp_path / f"cloud_bin_{i}.ply"), cloud)
    found = discover_input(tmp_path, load_config())
    assert isinstance(found, FragmentSet)
    assert [p.name for p in found.files] == ["cloud_bin_1.ply", "cloud_bin_2.ply",
                                             "cloud_bin_10.ply"]


def test_config_defaults_aliases_and_errors(tmp_path):
    config = load_config()
    assert config == ReconstructionConfig() and config.to_open3d() == DEFAULT_CONFIG
    assert config.registration.global_registration == "geotransformer"
    assert load_config(None, {"global_registration": "ransac"}).registration \
        .global_registration == "fpfh-ransac"
    path = tmp_path / "config.json"
    path.write_text(json.dumps({"voxel_size": 0.04, "name": "open3d", "template_fragment": "x"}))
    assert load_config(path, {"voxel_size": None}).registration.voxel_size == 0.04
    assert load_config(path, {"voxel_size": 0.03}).registration.voxel_size == 0.03
    with pytest.raises(ValueError, match="voxl_size"):
        load_config(None, {"voxl_size": 1})
    with pytest.raises(ValueError, match="global_registration"):
        load_config(None, {"global_registration": "icp"})
    with pytest.raises(ValueError, match="n_frames_per_fragment"):
        load_config(None, {"n_frames_per_fragment": 0})
    for key in ("discover_loop_closures", "refine_from_placement", "frame_level_optimization"):
        with pytest.raises(ValueError, match=f"{key}.*true or false"):
            load_config(None, {key: "yes"})
    for depth_max in ("far", -1.0):
        with pytest.raises(ValueError, match="depth_max.*positive number of metres or \"auto\""):
            load_config(None, {"depth_max": depth_max})
    with pytest.raises(ValueError, match="depth_min 3.5 must be a number >= 0 and below depth_max"):
        load_config(None, {"depth_min": 3.5, "depth_max": 3.0})
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_config(path)


def test_config_sections_round_trip_open3d_keys():
    """Every flat key lands in one section and comes back unchanged; `replace` checks."""
    keys = {**DEFAULT_CONFIG, "voxel_size": 0.04, "depth_max": 3.5, "icp_method": "point_to_plane"}
    config = ReconstructionConfig.from_open3d(keys)
    assert config.to_open3d() == keys and config.input.depth_max == 3.5
    assert config.replace(seed=3).registration.seed == 3
    with pytest.raises(ValueError, match="voxel_size"):
        config.replace(voxel_size=-1.0)


def test_stage_resume_keys_depend_on_the_same_settings():
    """Resume keys hash the settings each stage reads, the same sets as the stages read
    them, so runs made with the flat config resume."""
    assert STAGE_SETTINGS["optimization"] == ("voxel_size", "preference_loop_closure_registration",
                                              "edge_prune_threshold")
    assert set(STAGE_SETTINGS["scene"]) == {"tsdf_cubic_size", "sdf_trunc", "block_count",
                                            "depth_max", "depth_scale", "frame_rate",
                                            "frame_level_optimization"}
    assert set(STAGE_SETTINGS["registration"]) == {
        "voxel_size", "global_registration", "geotransformer_weights",
        "geotransformer_orientations", "min_overlap_ratio", "max_ambiguity", "min_weakest_direction",
        "loop_placement", "second_opinion",
        "ransac_max_iteration", "ransac_confidence", "seed", "icp_method"}
    assert STAGE_SETTINGS["preview"] == ()


@needs_frames
def test_out_folder_with_other_files_is_refused(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    with pytest.raises(ValueError, match="not empty"):
        reconstruct(FRAMES, out, {"global_registration": "fpfh-ransac"})


@needs_frames
def test_cli_bad_input_is_one_line_and_exit_code_2(frames, tmp_path):
    (frames / "depth" / "00001.png").unlink()
    result = CliRunner().invoke(main, ["reconstruct", str(frames), "--out",
                                       str(tmp_path / "out"), "--backend", "fpfh-ransac"])
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "00001.jpg" in lines[0] and lines[0].startswith("Error:")
    assert not (tmp_path / "out").exists()


def test_auto_depth_max_keeps_most_depth_within_open3d_and_sensor_range():
    """"auto" cuts where 80 % of the valid depth lies, never nearer than Open3D's 3 m nor
    beyond 4 m; pixels at or below depth_min (0: no reading) do not count."""
    near_room = [np.linspace(1.0, 2.0, 1000)]
    assert auto_depth_max(near_room, 0.3) == 3.0
    large_room = [np.r_[np.full(700, 2.0), np.full(300, 3.5)], np.zeros(5000)]
    assert auto_depth_max(large_room, 0.3) == 3.5
    assert auto_depth_max([np.linspace(1.0, 6.0, 1000)], 0.3) == 4.0
    assert auto_depth_max([np.zeros(10)], 0.3) == 3.0
    assert sample_frame_indices(5) == [0, 1, 2, 3, 4]
    spread = sample_frame_indices(1000)
    assert len(spread) == 50 and spread[0] == 0 and spread[-1] == 999


@needs_frames
def test_auto_depth_max_follows_the_sequence_and_a_set_value_wins(frames):
    """The real frames fit in 3 m; the same frames 1.6x deeper (a larger room) get the cut that
    keeps 80 % of their depth; a depth_max in the config is used as given."""
    assert discover_input(frames, load_config()).depth_max == 3.0
    deeper = []
    for path in sorted((frames / "depth").glob("*.png")):
        depth = (np.asarray(o3d.io.read_image(str(path))).astype(np.float64) * 1.6)
        o3d.io.write_image(str(path), o3d.geometry.Image(depth.astype(np.uint16)))
        deeper.append(depth.astype(np.uint16) / 1000.0)
    chosen = discover_input(frames, load_config()).depth_max
    assert 3.0 < chosen < 4.0 and chosen == auto_depth_max(deeper, 0.3)
    assert discover_input(frames, load_config(None, {"depth_max": 3.2})).depth_max == 3.2


def test_cli_depth_max_takes_metres_or_auto(tmp_path):
    assert metres_or_auto("auto") == "auto" and metres_or_auto("3.5") == 3.5
    result = CliRunner().invoke(main, ["reconstruct", str(tmp_path), "--depth-max", "far"])
    assert result.exit_code == 2
    assert "--depth-max" in result.output and "neither a number of metres nor auto" in result.output
