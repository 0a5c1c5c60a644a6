"""`o3d-geotr evaluate trajectory|pairs`: ATE of a trajectory, the 3DMatch pair protocol."""
from __future__ import annotations

from pathlib import Path

import click

from pipelines.atomic import write_json_atomic
from pipelines.reconstruction.cli import InputError
from pipelines.reconstruction.config import BACKENDS, load_config

from .pairs import evaluate_pairs, format_table
from .plots import write_trajectory_plot
from .trajectory import evaluate_trajectory_files


@click.group("evaluate")
def evaluate() -> None:
    """Accuracy of trajectories and of pairwise registration."""


@evaluate.command("trajectory")
@click.argument("estimated", type=click.Path(path_type=Path))
@click.argument("ground_truth", type=click.Path(path_type=Path))
@click.option("--plot", type=click.Path(path_type=Path),
              help="PNG of the paths from above and the error over time "
                   "[default: <ESTIMATED stem>_ate.png beside it].")
@click.option("--output", type=click.Path(path_type=Path), help="Write the result as JSON.")
@click.option("--frame-rate", type=float, default=30.0, show_default=True,
              help="Timestamps of .log frames: index / rate.")
def trajectory_command(estimated: Path, ground_truth: Path, plot: Path | None,
                       output: Path | None, frame_rate: float) -> None:
    """ATE (RMSE after rigid alignment) of ESTIMATED against GROUND_TRUTH (.log or TUM)."""
    try:
        result = evaluate_trajectory_files(estimated, ground_truth, frame_rate)
    except ValueError as error:
        raise InputError(str(error)) from None
    plot = plot or estimated.with_name(f"{estimated.stem}_ate.png")
    write_trajectory_plot(plot, result.timestamps, result.aligned_positions,
                          result.ground_truth_positions, result.errors,
                          f"{estimated.parent.name}/{estimated.name} against "
                          f"{ground_truth.parent.name}/{ground_truth.name}")
    summary = result.summary
    click.echo(f"ATE RMSE {summary['ate_rmse']:.4f} m over {summary['frames']} frames "
               f"(mean {summary['mean']:.4f}, median {summary['median']:.4f}, "
               f"max {summary['max']:.4f} m); plot: {plot}")
    if summary["association"] == "order":
        click.echo("note: no timestamps of the two files meet; their poses were associated by "
                   "order (both hold the same number)", err=True)
    if output:
        write_json_atomic(output, {**summary, "per_frame_errors": result.errors.tolist(),
                                   "alignment": result.alignment.tolist()})


@evaluate.command("pairs")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--backend", "backends", multiple=True, type=click.Choice(BACKENDS),
              default=("geotransformer",), show_default=True, help="Repeat for a table.")
@click.option("--weights", help="GeoTransformer weights.")
@click.option("--voxel-size", type=float, default=0.05, show_default=True,
              help="FPFH back-ends' voxel, metres.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--fragments", "fragments_root", type=click.Path(path_type=Path),
              help="Root of <scene>/cloud_bin_<i>.ply when not beside gt.log.")
@click.option("--output", type=click.Path(path_type=Path), help="Write all results as JSON.")
def pairs_command(dataset: Path, backends: tuple[str, ...], weights: str | None,
                  voxel_size: float, seed: int, fragments_root: Path | None,
                  output: Path | None) -> None:
    """3DMatch protocol (IR, FMR, RR, RRE, RTE) on DATASET (3DMatch layout)."""
    try:
        config = load_config(None, {"voxel_size": voxel_size, "seed": seed,
                                    "geotransformer_weights": weights})
        result = evaluate_pairs(dataset, backends, config, fragments_root)
    except ValueError as error:
        raise InputError(str(error)) from None
    click.echo(format_table(result["table"]))
    if output:
        write_json_atomic(output, result)
