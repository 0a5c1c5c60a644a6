"""Training data made to travel: the clouds of a data folder voxelised once and written as
float32 .npy in the same layout, for a machine without Open3D (an accelerator image), where
the run trains on them with `--input-voxel-size 0` (they are voxelised already).

- 3DMatch layout: <scene>/cloud_bin_<i>.npy beside a copy of gt.log (and gt_overlap.log);
- pair folders (../shared/data/real_validation's layout): <pair>/source.npy, target.npy
  beside a copy of gt.txt (and meta.json).

    python -m pipelines.training.carry DATA OUT --voxel 0.05
"""
from __future__ import annotations

import shutil
from pathlib import Path

import click
import numpy as np

from pipelines.atomic import atomic_path
from pipelines.dataset_layout import discover_scenes, fragment_path, real_pair_folders, scene_name
from pipelines.io_formats import read_gt_log

from .datasets import load_points

SCENE_FILES = ("gt.log", "gt_overlap.log")
PAIR_FILES = ("gt.txt", "meta.json")


def _write_cloud(source: Path, target: Path, voxel: float | None) -> int:
    """The cloud of `source` voxelised (None: as it is), as float32 .npy at `target`; bytes."""
    points = load_points(source, voxel)
    with atomic_path(target) as temporary:
        np.save(temporary, points.astype(np.float32))
    return target.stat().st_size


def _copy_present(folder: Path, out: Path, names: tuple[str, ...]) -> None:
    for name in names:
        if (folder / name).is_file():
            shutil.copyfile(folder / name, out / name)


def carry_dataset(data: Path, out: Path, voxel: float | None) -> dict[str, int]:
    """Write the clouds of `data` (3DMatch layout or pair folders) to `out` as float32 .npy,
    voxelised at `voxel` metres; the counts of what was written."""
    data, out = Path(data), Path(out)
    written = {"clouds": 0, "bytes": 0}
    pairs = real_pair_folders(data)
    if pairs:
        for folder in pairs:
            target = out / folder.name
            target.mkdir(parents=True, exist_ok=True)
            for name in ("source.npy", "target.npy"):
                written["bytes"] += _write_cloud(folder / name, target / name, voxel)
                written["clouds"] += 1
            _copy_present(folder, target, PAIR_FILES)
        return written
    for scene in discover_scenes(data):
        target = out / scene_name(scene)
        target.mkdir(parents=True, exist_ok=True)
        indices = sorted({i for pair in read_gt_log(scene / "gt.log").matrices for i in pair})
        for index in indices:
            written["bytes"] += _write_cloud(fragment_path(scene, index, None),
                                             target / f"cloud_bin_{index}.npy", voxel)
            written["clouds"] += 1
        _copy_present(scene, target, SCENE_FILES)
    return written


@click.command("carry")
@click.argument("data", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--voxel", type=float, default=None, help="Voxel size, metres (default: as they are).")
def carry_command(data: Path, out: Path, voxel: float | None) -> None:
    """Write the clouds of DATA to OUT as float32 .npy, voxelised at --voxel."""
    try:
        written = carry_dataset(data, out, voxel)
    except ValueError as err:
        raise click.UsageError(str(err)) from None
    click.echo(f"{written['clouds']} clouds, {written['bytes'] / 2 ** 20:.1f} MiB in {out}")


if __name__ == "__main__":
    carry_command()
