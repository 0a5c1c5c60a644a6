"""Smoke runs of the benchmarks in bench/: each script on the smallest input it takes, as a
user runs it (a subprocess), so a change that breaks a benchmark fails here. The checks are
on the structure of what each script prints; the figures themselves are in BENCHMARKS.md."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from conftest import require_shared

ROOT = Path(__file__).resolve().parents[1]
NUMBER = r"[0-9]+(?:\.[0-9]+)?"


def run_bench(script: str, *args) -> str:
    """stdout of `python bench/SCRIPT ARGS`; the test fails with the script's stderr if it
    exits non-zero."""
    result = subprocess.run([sys.executable, str(ROOT / "bench" / script), *map(str, args)],
                            cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, f"bench/{script} exited {result.returncode}:\n{result.stderr[-4000:]}"
    return result.stdout


def table_rows(text: str, header: str) -> list[list[str]]:
    """The cells of each row of the markdown table whose header line starts with `header`."""
    lines = text.splitlines()
    start = next((k for k, line in enumerate(lines) if line.startswith(header)), None)
    assert start is not None, f"no table starting {header!r} in:\n{text}"
    assert lines[start + 1].startswith("|---|")
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return rows


def numbers(cells: list[str]) -> list[float]:
    """The cells as floats ('-' is not one); fails on anything else."""
    assert all(re.fullmatch(NUMBER, cell) for cell in cells), cells
    return [float(cell) for cell in cells]


@pytest.fixture(scope="module")
def one_real_pair(tmp_path_factory) -> Path:
    """A real_validation-layout folder holding one real 3DMatch pair (3DMatch band)."""
    pair = require_shared("data", "real_validation", "7-scenes-redkitchen_0-1")
    folder = tmp_path_factory.mktemp("real")
    (folder / pair.name).symlink_to(pair)
    return folder


@pytest.fixture(scope="module")
def three_frames(tmp_path_factory) -> Path:
    """The first 3 real RGB-D frames of ../shared/data/rgbd_frames with their poses as the
    sequence's trajectory.log."""
    source = require_shared("data", "rgbd_frames")
    folder = tmp_path_factory.mktemp("frames")
    for kind in ("color", "depth"):
        (folder / kind).mkdir()
        for path in sorted((source / kind).iterdir())[:3]:
            (folder / kind / path.name).symlink_to(path)
    (folder / "camera_intrinsic.json").symlink_to(source / "camera_intrinsic.json")
    poses = (source / "odometry.log").read_text().splitlines()[:3 * 5]   # 5 lines a pose
    (folder / "trajectory.log").write_text("\n".join(poses) + "\n")
    return folder


def test_accuracy_prints_stage_metrics_per_backend_and_band(one_real_pair, tmp_path):
    out = run_bench("accuracy.py", "--real", one_real_pair, "--backends", "geotransformer,fpfh-ransac",
                    "--seeds", 1, "--markdown", "--output", tmp_path / "result.json")
    rows = table_rows(out, "| backend | band | pairs | PIR | IR | FMR | RR |")
    assert [row[:3] for row in rows] == [["geotransformer", "3DMatch", "1"], ["geotransformer", "all", "1"],
                                         ["fpfh-ransac", "3DMatch", "1"], ["fpfh-ransac", "all", "1"]]
    for row in rows:
        numbers([cell for cell in row[3:] if cell != "-"])
    result = json.loads((tmp_path / "result.json").read_text())
    assert set(result) == {"weights", "orientations", "input_scale", "table", "rows"}
    assert {row["backend"] for row in result["rows"]} == {"geotransformer", "fpfh-ransac"}
    geotransformer = next(row for row in result["rows"] if row["backend"] == "geotransformer")
    assert 0 <= geotransformer["IR_answer"] <= 1 and result["input_scale"] == 1.0
    assert f"IR_answer {geotransformer['IR_answer']:.3f}" in out


def test_fragment_resemblance_prints_one_row_per_set(one_real_pair):
    out = run_bench("fragment_resemblance.py", "--real", one_real_pair, "--voxel", 0.05, "--markdown")
    rows = table_rows(out, "| set | fragments | density | thickness_mm |")
    assert [row[:2] for row in rows] == [["real 3DMatch (validation)", "2"]]
    numbers(rows[0][2:])


def test_train_step_speed_prints_seconds_per_step():
    require_shared("data", "demo_pair")
    out = run_bench("train_step_speed.py", "--runs", 1, "--configs", "narrow-5cm")
    assert re.search(rf"^narrow-5cm +{NUMBER} s/step +steps \[{NUMBER}\] +{NUMBER} M params +[0-9]+ points "
                     r"+superpoints \[[0-9]+, [0-9]+\]$", out, re.MULTILINE), out


def test_pose_graph_solver_agrees_with_open3d():
    out = run_bench("pose_graph_solver.py", "--frames", 100, "--sparse-only", "--repeats", 1)
    rows = table_rows(out, "| graph | nodes / edges | Open3D s |")
    assert [row[0] for row in rows] == ["100 frames"]
    *figures, speed_up, difference_mm = rows[0][2:]
    numbers(figures)
    assert speed_up.endswith("x") and numbers([speed_up[:-1]])
    assert numbers([difference_mm])[0] < 1.0       # both solve the same problem


def test_fragment_speed_compares_stage_one_with_open3d(three_frames):
    out = run_bench("fragment_speed.py", "--input", three_frames, "--fragment", 3, "--ids", 0,
                    "--repeats", 1)
    rows = table_rows(out, "| fragment | frames | Open3D (s) | ours (s) |")
    assert [row[:2] for row in rows] == [["0", "0-2"]]
    numbers(rows[0][2:5])
    calls, ate = (cell.split(" / ") for cell in rows[0][5:])
    numbers(calls + ate)                           # the folder's trajectory.log gives the ATE


def test_multiway_reports_the_ate_of_each_backend(three_frames, tmp_path):
    # one fragment per frame, fused at 2.3 cm (tsdf_cubic_size / 512): three small fragments
    config = {"n_frames_per_fragment": 1, "tsdf_cubic_size": 12.0, "python_multi_threading": False}
    out = run_bench("multiway.py", "--input", three_frames, "--backends", "fpfh-ransac",
                    "--config", json.dumps(config), "--work", tmp_path, "--markdown",
                    "--output", tmp_path / "results.json")
    rows = table_rows(out, "| sequence | back-end | frames | ATE RMSE (m) |")
    assert [row[:3] for row in rows] == [[three_frames.name, "fpfh-ransac", "3"]]
    row = json.loads((tmp_path / "results.json").read_text())[three_frames.name]["fpfh-ransac"]
    assert {"ate_rmse", "ate_max", "frames", "seconds", "loop_closures_kept",
            "loop_closures_wrong_after_optimization"} <= set(row)
    assert {"fragments", "registration", "refinement", "scene"} <= set(row["seconds"])
    assert row["ate_rmse"] < 0.05                  # 3 frames a few centimetres apart


def test_loop_closure_speed_times_each_mode_on_the_same_pairs(one_real_pair, tmp_path):
    pair = next(one_real_pair.iterdir())
    # fragments 0 and 2 (the one non-consecutive pair) are the real pair's source and target
    for index, name in enumerate(("source", "target", "target")):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.load(pair / f"{name}.npy")))
        o3d.io.write_point_cloud(str(tmp_path / f"fragment_{index:03d}.ply"), cloud)
    out = run_bench("loop_closure_speed.py", tmp_path, "--pairs", 1, "--repeats", 1)
    rows = table_rows(out, "| pair | geotransformer (s) |")
    assert [row[0] for row in rows] == ["0 -> 2", "median"]
    numbers(rows[0][1:])
    assert float(rows[0][-1]) < 0.01               # the fast paths are exact
    assert re.search(rf"ratio GeoTransformer / without fast paths = {NUMBER}; GeoTransformer / "
                     rf"FPFH \+ RANSAC = {NUMBER} \(without fast paths: {NUMBER}\)", out), out


def test_multiway_unordered_places_the_real_set_with_the_truth(tmp_path):
    real = require_shared("data", "real_validation")
    # the real sets only, at 10 cm voxels (the default 5 cm takes twice as long)
    out = run_bench("multiway.py", "--unordered", "--sequences", 0, "--real", real,
                    "--backends", "fpfh-ransac", "--config", json.dumps({"voxel_size": 0.1}),
                    "--work", tmp_path, "--markdown", "--output", tmp_path / "results.json")
    rows = table_rows(out, "| set | fragments | pairs >30 / 10-30 / <10 % | back-end |")
    assert [row[:4] for row in rows[:4]] == [
        [name, "6", "11 / 3 / 1", backend] for name in ("real redkitchen", "real redkitchen, moved")
        for backend in ("truth (oracle)", "fpfh-ransac")]
    assert [(row[0], row[1], row[3]) for row in rows[4:]] == [
        (name, "12", backend)
        for name in ("real redkitchen halves", "real redkitchen halves, shared band")
        for backend in ("truth (oracle)", "fpfh-ransac")]
    assert all(sum(map(int, row[2].split(" / "))) == 66 for row in rows[4:])   # every pair
    for row in rows:
        within, wrong, right, seconds = (row[4].split(" of "), row[6].split(" / "),
                                         row[7].split(" of "), row[9].split(" / "))
        named = re.fullmatch(r"(\d+) \((\d+); (\d+)\)", row[10])
        assert named, row[10]
        numbers(within + [row[5]] + wrong + right + [row[8]] + seconds + list(named.groups()))
    result = json.loads((tmp_path / "results.json").read_text())
    assert "oracle" in result["truth"]
    for name in ("real redkitchen", "real redkitchen, moved"):
        truth = result["sets"][name]["rows"]["truth (oracle)"]
        assert truth["within_tolerance"] == truth["placed"] == 6      # the truth places them all
        assert truth["not_placed"] == truth["wrong_edges_kept"] == 0
        assert truth["right_answers"] == truth["pairs"] == 15           # the oracle answers every pair
    for name in ("real redkitchen halves", "real redkitchen halves, shared band"):
        truth = result["sets"][name]["rows"]["truth (oracle)"]
        assert truth["right_answers"] == truth["pairs"] == 66          # every pair of pieces
        assert [f.split("/")[-1][:-1] for f in result["sets"][name]["about"]["fragments"]].count(
            "cloud_bin_10") == 2                                         # both halves of each
    entry = result["sets"]["real redkitchen"]
    assert {"ate_rmse", "wrong_edges_kept", "contradicted_wrong_edges_kept", "edges", "not_placed", "fragments_not_placed",
            "seconds", "registration_seconds"} <= set(entry["rows"]["fpfh-ransac"])
    # 3DMatch's fragments disagree with their own poses by centimetres: ICP moves the truth
    assert 0.005 < entry["truth_icp_spread"] < 0.2
    assert entry["about"]["chain"] and len(entry["about"]["chain_disagreement"]) == 9
    assert max(d["metres"] for d in entry["about"]["chain_disagreement"].values()) < 1e-6


def test_coarse_matching_prints_backbone_transformer_and_chance_per_set(one_real_pair, tmp_path):
    """The real pair also as a training set in the 3DMatch fragment layout (gt.log maps
    fragment 1, the source, into fragment 0)."""
    from pipelines.io_formats import FragmentPairs, write_gt_log
    pair = next(one_real_pair.iterdir())
    scene = tmp_path / "scene"
    scene.mkdir()
    for index, name in enumerate(("target", "source")):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.load(pair / f"{name}.npy")))
        o3d.io.write_point_cloud(str(scene / f"cloud_bin_{index}.ply"), cloud)
    write_gt_log(scene / "gt.log", FragmentPairs(2, {(0, 1): np.loadtxt(pair / "gt.txt")}))
    out = run_bench("coarse_matching.py", "--real", one_real_pair, "--set", f"train={tmp_path}",
                    "--pairs", 1, "--markdown")
    rows = table_rows(out, "| set | features | pairs | PIR@32 | PIR@256 |")
    assert [row[:3] for row in rows] == [[name, feature, "1"] for name in ("real validation", "train")
                                         for feature in ("backbone", "transformer", "chance")]
    for row in rows:
        assert all(0.0 <= value <= 1.0 for value in numbers(row[3:]))
    assert [row[3:] for row in rows[:3]] == [row[3:] for row in rows[3:]]   # the same pair


def test_truth_fit_finds_the_real_sets_truth_centimetres_off_its_geometry(tmp_path):
    """bench/truth_fit.py on the real fragment set: a row per overlapping pair, and the
    finding the unordered benchmark's verdicts rest on: every ICP variant moves 3DMatch's
    truth by centimetres (median above 2 cm) to where the clouds fit better on most pairs,
    and the variants end within a centimetre of each other (median)."""
    out = run_bench("truth_fit.py", "--real", require_shared("data", "real_validation"),
                    "--work", tmp_path)
    rows = table_rows(out, "| pair |")
    assert len(rows) >= 10
    variants = re.findall(rf"moves the truth by ({NUMBER}) cm .* on ([0-9]+) pairs", out)
    assert len(variants) == 3
    for median_cm, better in variants:
        assert float(median_cm) > 2.0 and int(better) > len(rows) // 2
    [apart] = re.findall(rf"the three ends lie within ({NUMBER}) cm of each other", out)
    assert float(apart) < 1.0
