"""`o3d-geotr register SOURCE TARGET`: one pairwise global registration from files.

Reads PLY / PCD / XYZ / PTS (Open3D's readers) or NPY (an (N, 3) array), runs the chosen
back-end, prints the 4x4 transform (source -> target, Open3D's convention), fitness, inlier
RMSE and time, and optionally writes a JSON result and the aligned source (atomically).
"""
from __future__ import annotations

import json
import re
import threading
import time
import warnings
from pathlib import Path
from typing import Callable

import click
import numpy as np
import open3d as o3d

from pipelines.atomic import atomic_write_text, write_with_open3d
from pipelines.ply_files import check_ply_complete
from pipelines.reconstruction.config import BACKENDS

OPEN3D_CLOUD_SUFFIXES = {".ply", ".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts"}


class InputFileError(click.ClickException):
    """A one-line error for an unusable input file; exit code 2 like a usage error."""
    exit_code = 2


def read_cloud(path: Path) -> o3d.geometry.PointCloud:
    """A point cloud from PLY/PCD/XYZ/PTS or an (N, 3) .npy array, or InputFileError."""
    suffix = path.suffix.lower()
    if not path.is_file():
        raise InputFileError(f"{path}: no such file")
    if suffix == ".npy":
        try:
            points = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as err:
            raise InputFileError(f"{path}: not a readable .npy array ({err})") from None
        if points.ndim != 2 or points.shape[1] != 3 or points.dtype.kind not in "fiu":
            raise InputFileError(f"{path}: expected an (N, 3) numeric array, got {points.dtype} {points.shape}")
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    if suffix not in OPEN3D_CLOUD_SUFFIXES:
        raise InputFileError(f"{path}: unsupported format '{suffix}'; use one of "
                             f"{', '.join(sorted(OPEN3D_CLOUD_SUFFIXES | {'.npy'}))}")
    try:
        check_ply_complete(path)
    except ValueError as err:
        raise InputFileError(str(err)) from None
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.io.read_point_cloud(str(path))   # our message replaces Open3D's warning
    if not cloud.has_points():
        raise InputFileError(f"{path}: Open3D read no points (empty or corrupt file)")
    return cloud


# Calls running longer than this show their stages on stderr as they start.
PROGRESS_AFTER_S = 2.0
# The API's words in notices, as the command line says them.
CLI_WORDS = {"o3d_geotr.baselines.registration_fpfh_ransac": "--backend fpfh-ransac",
             "released KITTI checkpoint": "released KITTI checkpoint (--model PATH)",
             "(None: no limit": "(none: no limit"}
CLI_OPTION = re.compile(r"\b(max_points|max_superpoints|voxel_size|scale|config)="
                        r"'?([^\s,;)']*)'?")


def run_backend(backend: str, source, target, model: str | None, config: str, voxel_size: float | str,
                scale: float | None, seed: int, device: str, orientations: int | None = None,
                budgets: dict | None = None, progress: Callable[[str], None] | None = None):
    """The back-end's RegistrationResult for source -> target, and GeoTransformer's
    Correspondences (timings, counts; None for the other back-ends)."""
    if backend == "fpfh-ransac":
        from o3d_geotr.baselines import registration_fpfh_ransac
        return registration_fpfh_ransac(source, target, voxel_size=voxel_size, seed=seed), None
    if backend == "fgr":
        from o3d_geotr.baselines import registration_fgr
        return registration_fgr(source, target, voxel_size=voxel_size, seed=seed), None
    if backend == "kiss-matcher":
        from o3d_geotr.baselines import registration_kiss_matcher
        return registration_kiss_matcher(source, target, voxel_size=voxel_size), None
    import o3d_geotr
    if progress is not None:
        progress("loading the model")
    registration = o3d_geotr.load_model(model, config=config, device=device)
    return registration.register_with_details(source, target, voxel_size=voxel_size, scale=scale,
                                              seed=seed, orientations=orientations,
                                              progress=progress, **(budgets or {}))


def cli_wording(message: str) -> str:
    """A notice in the command line's words: `max_points=N` -> `--max-points N`, ..."""
    for api, cli in CLI_WORDS.items():
        message = message.replace(api, cli)
    return CLI_OPTION.sub(lambda m: f"--{m.group(1).replace('_', '-')} {m.group(2) or 'N'}", message)


class StageProgress:
    """Stage lines on stderr for calls that run longer than `after_s`: the stage under way at
    that moment and every later one, each with the seconds since the call began."""

    def __init__(self, after_s: float = PROGRESS_AFTER_S):
        self.start = time.perf_counter()
        self.current: str | None = None
        self.shown = False
        self.lock = threading.Lock()
        self.timer = threading.Timer(after_s, self._reveal)
        self.timer.daemon = True
        self.timer.start()

    def _echo(self, stage: str) -> None:
        click.echo(f"[{time.perf_counter() - self.start:6.1f} s] {stage}", err=True)

    def _reveal(self) -> None:
        with self.lock:
            self.shown = True
            if self.current is not None:
                self._echo(self.current)

    def __call__(self, stage: str) -> None:
        with self.lock:
            self.current = stage
            if self.shown:
                self._echo(stage)

    def close(self) -> None:
        """Stop the timer (a call done before `after_s` prints nothing)."""
        self.timer.cancel()


class NoticeEcho:
    """`warnings.showwarning` for the command: each notice on stderr as it is raised, in the
    command line's words, and kept for the JSON result."""

    def __init__(self):
        self.notices: list[str] = []

    def __call__(self, message, category, filename, lineno, file=None, line=None) -> None:
        text = cli_wording(str(message))
        self.notices.append(text)
        click.echo(f"warning: {text}", err=True)


def result_dict(result, seconds: float, backend: str, corr=None, notices: list[str] = ()) -> dict:
    """The JSON result: transform, Open3D's evaluation, seconds; for GeoTransformer also the
    seconds per stage, what the network saw and the notices."""
    summary = {"backend": backend, "transformation": np.asarray(result.transformation).tolist(),
               "fitness": float(result.fitness), "inlier_rmse": float(result.inlier_rmse),
               "correspondences": len(result.correspondence_set), "time_s": round(seconds, 4)}
    if corr is not None:
        summary.update(seconds={k: round(v, 4) for k, v in corr.timings.items()},
                       network=dict(corr.counts, voxel_size=corr.network_voxel_size,
                                    threads=corr.threads))
    summary["notices"] = list(notices)
    return summary


class BudgetType(click.ParamType):
    """A budget on the command line: a whole number >= 1, 'none' (no limit) or 'auto'."""
    name = "N|none|auto"

    def convert(self, value, param, ctx):
        if isinstance(value, int) or value in (None, "auto"):
            return value
        if str(value).lower() == "none":
            return None
        try:
            number = int(value)
        except ValueError:
            number = 0
        if number < 1:
            self.fail(f"{value!r} is not a whole number >= 1, 'none' or 'auto'", param, ctx)
        return number


@click.command("register")
@click.argument("source", type=click.Path(path_type=Path))
@click.argument("target", type=click.Path(path_type=Path))
@click.option("--backend", type=click.Choice(BACKENDS), default="geotransformer", show_default=True)
@click.option("--model", "model", default=None,
              help="GeoTransformer checkpoint path (default: the bundled weights).")
@click.option("--config", default="3dmatch", show_default=True,
              help="Model config of a released checkpoint: 3dmatch, kitti, modelnet (+ -lite).")
@click.option("--voxel-size", type=float, default=None,
              help="Voxel size in metres (default: the model's own for geotransformer; 0.05 for "
                   "the classical back-ends).")
@click.option("--scale", type=float, default=None, help="Factor to metres, e.g. 0.001 for millimetres.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--orientations", type=click.IntRange(min=1), default=None,
              help="GeoTransformer passes at most over rotated copies of the source, the best "
                   "kept; they stop at an answer the model's orientation_stop accepts (default: "
                   "the model's setting; 1: one pass, fastest).")
@click.option("--max-points", type=BudgetType(), default="auto", show_default=True,
              help="GeoTransformer: points per cloud the network sees (a seeded sample beyond; "
                   "'auto': the model's budget, 'none': no limit).")
@click.option("--max-superpoints", type=BudgetType(), default="auto", show_default=True,
              help="GeoTransformer: superpoints per cloud (beyond, the pair is seen at a coarser "
                   "voxel; 'auto': the model's budget, 'none': no limit, slow on large scenes).")
@click.option("--device", default="cpu", show_default=True)
@click.option("--output", type=click.Path(path_type=Path), default=None,
              help="Write the result as JSON (with seconds per stage and what the network saw).")
@click.option("--aligned", type=click.Path(path_type=Path), default=None,
              help="Write the source transformed onto the target (PLY).")
def register_command(source: Path, target: Path, backend: str, model: str | None, config: str,
                     voxel_size: float | None, scale: float | None, seed: int,
                     orientations: int | None, max_points, max_superpoints, device: str,
                     output: Path | None, aligned: Path | None) -> None:
    """Register SOURCE onto TARGET; print the 4x4 transform (source -> target)."""
    source_cloud, target_cloud = read_cloud(source), read_cloud(target)
    if voxel_size is None:
        voxel_size = "auto" if backend == "geotransformer" else 0.05
    start = time.perf_counter()
    echo, progress = NoticeEcho(), StageProgress()
    with warnings.catch_warnings():
        # Notices (wrong units, budgets, dropped NaN points) reach stderr when they are raised,
        # before a long network pass, not after it.
        warnings.simplefilter("always")
        warnings.showwarning = echo
        try:
            result, corr = run_backend(backend, source_cloud, target_cloud, model, config,
                                       voxel_size, scale, seed, device, orientations,
                                       {"max_points": max_points,
                                        "max_superpoints": max_superpoints}, progress)
        except ValueError as err:
            raise InputFileError(str(err)) from None
        finally:
            progress.close()
    seconds = time.perf_counter() - start
    summary = result_dict(result, seconds, backend, corr, echo.notices)
    click.echo(np.array2string(np.asarray(result.transformation), precision=6, suppress_small=True))
    click.echo(f"fitness {summary['fitness']:.4f}  inlier_rmse {summary['inlier_rmse']:.4f}  "
               f"correspondences {summary['correspondences']}  time {seconds:.2f} s ({backend})")
    if output is not None:
        atomic_write_text(output, json.dumps(summary, indent=2) + "\n")
    if aligned is not None:
        moved = o3d.geometry.PointCloud(source_cloud).transform(np.asarray(result.transformation))
        try:
            write_with_open3d(aligned, lambda name: o3d.io.write_point_cloud(name, moved))
        except OSError as err:
            raise InputFileError(f"{aligned}: {err}") from None
