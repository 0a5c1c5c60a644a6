"""A real RGB-D sequence end to end: TUM fr3/cabinet keyframes (../shared/assets; Kinect
depth in 1/5000 m, motion-capture poses with clock timestamps) reconstructed, then
`evaluate trajectory` and its plot on the result against the true poses."""
import json

import numpy as np
import open3d as o3d
from click.testing import CliRunner

from cli import main
from conftest import require_shared

FRAMES = 12           # the first keyframes: 3 fragments of 4 frames
INTRINSIC = {"width": 640, "height": 480,
             "intrinsic_matrix": [535.4, 0, 0, 0, 539.2, 0, 320.1, 247.6, 1]}   # TUM fr3


def _rgbd_folder(keyframes, folder):
    """The keyframes in the layout `reconstruct` reads (color/, depth/, intrinsics)."""
    for kind, source, pattern in (("color", "raw_imgs", "*_rgb_raw.jpg"),
                                  ("depth", "depth_imgs", "*_depth_raw.png")):
        (folder / kind).mkdir(parents=True)
        for path in sorted((keyframes / source).glob(pattern))[:FRAMES]:
            (folder / kind / path.name).symlink_to(path)
    (folder / "camera_intrinsic.json").write_text(json.dumps(INTRINSIC))


def test_reconstruct_and_evaluate_real_tum_keyframes(tmp_path):
    keyframes = require_shared("assets", "tum_fr3_cabinet_keyframes")
    _rgbd_folder(keyframes, tmp_path / "rgbd")
    truth = tmp_path / "truth.txt"       # the true poses of the same keyframes (TUM rows)
    truth.write_text("".join((keyframes / "truth_cam_poses.txt").read_text()
                             .splitlines(keepends=True)[:FRAMES]))
    runner = CliRunner()
    built = runner.invoke(main, ["reconstruct", str(tmp_path / "rgbd"), "--out",
                                 str(tmp_path / "out"), "--n-frames-per-fragment", "4",
                                 "--depth-scale", "5000", "--quiet"])
    assert built.exit_code == 0, built.output
    trajectory = tmp_path / "out" / "scene" / "trajectory.log"
    evaluated = runner.invoke(main, ["evaluate", "trajectory", str(trajectory), str(truth),
                                     "--output", str(tmp_path / "ate.json")])
    assert evaluated.exit_code == 0, evaluated.output
    assert f"over {FRAMES} frames" in evaluated.output and "associated by order" in evaluated.output
    result = json.loads((tmp_path / "ate.json").read_text())
    assert result["association"] == "order" and np.isfinite(result["ate_rmse"])
    image = np.asarray(o3d.io.read_image(str(trajectory.with_name("trajectory_ate.png"))))
    assert image.shape[:2] == (500, 1200) and (image[..., :3] != 255).any()
