"""Budgets on what the network sees, the scale and units notices, progress, timings and
threads: calls within the budgets are unchanged to the bit, larger ones are bounded and say
what was applied."""
from __future__ import annotations

import json
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import torch
from click.testing import CliRunner

import o3d_geotr
from cli import main
from o3d_geotr import threads
from o3d_geotr.inputs import fit_budgets
from pipelines.pairwise import StageProgress, cli_wording

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bundled():
    return o3d_geotr.load_model()


def terrain(width: float, count: int, seed: int) -> np.ndarray:
    """A bumpy square of ground `width` metres wide: far more superpoints than a room."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, width, (count, 2))
    z = 0.4 * np.sin(xy[:, 0] * 1.3) * np.cos(xy[:, 1] * 0.7) + 0.2 * np.sin(xy[:, 1] * 2.1)
    return np.c_[xy, z]


def assert_same_bits(first, second) -> None:
    for name in ("transformation", "source_points", "target_points", "scores",
                 "source_indices", "target_indices"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name), err_msg=name)


def test_a_pair_within_the_budgets_gives_the_bits_it_gives_without_them(bundled, demo_pair):
    source, target, _ = demo_pair
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # within the budgets: no notice either
        default = bundled.match(source, target)
    unlimited = bundled.match(source, target, max_points=None, max_superpoints=None)
    assert_same_bits(default, unlimited)
    assert default.counts["source_superpoints"] < bundled.cfg.max_superpoints
    assert default.network_voxel_size == bundled.cfg.voxel_size


def test_the_thread_count_does_not_change_the_bits(demo_pair):
    source, target, _ = demo_pair
    one = o3d_geotr.load_model(threads=1).match(source, target)
    two = o3d_geotr.load_model(threads=2).match(source, target)
    assert (one.threads, two.threads) == (1, 2)
    assert_same_bits(one, two)


def test_a_wide_pair_is_seen_coarser_within_the_superpoint_budget(golden_model):
    source, target = terrain(40.0, 20000, 0), terrain(40.0, 20000, 1)
    with pytest.warns(UserWarning) as caught:
        corr = golden_model.match(source, target, max_superpoints=150)
    notice = str(caught[0].message)
    assert "over max_superpoints=150: the network sees the pair" in notice
    assert "wider than the 20 m scenes" in notice and "config='kitti'" in notice
    assert max(corr.counts["source_superpoints"], corr.counts["target_superpoints"]) <= 150
    assert corr.network_voxel_size > golden_model.cfg.voxel_size
    with pytest.warns(UserWarning, match="max_superpoints=150"):
        again = golden_model.match(source, target, max_superpoints=150)
    assert_same_bits(corr, again)


def test_the_coarsened_transform_is_mapped_back_to_the_callers_units(golden_model):
    """A coarsened call equals an unbudgeted call on the pair pre-scaled by the coarsening,
    its translation divided back."""
    source, target = terrain(30.0, 15000, 2), terrain(30.0, 15000, 3)
    cfg = golden_model.cfg
    fit = fit_budgets([source, target], cfg, cfg.voxel_size, cfg.max_points, 150, 0)
    assert fit.coarsening < 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        coarse = golden_model.match(source, target, max_superpoints=150)
        scaled = golden_model.match(source * fit.coarsening, target * fit.coarsening,
                                    max_superpoints=None)
    np.testing.assert_allclose(coarse.transformation[:3, :3], scaled.transformation[:3, :3], atol=1e-6)
    np.testing.assert_allclose(coarse.transformation[:3, 3] * fit.coarsening,
                               scaled.transformation[:3, 3], atol=1e-6)
    np.testing.assert_allclose(coarse.source_points * fit.coarsening, scaled.source_points, atol=1e-5)


def test_the_point_budget_samples_with_a_notice(golden_model, demo_pair):
    source, target, _ = demo_pair
    with pytest.warns(UserWarning, match=r"source and target sampled to 3000 points \(from \d+ and \d+; "
                                         r"max_points=3000, seeded\)"):
        corr = golden_model.match(source, target, max_points=3000)
    assert (corr.counts["source_points"], corr.counts["target_points"]) == (3000, 3000)


def test_millimetres_get_the_units_notice_before_any_network_pass(golden_model, demo_pair):
    source, target, _ = demo_pair
    events = []
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = lambda message, *args, **kwargs: events.append(f"warning: {message}")
        golden_model.match(source * 1000, target * 1000, progress=lambda stage: events.append(stage))
    first_pass = next(i for i, e in enumerate(events) if e.startswith("network pass"))
    units = [i for i, e in enumerate(events) if "looks like millimetres" in e]
    assert len(units) == 2 and max(units) < first_pass
    assert any("scale=0.001" in e for e in events[:first_pass])
    assert not any("wider than the" in e for e in events)    # units, not the outdoor remedy


@pytest.mark.parametrize("options,message", [
    ({"max_points": 0}, "max_points must be a whole number >= 1"),
    ({"max_superpoints": "many"}, "max_superpoints must be a whole number >= 1"),
    ({"max_superpoints": 2.5}, "max_superpoints must be a whole number >= 1"),
])
def test_bad_budgets_are_named(golden_model, demo_pair, options, message):
    with pytest.raises(ValueError, match=message):
        golden_model.match(demo_pair[0], demo_pair[1], **options)


def test_bad_thread_counts_are_named(golden_state_dict):
    with pytest.raises(ValueError, match="threads must be 'auto'"):
        o3d_geotr.load_model(golden_state_dict("3dmatch"), threads=0)


def test_model_configs_know_their_training_scale():
    assert o3d_geotr.get_config("3dmatch").training_extent_m == 20.0
    assert o3d_geotr.get_config("kitti").training_extent_m > 100.0
    assert o3d_geotr.get_config("modelnet").training_extent_m < 5.0


def test_auto_threads_are_the_idle_cores_at_most_torchs_setting():
    assert 1 <= threads.idle_cores() <= threads.usable_cores()
    assert 1 <= threads.call_threads("auto") <= torch.get_num_threads()
    assert threads.call_threads(None) is None and threads.call_threads(3) == 3
    before = torch.get_num_threads(), o3d.utility.get_max_threads()
    with threads.thread_limit(1):
        assert (torch.get_num_threads(), o3d.utility.get_max_threads()) == (1, 1)
    assert (torch.get_num_threads(), o3d.utility.get_max_threads()) == before


def test_progress_shows_stages_only_for_calls_that_run_long(capsys):
    quiet = StageProgress(after_s=60.0)
    quiet("network pass 1/1")
    quiet.close()
    assert capsys.readouterr().err == ""
    shown = StageProgress(after_s=0.0)
    time.sleep(0.2)
    shown("network pass 1/1")
    shown.close()
    assert "] network pass 1/1" in capsys.readouterr().err


def test_notices_in_the_command_lines_words():
    text = ("over max_superpoints=1000: set max_superpoints= / max_points= (None: no limit) or "
            "voxel_size=; use config='kitti', or FPFH + RANSAC "
            "(o3d_geotr.baselines.registration_fpfh_ransac, voxel_size=0.3); pass scale=0.001")
    assert cli_wording(text) == (
        "over --max-superpoints 1000: set --max-superpoints N / --max-points N (none: no limit) "
        "or --voxel-size N; use --config kitti, or FPFH + RANSAC (--backend fpfh-ransac, "
        "--voxel-size 0.3); pass --scale 0.001")


def test_register_command_prints_notices_and_writes_stages_and_counts(tmp_path):
    for name, seed in (("source", 4), ("target", 5)):
        o3d.io.write_point_cloud(str(tmp_path / f"{name}.ply"), o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(terrain(40.0, 8000, seed))))
    run = CliRunner().invoke(main, ["register", str(tmp_path / "source.ply"),
                                    str(tmp_path / "target.ply"), "--max-superpoints", "200",
                                    "--max-points", "4000", "--output", str(tmp_path / "r.json")])
    assert run.exit_code == 0, run.output
    assert "warning: the pair gives" in run.stderr and "--max-superpoints 200" in run.stderr
    written = json.loads((tmp_path / "r.json").read_text())
    assert set(written["seconds"]) == {"inputs", "pyramid", "network", "estimation", "evaluation"}
    network = written["network"]
    assert max(network["source_superpoints"], network["target_superpoints"]) <= 200
    assert network["source_points"] <= 4000 and network["threads"] >= 1
    assert network["voxel_size"] > 0.05
    assert written["notices"] and "--max-superpoints 200" in written["notices"][0]


def test_register_command_rejects_a_bad_budget(tmp_path):
    np.save(tmp_path / "a.npy", terrain(2.0, 500, 0))
    run = CliRunner().invoke(main, ["register", str(tmp_path / "a.npy"), str(tmp_path / "a.npy"),
                                    "--max-points", "-3"])
    assert run.exit_code == 2 and "not a whole number >= 1" in run.output


def test_large_inputs_benchmark_runs_quick(demo_pair):
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "large_inputs.py"), "--quick"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.count("| GeoTransformer (defaults) |") == 2
    assert out.stdout.count("ratio GeoTransformer / FPFH + RANSAC (model voxel) =") == 2
    assert "notice: the pair gives" in out.stdout       # the outdoor pair is coarsened
