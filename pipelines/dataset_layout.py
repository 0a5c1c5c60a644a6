"""Where the clouds and ground truth of a registration dataset are: the 3DMatch layout
(<scene>/cloud_bin_<i>.ply or .npy + gt.log, also under <scene>/fragments/) and folders of
pairs laid out as ../shared/data/real_validation (source.npy, target.npy, gt.txt). Paths
only: the readers are elsewhere, and nothing here needs Open3D."""
from __future__ import annotations

from pathlib import Path

# A fragment's file, by preference: Open3D's format, else numpy's (clouds already voxelised
# and carried where Open3D is not installed).
FRAGMENT_SUFFIXES = (".ply", ".npy")


def discover_scenes(dataset: str | Path) -> list[Path]:
    """Folders holding gt.log: DATASET, DATASET/<scene> or DATASET/<scene>/fragments."""
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise ValueError(f"dataset {dataset} is not a folder")
    if (dataset / "gt.log").is_file():
        return [dataset]
    scenes = sorted({p.parent for p in list(dataset.glob("*/gt.log"))
                     + list(dataset.glob("*/fragments/gt.log"))})
    if not scenes:
        raise ValueError(f"{dataset} has no gt.log, nor any sub-folder with one; expected the "
                         "3DMatch layout <scene>/cloud_bin_<i>.ply + gt.log + gt.info")
    return scenes


def scene_name(folder: Path) -> str:
    """`<scene>` of <scene>/ or <scene>/fragments/."""
    return folder.parent.name if folder.name == "fragments" else folder.name


def fragment_path(scene: Path, index: int, fragments_root: Path | None) -> Path:
    """cloud_bin_<index>.ply (or .npy) beside gt.log, else under FRAGMENTS/<scene>[/fragments]/."""
    name = f"cloud_bin_{index}.ply"
    places = [scene]
    if fragments_root is not None:
        places += [fragments_root / scene_name(scene),
                   fragments_root / scene_name(scene) / "fragments"]
    for place in places:
        for suffix in FRAGMENT_SUFFIXES:
            if (place / name).with_suffix(suffix).is_file():
                return (place / name).with_suffix(suffix)
    raise ValueError(f"{name} (named by {scene / 'gt.log'}) is in none of "
                     f"{', '.join(str(p) for p in places)}; pass --fragments ROOT if the "
                     "clouds are kept apart from the benchmark files")


def real_pair_folders(folder: Path) -> list[Path]:
    """The pair sub-folders (with gt.txt) of a folder laid out as
    ../shared/data/real_validation, sorted; empty where it has none."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if (p / "gt.txt").is_file())
