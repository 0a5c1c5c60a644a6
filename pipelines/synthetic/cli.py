"""`o3d-geotr synth`: synthetic RGB-D scans of procedural indoor scenes with ground truth."""
from __future__ import annotations

from pathlib import Path

import click

from .config import SynthConfig
from .generate import MATCH_DIR, LOMATCH_DIR, generate_dataset
from .noise import SENSORS
from .real_scans import MIN_OVERLAP, build_asset_scenes


@click.command("synth")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--scenes", type=int, default=1, show_default=True, help="Number of scenes.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Random seed; same seed and options give the same files.")
@click.option("--frames", type=int, default=SynthConfig.frames, show_default=True,
              help="RGB-D frames per scene (30 Hz).")
@click.option("--frames-per-fragment", type=int, default=SynthConfig.frames_per_fragment,
              show_default=True, help="Consecutive frames fused into one fragment.")
@click.option("--noise/--no-noise", default=True, show_default=True,
              help="Sensor-like depth and colour noise (Augmented ICL-NUIM style).")
@click.option("--sensor", type=click.Choice(SENSORS), default=SynthConfig.sensor, show_default=True,
              help="Depth noise model: icl-nuim (Augmented ICL-NUIM) or kinect-v1 (Nguyen et "
                   "al. 2012: measured axial noise, flying pixels, holes).")
@click.option("--real-assets", type=click.Path(path_type=Path), default=None,
              help="Instead of procedural scenes, build real training scenes from this assets "
                   "folder (../shared/assets: TUM RGB-D sequences fused into fragments, real "
                   "Kinect scans cut into pairs; pipelines/synthetic/real_scans.py).")
@click.option("--object-meshes", type=click.Path(path_type=Path), default=None,
              help="Put real meshes from this folder into the rooms as furniture and clutter "
                   "(../shared/assets/object_meshes: ModelNet furniture, chairs, Stanford "
                   "scans; pipelines/synthetic/meshes.py).")
@click.option("--overwrite", is_flag=True, help="Replace the output of an earlier run in OUT.")
@click.option("--resume", is_flag=True,
              help="Continue an interrupted run in OUT with the same options.")
def synth(out: Path, scenes: int, seed: int, frames: int, frames_per_fragment: int,
          noise: bool, sensor: str, real_assets: Path | None, object_meshes: Path | None,
          overwrite: bool, resume: bool) -> None:
    """Render procedural indoor scenes as RGB-D sequences and 3DMatch-style fragments into OUT.

    Per scene: OUT/<scene>/{color,depth}/NNNNNN.png, camera_intrinsic.json, trajectory.log
    (ground truth), mesh.ply, fragments/cloud_bin_<i>.ply with gt.log, gt.info and
    gt_overlap.log; pairs split into OUT/3DMatch/<scene> (overlap > 30%) and
    OUT/3DLoMatch/<scene> (10-30%).
    """
    if real_assets is not None:
        try:
            counts = build_asset_scenes(real_assets, out, progress=True)
        except ValueError as error:
            raise click.UsageError(str(error)) from None
        for name, pairs in counts.items():
            click.echo(f"{out / name}: {pairs} pairs above {MIN_OVERLAP:.0%} overlap")
        return
    try:
        config = SynthConfig(frames=frames, frames_per_fragment=frames_per_fragment,
                             noise=noise, sensor=sensor, object_meshes=object_meshes)
        results = generate_dataset(out, scenes=scenes, seed=seed, config=config,
                                   overwrite=overwrite, resume=resume, progress=True)
    except ValueError as error:
        raise click.UsageError(str(error)) from None
    for result in results:
        click.echo(f"{result.path}: {result.layout}, {result.num_fragments} fragments, "
                   f"{result.pairs_3dmatch} {MATCH_DIR} pairs, "
                   f"{result.pairs_3dlomatch} {LOMATCH_DIR} pairs")
