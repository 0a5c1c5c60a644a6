"""Registration pairs for training, from the folder layouts users have.

- 3DMatch-style fragment folders (`cloud_bin_<i>.ply` + gt.log [+ gt_overlap.log]), which is
  also the synthetic generator's layout (`OUT/<scene>/fragments/`). gt.log entry (i, j) maps
  fragment j into fragment i: ref = i, src = j.
- The reference's PREDATOR layout: `ROOT/<split>/<scene>/cloud_bin_<i>.pth` (numpy arrays
  saved with torch.save) + a metadata .pkl (list of dicts: overlap, pcd0, pcd1, rotation,
  translation, scene_name, ...). rotation / translation map pcd1 (src) into pcd0 (ref).
- Pair folders as ../shared/data/real_validation: `ROOT/<pair>/` with source.npy, target.npy
  and gt.txt (source -> target): ref = target, src = source. Real validation pairs in this
  layout are for `--val-data` (a run's validation), never for training.

Every pair carries `transform` mapping src onto ref, like `GeoTransformer`'s gt.
"""
from __future__ import annotations

import math
import os
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numpy._core.multiarray import _reconstruct

from pipelines.dataset_layout import discover_scenes, fragment_path, real_pair_folders, scene_name
from pipelines.io_formats import read_gt_log, read_overlap_log

from .augmentation import AugmentConfig, augment_pair, limit_points

METADATA_KEYS = ("pcd0", "pcd1", "rotation", "translation", "scene_name")
# What a torch-saved numpy array unpickles (numpy 2 and numpy 1 names), for weights_only loads.
NUMPY_PICKLE_GLOBALS = [_reconstruct, (_reconstruct, "numpy.core.multiarray._reconstruct"),
                        np.ndarray, np.dtype] + [type(np.dtype(t)) for t in
                                                 (np.float32, np.float64, np.float16)]


@dataclass(frozen=True)
class PairRecord:
    """Where a pair's clouds are and its gt; `overlap` is NaN where the source has none."""
    scene: str
    ref_path: Path
    src_path: Path
    transform: np.ndarray     # (4, 4) src -> ref
    overlap: float

    @property
    def name(self) -> str:
        return f"{self.scene}/{self.ref_path.stem}+{self.src_path.stem}"


@dataclass
class RegistrationPair:
    name: str
    ref_points: np.ndarray    # (N, 3) float32
    src_points: np.ndarray    # (M, 3) float32
    transform: np.ndarray     # (4, 4) float32, src -> ref


def fragment_folder_pairs(root: str | os.PathLike, fragments_root: str | os.PathLike | None = None
                          ) -> list[PairRecord]:
    """Pairs of every gt.log under `root` (ROOT, ROOT/<scene> or ROOT/<scene>/fragments)."""
    fragments = Path(fragments_root) if fragments_root is not None else None
    records = []
    for folder in discover_scenes(root):
        overlap_path = folder / "gt_overlap.log"
        overlaps = read_overlap_log(overlap_path) if overlap_path.is_file() else {}
        for (i, j), matrix in read_gt_log(folder / "gt.log").matrices.items():
            records.append(PairRecord(scene_name(folder), fragment_path(folder, i, fragments),
                                      fragment_path(folder, j, fragments), matrix,
                                      overlaps.get((i, j), math.nan)))
    return records


def pair_folder_pairs(root: str | os.PathLike) -> list[PairRecord]:
    """Pairs of a folder of pair folders (source.npy, target.npy, gt.txt source -> target);
    each pair folder is its own scene, of unknown overlap."""
    return [PairRecord(folder.name, folder / "target.npy", folder / "source.npy",
                       np.loadtxt(folder / "gt.txt").reshape(4, 4), math.nan)
            for folder in real_pair_folders(Path(root))]


def predator_pairs(root: str | os.PathLike, metadata: str | os.PathLike) -> list[PairRecord]:
    """Pairs of a reference metadata .pkl; point files are `root / entry['pcd0']`."""
    path = Path(metadata)
    if not path.is_file():
        raise ValueError(f"metadata file not found: {path}")
    try:
        with open(path, "rb") as handle:
            entries = pickle.load(handle)
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as err:
        raise ValueError(f"{path} is not a readable metadata pickle ({err})") from None
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise ValueError(f"{path}: expected a list of dicts (the reference's 3DMatch metadata)")
    records = []
    for number, entry in enumerate(entries):
        missing = [key for key in METADATA_KEYS if key not in entry]
        if missing:
            raise ValueError(f"{path}: entry {number} lacks {', '.join(missing)}")
        transform = np.eye(4)
        transform[:3, :3] = np.asarray(entry["rotation"], dtype=np.float64).reshape(3, 3)
        transform[:3, 3] = np.asarray(entry["translation"], dtype=np.float64).reshape(3)
        records.append(PairRecord(str(entry["scene_name"]), Path(root) / entry["pcd0"],
                                  Path(root) / entry["pcd1"], transform,
                                  float(entry.get("overlap", math.nan))))
    return records


def select_overlap(records: list[PairRecord], low: float, high: float = 1.0) -> list[PairRecord]:
    """Pairs with low < overlap <= high; pairs of unknown overlap are kept (gt.log already
    lists only the pairs its benchmark chose)."""
    return [r for r in records if math.isnan(r.overlap) or low < r.overlap <= high]


def split_scenes(records: list[PairRecord], val_scenes: int) -> tuple[list[PairRecord], list[PairRecord]]:
    """(train, validation): the last `val_scenes` scenes (sorted by name) are held out whole."""
    scenes = sorted({r.scene for r in records})
    if val_scenes < 0 or (val_scenes and val_scenes >= len(scenes)):
        raise ValueError(f"cannot hold out {val_scenes} of {len(scenes)} scenes for validation "
                         "and keep one for training; pass fewer validation scenes or --val-data")
    held = set(scenes[len(scenes) - val_scenes:]) if val_scenes else set()
    return ([r for r in records if r.scene not in held], [r for r in records if r.scene in held])


def read_points(path: Path) -> np.ndarray:
    """(N, 3) float64 points of a .ply/.pcd (Open3D), .npy, or .pth (torch-saved array)."""
    if not path.is_file():
        raise ValueError(f"point file not found: {path}")
    if path.suffix == ".pth":
        with torch.serialization.safe_globals(NUMPY_PICKLE_GLOBALS):
            try:
                points = torch.load(path, map_location="cpu", weights_only=True)
            except Exception as err:  # torch raises many types for foreign files
                raise ValueError(f"cannot read {path} as a torch-saved point array: "
                                 f"{str(err).splitlines()[0]}") from None
        points = points.numpy() if isinstance(points, torch.Tensor) else np.asarray(points)
    elif path.suffix == ".npy":
        points = np.load(path)
    else:
        from pipelines.reconstruction.inputs import read_fragment   # Open3D, for .ply / .pcd only
        points = np.asarray(read_fragment(path).points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{path}: expected (N, 3) points, got shape {points.shape}")
    return points.astype(np.float64)


def load_points(path: Path, voxel_size: float | None) -> np.ndarray:
    """`read_points`, voxelised at `voxel_size` metres (None or 0: as they are): what a
    training pair is made of, and what `carry` writes."""
    points = read_points(path)
    if not voxel_size:
        return points
    from o3d_geotr.inputs import voxel_downsample    # Open3D; data carried voxelised needs none
    return voxel_downsample(points, voxel_size)


class PairDataset:
    """Pairs loaded on demand; `sample(index, epoch)` is augmented with a random stream
    that depends only on (seed, epoch, index), so data never depends on run history."""

    def __init__(self, records: list[PairRecord], augment: AugmentConfig = AugmentConfig(),
                 seed: int = 0, voxel_size: float | None = None):
        if not records:
            raise ValueError("no registration pairs to train on: check the data folder and "
                             "the overlap band")
        self.records, self.augment, self.seed, self.voxel_size = records, augment, seed, voxel_size

    def __len__(self) -> int:
        return len(self.records)

    def _pair(self, record: PairRecord, ref: np.ndarray, src: np.ndarray,
              transform: np.ndarray) -> RegistrationPair:
        return RegistrationPair(record.name, ref.astype(np.float32), src.astype(np.float32),
                                transform.astype(np.float32))

    def sample(self, index: int, epoch: int) -> RegistrationPair:
        """Augmented training sample."""
        record = self.records[index]
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(epoch, index)))
        ref, src, transform = augment_pair(load_points(record.ref_path, self.voxel_size),
                                           load_points(record.src_path, self.voxel_size), record.transform,
                                           self.augment, rng)
        return self._pair(record, ref, src, transform)

    def original(self, index: int) -> RegistrationPair:
        """Un-augmented pair (validation), point-limited by a fixed per-pair stream."""
        record = self.records[index]
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(index,)))
        ref = limit_points(load_points(record.ref_path, self.voxel_size), self.augment.point_limit, rng)
        src = limit_points(load_points(record.src_path, self.voxel_size), self.augment.point_limit, rng)
        return self._pair(record, ref, src, record.transform)

    def epoch_order(self, epoch: int) -> np.ndarray:
        """The pair order of an epoch: a permutation fixed by (seed, epoch)."""
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(epoch, 1 << 30)))
        return rng.permutation(len(self.records))


def open_pairs(data: str | os.PathLike, metadata: str | os.PathLike | None = None,
               fragments_root: str | os.PathLike | None = None) -> list[PairRecord]:
    """Pairs of a data folder: PREDATOR layout when a metadata .pkl is given, pair folders
    (source.npy, target.npy, gt.txt) where it has them, else the 3DMatch fragment layout
    (real or synthetic)."""
    if not Path(data).is_dir():
        raise ValueError(f"data folder not found: {data}")
    if metadata is not None:
        return predator_pairs(data, metadata)
    if real_pair_folders(Path(data)):
        return pair_folder_pairs(data)
    return fragment_folder_pairs(data, fragments_root)
