"""Stage-1 odometry: Open3D's RGB-D odometry checked by depth ICP, on the real frames."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

import pipelines.reconstruction.odometry as odometry_module
from pipelines.io_formats import read_camera_poses_log
from pipelines.reconstruction.config import load_config
from pipelines.reconstruction.fragments import boundary_odometry, make_fragment_pose_graph
from pipelines.reconstruction.inputs import discover_rgbd_sequence
from pipelines.reconstruction.odometry import CheckedOdometry, read_rgbd_image, transform_deviation
from pipelines.reconstruction.photometric import photometric_residual

FRAMES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "rgbd_frames"
pytestmark = pytest.mark.skipif(not FRAMES.is_dir(), reason="../shared/data/rgbd_frames absent")


def _setup(**overrides):
    config = load_config(None, overrides)
    sequence = discover_rgbd_sequence(FRAMES, config)
    poses = read_camera_poses_log(FRAMES / "odometry.log")
    return CheckedOdometry(sequence, config), poses


def _relative(poses, source, target):
    return np.linalg.inv(poses[target]) @ poses[source]


def test_agreeing_odometry_is_kept():
    odometry, poses = _setup()
    success, transformation, _ = odometry(0, 1, np.identity(4))
    plain_success, plain, _ = odometry.rgbd(0, 1, np.identity(4))
    assert success and plain_success and odometry.replaced == 0
    np.testing.assert_allclose(transformation, plain, atol=1e-6)     # quantised to 1e-9
    assert transform_deviation(transformation, _relative(poses, 0, 1)) < 0.01


def test_sliding_odometry_is_replaced_by_depth_icp(monkeypatch):
    """An RGB-D result 6 cm off (what plain walls provoke) comes back within 1.5 cm of the
    given pose; with the check off it is passed through."""
    truth = _relative(read_camera_poses_log(FRAMES / "odometry.log"), 0, 1)
    slid = truth.copy()
    slid[:3, 3] += [0.06, 0.0, 0.0]
    for deviation, replaced in ((0.02, 1), (0.0, 0)):
        odometry, _ = _setup(odometry_icp_max_deviation=deviation)
        monkeypatch.setattr(odometry, "rgbd", lambda s, t, init: (True, slid, np.identity(6)))
        success, transformation, information = odometry(0, 1, np.identity(4))
        assert success and odometry.replaced == replaced
        if replaced:
            assert transform_deviation(transformation, truth) < 0.015
            assert information[3, 3] > 1000      # a geometric information matrix, not the stub's
        else:
            np.testing.assert_allclose(transformation, slid, atol=1e-6)


def _shifted(transformation, offset):
    moved = transformation.copy()
    moved[:3, 3] += offset
    return moved


def test_photometric_residual_is_lowest_at_the_given_pose():
    """On the real frames the given relative pose explains the intensities better than the
    same pose 3 cm off in any axis; a motion that moves every pixel out of view is inf."""
    odometry, poses = _setup()
    config = odometry.config
    images = (read_rgbd_image(odometry.sequence, 0),
              read_rgbd_image(odometry.sequence, 1))
    truth = _relative(poses, 0, 1)

    def residual(transformation):
        return photometric_residual(*images, odometry.sequence.intrinsic, transformation,
                                    config.odometry.depth_diff_max)
    at_truth = residual(truth)
    assert 0 < at_truth < 0.1
    for axis in range(3):
        offset = np.zeros(3)
        offset[axis] = 0.03
        assert residual(_shifted(truth, offset)) > at_truth * 1.1
    assert residual(_shifted(truth, [0.0, 0.0, -50.0])) == float("inf")


def test_colour_keeps_odometry_over_a_sliding_icp_result():
    """Where ICP slid away from a right odometry result, colour sides with the odometry;
    where the odometry slid, with ICP."""
    odometry, poses = _setup()
    truth = _relative(poses, 0, 1)
    slid = _shifted(truth, [0.05, 0.0, 0.0])
    assert odometry.colour_prefers(0, 1, truth, slid)
    assert not odometry.colour_prefers(0, 1, slid, truth)


def test_transform_deviation_counts_translation_and_rotation():
    turn = np.identity(4)
    turn[:3, :3] = [[np.cos(0.01), -np.sin(0.01), 0], [np.sin(0.01), np.cos(0.01), 0], [0, 0, 1]]
    turn[:3, 3] = [0.0, 0.03, 0.04]
    assert transform_deviation(np.identity(4), turn) == pytest.approx(0.05 + 0.01)
    assert transform_deviation(turn, turn) == pytest.approx(0.0, abs=1e-7)


def test_negative_deviation_is_a_config_error():
    with pytest.raises(ValueError, match="odometry_icp_max_deviation"):
        load_config(None, {"odometry_icp_max_deviation": -1})


def _uniform_grey_sequence(folder: Path, depth: np.ndarray, frames: int = 2):
    """`frames` identical uniformly grey views with `depth` (mm, 480 x 640; PrimeSense
    intrinsics)."""
    for name in ("color", "depth"):
        (folder / name).mkdir()
    color = np.full((480, 640, 3), 128, np.uint8)
    for index in range(frames):
        o3d.io.write_image(str(folder / "color" / f"{index:06d}.png"), o3d.geometry.Image(color))
        o3d.io.write_image(str(folder / "depth" / f"{index:06d}.png"), o3d.geometry.Image(depth))
    return folder


def _plain_wall_sequence(folder: Path):
    """A plain wall 1.2 m ahead: depth constrains only the distance to it and its two tilts."""
    return _uniform_grey_sequence(folder, np.full((480, 640), 1200, np.uint16))


def _wall_and_floor_sequence(folder: Path):
    """A plain wall 1.2 m ahead meeting a floor 0.2 m below the camera: depth leaves only the
    slide along their common line (camera x) weak."""
    rows = np.arange(480, dtype=float)[:, None] - 239.5
    with np.errstate(divide="ignore"):
        floor = np.where(rows > 0, 0.2 * 525.0 / rows, np.inf)
    depth = np.minimum(1.2, floor) * np.ones((1, 640))
    return _uniform_grey_sequence(folder, np.round(depth * 1000).astype(np.uint16))


def test_plain_wall_slide_is_taken_from_the_initial_motion(tmp_path, monkeypatch):
    """Odometry that slides 6 cm along a plain wall (and turns 3 degrees about its normal)
    between two identical views comes back as the initial motion (identity) in those
    directions, with 1 % of the information there, and as a loop closure (no motion prior)
    it is a failure; with the fallback off most of the slide survives the depth ICP check."""
    config = load_config(None, {})
    sequence = discover_rgbd_sequence(_plain_wall_sequence(tmp_path), config)
    slid = np.identity(4)
    slid[:3, :3] = Rotation.from_euler("z", 3, degrees=True).as_matrix()
    slid[:3, 3] = [0.06, -0.02, 0.0]
    diagonals = []
    for min_eigenvalue, degenerate in ((0.005, 1), (0.0, 0)):
        odometry = CheckedOdometry(sequence, config.replace(
            odometry_degenerate_eigenvalue=min_eigenvalue))
        monkeypatch.setattr(odometry, "rgbd", lambda s, t, init: (True, slid, np.identity(6)))
        success, transformation, information = odometry(0, 1, np.identity(4))
        assert success and odometry.degenerate == degenerate
        error = transform_deviation(transformation, np.identity(4))
        assert error < 0.002 if degenerate else error > 0.03
        diagonals.append(np.diag(information))
        # as a loop closure (init from a chain, not a motion prior) it cannot be verified
        success, _, _ = odometry(0, 1, np.identity(4), init_is_prior=False)
        assert success is (not degenerate) and odometry.weak_loop_closures == degenerate
    # the slide directions (rotation about z, x and y translation) keep 1 % of their
    # information, the tilts and the distance to the wall all of it
    np.testing.assert_allclose(diagonals[0] / diagonals[1], [1, 1, 0.01, 0.01, 0.01, 1],
                               rtol=0.05)


def test_real_frames_are_not_degenerate():
    """The real room frames constrain every direction: the fallback leaves them alone."""
    odometry, poses = _setup()
    for source in range(3):
        odometry(source, source + 1, np.identity(4))
    assert odometry.degenerate == 0


def test_weak_information_share_outside_0_1_is_a_config_error():
    for share in (0, -0.5, 1.5, True):
        with pytest.raises(ValueError, match="odometry_weak_information_share"):
            load_config(None, {"odometry_weak_information_share": share})


def test_negative_degenerate_eigenvalue_is_a_config_error():
    with pytest.raises(ValueError, match="odometry_degenerate_eigenvalue"):
        load_config(None, {"odometry_degenerate_eigenvalue": -0.1})


def test_non_finite_odometry_is_a_failure(monkeypatch):
    """Open3D 0.20 can report success with an all-NaN motion (seen on a held-out synthetic
    keyframe pair); that is a failure with identity motion and information, never NaN in
    the fragment pose graph (which crashed the next check)."""
    odometry, _ = _setup()
    nan = np.full((4, 4), np.nan)
    monkeypatch.setattr(o3d.pipelines.odometry, "compute_rgbd_odometry",
                        lambda *args: (True, nan, np.full((6, 6), np.nan)))
    success, transformation, information = odometry(0, 1, np.identity(4))
    assert not success
    np.testing.assert_array_equal(transformation, np.identity(4))
    np.testing.assert_array_equal(information, np.identity(6))


@pytest.mark.parametrize("mode", ["constant_velocity", "identity"])
def test_consecutive_odometry_starts_from_the_previous_motion(monkeypatch, mode):
    """With "constant_velocity" each consecutive pair starts from the previous pair's checked
    motion (the identity for the first pair and after a failure, here pair 1 -> 2); with
    "identity" every pair starts from the identity, as in Open3D."""
    config = load_config(None, {"odometry_init": mode})
    sequence = discover_rgbd_sequence(FRAMES, config)
    starts = []
    checked, rgbd = CheckedOdometry.__call__, CheckedOdometry.rgbd

    def recording(self, source, target, init, init_is_prior=True):
        if init_is_prior:
            starts.append(np.array(init))
        return checked(self, source, target, init, init_is_prior)

    def failing_at_1(self, source, target, init):
        if source == 1 and target == 2:
            return False, np.identity(4), np.identity(6)
        return rgbd(self, source, target, init)

    monkeypatch.setattr(CheckedOdometry, "__call__", recording)
    monkeypatch.setattr(CheckedOdometry, "rgbd", failing_at_1)
    pose_graph, stats = make_fragment_pose_graph(sequence, range(5), config)
    assert stats["odometry_failures"] == 1
    motions = [np.asarray(edge.transformation) for edge in pose_graph.edges if not edge.uncertain]
    expected = [np.identity(4)] * 4
    if mode == "constant_velocity":
        expected = [np.identity(4), motions[0], np.identity(4), motions[2]]
        assert transform_deviation(motions[0], np.identity(4)) > 0.005   # a real motion
    assert len(starts) == 4
    for start, want in zip(starts, expected):
        np.testing.assert_array_equal(start, want)


@pytest.mark.parametrize("mode", ["constant_velocity", "identity"])
def test_odometry_between_fragments_is_stage_one_odometry_of_that_pair(mode):
    """The link from fragment frames 0-3 to the next fragment's first frame 4 (stages
    "registration" and "frames") is what the "fragments" stage gives pair 3 -> 4 inside one
    fragment of frames 0-4: the same start, the same checked result."""
    config = load_config(None, {"odometry_init": mode})
    sequence = discover_rgbd_sequence(FRAMES, config)
    whole, _ = make_fragment_pose_graph(sequence, range(5), config)
    first, _ = make_fragment_pose_graph(sequence, range(4), config)
    success, transformation, information = boundary_odometry(
        CheckedOdometry(sequence, config), first, 3, 4, config)
    edge = next(e for e in whole.edges if (e.source_node_id, e.target_node_id) == (3, 4))
    assert success
    np.testing.assert_array_equal(transformation, np.asarray(edge.transformation))
    np.testing.assert_array_equal(information, np.asarray(edge.information))


def test_a_fragment_reads_each_frame_once(monkeypatch):
    """Keyframe loop closures pair every keyframe with every other: the image cache holds
    them all, so a fragment's odometry reads each frame's images once."""
    config = load_config(None, {"n_frames_per_fragment": 5, "n_keyframes_per_n_frame": 2})
    sequence = discover_rgbd_sequence(FRAMES, config)
    reads = []
    read = odometry_module.read_rgbd_image
    monkeypatch.setattr(odometry_module, "read_rgbd_image",
                        lambda sequence, index: reads.append(index) or read(sequence, index))
    _, stats = make_fragment_pose_graph(sequence, range(5), config)
    assert stats["keyframe_loop_closures"] + stats["keyframe_loop_closures_weak"] >= 1
    assert sorted(reads) == [0, 1, 2, 3, 4]


def test_unknown_odometry_init_is_a_config_error():
    with pytest.raises(ValueError, match="odometry_init 'zero' is not one of"):
        load_config(None, {"odometry_init": "zero"})


def test_loop_closure_with_one_weak_direction_is_dropped_and_odometry_kept(tmp_path,
                                                                           monkeypatch):
    """Wall and floor leave one weak direction (not degenerate): odometry sliding 6 cm along
    it is kept as it is, with 1 % of its information there; as a keyframe loop closure (no
    motion prior) the pair is dropped, before its odometry runs, since the clouds leave the
    direction weak at the start already."""
    config = load_config(None, {})
    sequence = discover_rgbd_sequence(_wall_and_floor_sequence(tmp_path), config)
    slid = np.identity(4)
    slid[0, 3] = 0.06
    odometry = CheckedOdometry(sequence, config)
    assert odometry._weak_directions(0, 1, slid).shape[1] == 1
    assert odometry._weak_directions(0, 1, np.identity(4)).shape[1] == 1
    calls = []
    monkeypatch.setattr(odometry, "rgbd",
                        lambda s, t, init: calls.append(s) or (True, slid, np.identity(6)))
    success, transformation, information = odometry(0, 1, np.identity(4))
    assert success and odometry.degenerate == 0
    assert transform_deviation(transformation, slid) < 0.005
    assert information[3, 3] == pytest.approx(0.01, rel=0.05)   # x translation: 1 % kept
    success, _, _ = odometry(0, 1, np.identity(4), init_is_prior=False)
    assert not success and odometry.weak_loop_closures == 1
    assert len(calls) == 1                                      # no odometry for the pair


def test_loop_closure_weak_only_at_its_result_is_dropped(tmp_path, monkeypatch):
    """A start that constrains every direction does not vouch for the result: a loop
    closure whose result leaves a direction weak is dropped too."""
    config = load_config(None, {})
    sequence = discover_rgbd_sequence(_wall_and_floor_sequence(tmp_path), config)
    slid = np.identity(4)
    slid[0, 3] = 0.06
    odometry = CheckedOdometry(sequence, config)
    weak = odometry._weak_directions(0, 1, slid)
    monkeypatch.setattr(odometry, "_weak_directions", lambda s, t, transformation: (
        weak if np.array_equal(transformation, slid) else np.zeros((6, 0))))
    monkeypatch.setattr(odometry, "rgbd", lambda s, t, init: (True, slid, np.identity(6)))
    success, _, _ = odometry(0, 1, np.identity(4), init_is_prior=False)
    assert not success and odometry.weak_loop_closures == 1
