"""Stage-1 odometry: Open3D's RGB-D odometry checked by depth ICP, on the real frames."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipelines.io_formats import read_camera_poses_log
from pipelines.reconstruction.config import load_config
from pipelines.reconstruction.inputs import discover_rgbd_sequence
from pipelines.reconstruction.odometry import CheckedOdometry, transform_deviation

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


def test_transform_deviation_counts_translation_and_rotation():
    turn = np.identity(4)
    turn[:3, :3] = [[np.cos(0.01), -np.sin(0.01), 0], [np.sin(0.01), np.cos(0.01), 0], [0, 0, 1]]
    turn[:3, 3] = [0.0, 0.03, 0.04]
    assert transform_deviation(np.identity(4), turn) == pytest.approx(0.05 + 0.01)
    assert transform_deviation(turn, turn) == pytest.approx(0.0, abs=1e-7)


def test_negative_deviation_is_a_config_error():
    with pytest.raises(ValueError, match="odometry_icp_max_deviation"):
        load_config(None, {"odometry_icp_max_deviation": -1})
