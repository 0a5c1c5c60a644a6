"""`o3d-geotr reconstruct`: the multiway reconstruction pipeline from the command line."""
from __future__ import annotations

from pathlib import Path

import click

from .config import BACKEND_ALIASES, BACKENDS, load_config, read_config_file
from .demo import DEMO_CONFIG, demo_sequence
from .pipeline import REPORT, reconstruct


class InputError(click.ClickException):
    """Bad input or settings: a one-line `Error: ...` message and exit code 2."""

    exit_code = 2


def metres_or_auto(value: str) -> float | str:
    """A --depth-max value: a number of metres, or "auto"."""
    if value == "auto":
        return value
    try:
        return float(value)
    except ValueError:
        raise click.BadParameter(f"{value!r} is neither a number of metres nor auto") from None


@click.command("reconstruct")
@click.argument("input", required=False, type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), default=Path("reconstruction"),
              show_default=True, help="Output folder (rerun to resume an interrupted run).")
@click.option("--config", "config_path", type=click.Path(path_type=Path),
              help="JSON with Open3D reconstruction-system keys.")
@click.option("--backend", type=click.Choice(BACKENDS + tuple(BACKEND_ALIASES)),
              help="Loop-closure registration back-end [config: global_registration; "
                   "default geotransformer].")
@click.option("--weights", help="GeoTransformer weights [config: geotransformer_weights].")
@click.option("--orientations", type=click.IntRange(min=1),
              help="GeoTransformer network passes per pair at most, over rotated copies of "
                   "the source [geotransformer_orientations; default 1; e.g. 3 for fragments in "
                   "arbitrary frames: the bundled weights stop at an answer that puts 30 % of "
                   "the source on the target].")
@click.option("--voxel-size", type=float, help="Registration voxel, metres [voxel_size].")
@click.option("--n-frames-per-fragment", type=int, help="[n_frames_per_fragment]")
@click.option("--depth-scale", type=float, help="Depth units per metre [depth_scale].")
@click.option("--depth-max", type=metres_or_auto,
              help="Metres, or auto [depth_max; default auto: where 80 % of the depth lies, "
                   "3-4 m].")
@click.option("--seed", type=int, help="[seed]")
@click.option("--no-preview", is_flag=True,
              help="Do not render scene/preview.png [render_preview: false].")
@click.option("--quiet", is_flag=True, help="No progress bars.")
def reconstruct_command(input: Path | None, out: Path, config_path: Path | None,
                        backend: str | None, weights: str | None, orientations: int | None,
                        voxel_size: float | None,
                        n_frames_per_fragment: int | None, depth_scale: float | None,
                        depth_max: float | str | None, seed: int | None, no_preview: bool,
                        quiet: bool) -> None:
    """Reconstruct an RGB-D folder or a fragment folder INPUT into --out.

    Without INPUT it runs on the demo sequence: a 150-frame synthetic scan generated once
    into $O3D_GEOTR_CACHE/demo_sequence (default ~/.cache/o3d_geotr/demo_sequence).
    """
    overrides = {"global_registration": backend, "geotransformer_weights": weights,
                 "geotransformer_orientations": orientations,
                 "voxel_size": voxel_size, "n_frames_per_fragment": n_frames_per_fragment,
                 "depth_scale": depth_scale, "depth_max": depth_max, "seed": seed,
                 "render_preview": False if no_preview else None}
    try:
        raw = read_config_file(config_path) if config_path else {}
        raw.update({k: v for k, v in overrides.items() if v is not None})
        if input is None:
            raw = {**DEMO_CONFIG, **raw}
        load_config(None, raw)
        source = input if input is not None else demo_sequence(progress=not quiet)
        report = reconstruct(source, out, raw, progress=not quiet)
    except ValueError as error:
        raise InputError(str(error)) from None
    registration = report["stages"]["registration"]
    resumed = [name for name, stage in report["stages"].items() if stage["resumed"]]
    not_placed = registration["fragments_not_placed"]
    contradicted = sum(edge["contradicted"] for edge in registration["edges"])
    by_others = f" ({contradicted} of them contradicted by the others)" if contradicted else ""
    click.echo(f"{report['input_kind']} input {source}: "
               f"{registration['pairs']} pairs, {registration['odometry_edges']} odometry "
               f"edges, {registration['backend']} edges {registration['loop_closures_kept']} "
               f"kept / {registration['loop_closures_rejected']} rejected{by_others}; "
               f"{len(not_placed)} fragment(s) not placed; "
               f"resumed: {', '.join(resumed) or 'nothing'}")
    for entry in not_placed:
        click.echo(f"not placed: {entry['fragment']}: {entry['reason']}")
    for entry in registration.get("fragments_unconfirmed", []):
        click.echo(f"unconfirmed: {entry['fragment']}: placed by edge(s) {', '.join(entry['edges'])} "
                   "alone, which no loop of kept edges but guesses cross-checks")
    if not_placed and len(registration["fragments_in_graph"]) == 1:
        click.echo("no pair of fragments was registered, so the scene is the first fragment "
                   "alone: lower min_overlap_ratio, try another back-end or check the input")
    click.echo(f"scene: {out / report['outputs']['mesh']}, {out / report['outputs']['glb']}, "
               f"{out / report['outputs']['trajectory_log']}; report: {out / REPORT}")
