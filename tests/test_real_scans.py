"""Real training scenes from ../shared/assets: TUM fragments and slab pairs of real scans."""
from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
import pytest

from conftest import require_shared
from pipelines.io_formats import read_gt_log, read_overlap_log
from pipelines.synthetic.real_scans import (build_scan_scene, build_tum_scene, fuse_fragment,
                                            tum_fr3_cabinet)


def _cloud(path):
    return o3d.io.read_point_cloud(str(path))


def test_tum_fragments_line_up_under_their_refined_ground_truth(tmp_path):
    """12 cabinet keyframes in 3 fragments: every listed pair overlaps (> 10 %) and its
    ground truth aligns the fragments to within the fused surface's thickness."""
    sequence = tum_fr3_cabinet(require_shared("assets", "tum_fr3_cabinet_keyframes"), 4)
    sequence = dataclasses.replace(sequence, depth_files=sequence.depth_files[:12],
                                   poses=sequence.poses[:12])
    pairs = build_tum_scene(sequence, tmp_path)
    scene = tmp_path / sequence.name
    motions = read_gt_log(scene / "gt.log").matrices
    overlaps = read_overlap_log(scene / "gt_overlap.log")
    assert pairs == len(motions) >= 2 and all(overlaps[p] > 0.1 for p in motions)
    for (i, j), motion in motions.items():
        result = o3d.pipelines.registration.evaluate_registration(
            _cloud(scene / f"cloud_bin_{j}.ply"), _cloud(scene / f"cloud_bin_{i}.ply"), 0.0375, motion)
        assert result.fitness > 0.1 and result.inlier_rmse < 0.02


def test_fused_fragment_sits_in_its_first_cameras_frame():
    sequence = tum_fr3_cabinet(require_shared("assets", "tum_fr3_cabinet_keyframes"), 3)
    fragment, pose = fuse_fragment(sequence, range(0, 3))
    np.testing.assert_allclose(pose, sequence.poses[0])
    assert len(fragment.points) > 2000
    assert np.median(fragment.points[:, 2]) > 0.5        # in front of the camera


@pytest.mark.parametrize("scan, vertical, window", [
    (("pcl_real_scans", "office1.pcd"), 1, None),
    (("pcl_real_scans", "room_scan1.pcd"), 2, 2.5),       # a 29 x 14 m hall: windows
])
def test_slab_pairs_of_a_real_scan_have_exact_ground_truth(tmp_path, scan, vertical, window):
    path = require_shared("assets", *scan)
    assert build_scan_scene("scan", path, tmp_path, 2, 0, vertical, window) >= 2
    scene = tmp_path / "scan"
    if window is not None:       # each slab lies within its window (plus the slab's motion)
        for fragment in scene.glob("cloud_bin_*.ply"):
            extent = np.ptp(np.asarray(_cloud(fragment).points), axis=0)
            assert extent.max() < 2 * window + 1.0
    for (i, j), motion in read_gt_log(scene / "gt.log").matrices.items():
        source, target = _cloud(scene / f"cloud_bin_{j}.ply"), _cloud(scene / f"cloud_bin_{i}.ply")
        aligned = o3d.pipelines.registration.evaluate_registration(source, target, 0.03, motion)
        identity = o3d.pipelines.registration.evaluate_registration(source, target, 0.03, np.eye(4))
        assert aligned.inlier_rmse < 0.015 and aligned.fitness > 5 * identity.fitness


def test_synth_cli_names_a_wrong_assets_folder(tmp_path):
    from click.testing import CliRunner
    from pipelines.synthetic.cli import synth
    result = CliRunner().invoke(synth, [str(tmp_path / "out"), "--real-assets", str(tmp_path)])
    assert result.exit_code == 2 and "assets folder" in result.output
