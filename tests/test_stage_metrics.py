"""Stage metrics on real pairs (bench/accuracy.py --real) and the KISS-Matcher back-end."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from conftest import require_shared
from pipelines.evaluation import stage_metrics

ROOT = Path(__file__).resolve().parents[1]
PAIR = "pointdsc_demo_redkitchen_0moved-1"     # registered by every back-end


@pytest.fixture(scope="module")
def real_pair():
    folder = require_shared("data", "real_validation")
    return next(p for p in stage_metrics.read_real_pairs(folder) if p.name == PAIR)


def _shifted(motion: np.ndarray, metres: float) -> np.ndarray:
    moved = motion.copy()
    moved[0, 3] += metres
    return moved


def test_motion_errors_measure_the_source_displacement(real_pair):
    exact = stage_metrics.motion_errors(real_pair.transformation, real_pair.transformation,
                                        real_pair.source)
    assert exact["RMSE"] == pytest.approx(0, abs=1e-9) and exact["RR"] == 1.0
    off = stage_metrics.motion_errors(_shifted(real_pair.transformation, 0.3),
                                      real_pair.transformation, real_pair.source)
    assert off["RMSE"] == pytest.approx(0.3, rel=1e-4) and off["RTE"] == pytest.approx(0.3)
    assert off["RR"] == 0.0


def test_geotransformer_stage_metrics_follow_the_ground_truth(real_pair):
    """The bundled model on a pair it registers: patches and points mostly agree with the
    truth; against a truth moved 5 m away no patch overlaps and no point is an inlier."""
    import o3d_geotr
    model = o3d_geotr.load_model()
    good = stage_metrics.geotransformer_metrics(model, real_pair)
    assert good["RR"] == 1.0 and good["PIR"] > 0.1 and good["IR"] > 0.03
    assert good["IR_answer"] == pytest.approx(good["IR"], abs=0.02)   # the answer is near the truth
    moved = stage_metrics.GroundTruthPair(PAIR, "3DMatch", real_pair.source, real_pair.target,
                                          _shifted(real_pair.transformation, 5.0))
    wrong = stage_metrics.geotransformer_metrics(model, moved)
    assert wrong["PIR"] == 0.0 and wrong["IR"] == 0.0 and wrong["RR"] == 0.0
    assert wrong["IR_answer"] == good["IR_answer"]                      # the answer did not move


def test_stage_metrics_at_a_finer_input_scale_stay_in_metres(real_pair):
    """With the clouds scaled x2 for the network (a 2.5 cm geometry for the 5 cm model) the
    errors come back in metres and the patches are checked against the truth in network units:
    the pair (1.5 m apart) still registers with overlapping patches."""
    import o3d_geotr
    finer = stage_metrics.geotransformer_metrics(o3d_geotr.load_model(), real_pair, input_scale=2.0)
    assert finer["RR"] == 1.0 and finer["RTE"] < 0.1 and finer["PIR"] > 0.1


def test_kiss_matcher_registers_a_real_pair(real_pair):
    pytest.importorskip("kiss_matcher")
    row = stage_metrics.classical_metrics("kiss-matcher", real_pair)
    assert row["RR"] == 1.0 and row["RRE"] < 5


def test_kiss_matcher_without_its_package_says_how_to_install(monkeypatch, real_pair):
    from o3d_geotr.baselines import registration_kiss_matcher
    from pipelines.reconstruction.backends import check_backend
    monkeypatch.setitem(sys.modules, "kiss_matcher", None)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(real_pair.source))
    with pytest.raises(ValueError, match="pip install kiss-matcher"):
        registration_kiss_matcher(cloud, cloud)
    with pytest.raises(ValueError, match="pip install kiss-matcher"):
        check_backend("kiss-matcher", {})


def test_register_command_runs_kiss_matcher(tmp_path):
    pytest.importorskip("kiss_matcher")
    from click.testing import CliRunner
    from pipelines.pairwise import register_command
    folder = require_shared("data", "real_validation", PAIR)
    out = tmp_path / "result.json"
    result = CliRunner().invoke(register_command, [str(folder / "source.npy"), str(folder / "target.npy"),
                                                   "--backend", "kiss-matcher", "--output", str(out)])
    assert result.exit_code == 0, result.output
    assert '"backend": "kiss-matcher"' in out.read_text()


def test_accuracy_bench_real_mode_prints_every_backend_per_band(tmp_path):
    """A smoke run of the acceptance benchmark on two real pairs (one per band)."""
    pytest.importorskip("kiss_matcher")
    source = require_shared("data", "real_validation")
    for name in (PAIR, "7-scenes-redkitchen_1-7"):
        (tmp_path / name).symlink_to(source / name)
    out = tmp_path / "result.json"
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "accuracy.py"), "--real", str(tmp_path),
                          "--seeds", "1", "--output", str(out)],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    for backend in ("geotransformer", "fpfh-ransac", "kiss-matcher"):
        for band in ("3DMatch", "3DLoMatch", "all"):
            assert any(line.split()[:2] == [backend, band] for line in run.stdout.splitlines())
    assert out.is_file()
