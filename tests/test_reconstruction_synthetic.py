"""ATE of the pipeline on a short synthetic sequence with exact ground truth."""
from __future__ import annotations

import pytest

from pipelines import reconstruct
from pipelines.evaluation import evaluate_trajectory_files

synthetic = pytest.importorskip("pipelines.synthetic")

# 60 frames (2 s at 30 Hz) of scene 0 / seed 0 at 320x240, fragments of 20 frames: two
# odometry edges and one loop-closure candidate. Measured ATE 7.4 mm (fpfh-ransac).
ATE_BOUND = 0.02  # metres


def test_short_synthetic_sequence_ate_below_bound(tmp_path):
    config = synthetic.SynthConfig(frames=60, frames_per_fragment=20, width=320, height=240)
    scene = synthetic.generate_scene(tmp_path / "scene", seed=0, config=config, index=0)
    report = reconstruct(scene.path, tmp_path / "out",
                         {"global_registration": "fpfh-ransac", "n_frames_per_fragment": 20,
                          "tsdf_cubic_size": 6.0})
    assert report["stages"]["registration"]["loop_closure_candidates"] == 1
    assert report["stages"]["frames"]["frame_pairs"]["kept"] > 0
    result = evaluate_trajectory_files(tmp_path / "out" / "scene" / "trajectory.log",
                                       scene.path / "trajectory.log")
    assert result.summary["frames"] == 60
    assert result.ate_rmse < ATE_BOUND
