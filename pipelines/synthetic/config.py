"""Settings of the synthetic RGB-D generator, validated once, saved with every dataset."""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass, fields

import numpy as np

from .meshes import mesh_files
from .noise import SENSORS

#: PrimeSense / ICL-NUIM intrinsics at 640x480; smaller test images scale them.
BASE_WIDTH, BASE_HEIGHT, BASE_FOCAL = 640, 480, 525.0


@dataclass(frozen=True)
class SynthConfig:
    """What to generate per scene. Every field that is set is saved in `synth_config.json`.

    frames:               RGB-D frames per scene, at `fps`.
    frames_per_fragment:  consecutive frames fused into one 3DMatch fragment (3DMatch: 50);
                          the frames after the last full fragment are left out of fragments.
    noise:                apply sensor depth noise and colour noise.
    sensor:               the depth noise model (`noise.SENSORS`): "icl-nuim" (Augmented
                          ICL-NUIM's Kinect model) or "kinect-v1" (Nguyen et al. 2012's
                          measured axial noise, flying pixels, holes).
    width, height:        image size; the intrinsics scale with it (fx = 525 at 640 px).
    depth_min, depth_max: sensor range in metres (noise model only).
    fusion_depth_max:     depth truncation of TSDF fusion, as in Open3D's reconstruction
                          system (`depth_max` = 3.0).
    tsdf_voxel_size:      TSDF voxel size in metres before the fragment voxelisation.
    fragment_voxel_size:  voxel size of the written fragments (3DMatch / PREDATOR: 2.5 cm).
    overlap_radius:       neighbour radius of the overlap ratio (1.5 x fragment voxel).
    match_overlap:        pairs above this overlap form the 3DMatch-like set.
    lomatch_overlap:      pairs in (lomatch_overlap, match_overlap] form the 3DLoMatch set.
    object_meshes:        folder of real meshes put into the rooms as furniture and clutter
                          (`meshes.MESH_LAYOUT`, e.g. ../shared/assets/object_meshes; a
                          path is kept as its string), or None for procedural shapes only
                          (then it is not saved, and the files are those of the procedural
                          generator).
    """

    frames: int = 300
    frames_per_fragment: int = 50
    noise: bool = True
    sensor: str = "icl-nuim"
    width: int = BASE_WIDTH
    height: int = BASE_HEIGHT
    fps: float = 30.0
    depth_min: float = 0.4
    depth_max: float = 5.0
    fusion_depth_max: float = 3.0
    tsdf_voxel_size: float = 0.01
    fragment_voxel_size: float = 0.025
    overlap_radius: float = 0.0375
    match_overlap: float = 0.3
    lomatch_overlap: float = 0.1
    object_meshes: str | None = None

    def __post_init__(self) -> None:
        for name in ("frames", "frames_per_fragment", "width", "height"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        for name in ("fps", "depth_min", "depth_max", "fusion_depth_max", "tsdf_voxel_size",
                     "fragment_voxel_size", "overlap_radius"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if self.sensor not in SENSORS:
            raise ValueError(f"sensor must be one of {', '.join(SENSORS)}, got {self.sensor!r}")
        if self.frames_per_fragment > self.frames:
            raise ValueError(f"frames_per_fragment ({self.frames_per_fragment}) is larger than "
                             f"frames ({self.frames}): no fragment can be fused; lower "
                             "--frames-per-fragment or raise --frames")
        if self.depth_min >= self.depth_max:
            raise ValueError(f"depth_min ({self.depth_min}) must be below depth_max "
                             f"({self.depth_max})")
        if not 0 <= self.lomatch_overlap < self.match_overlap <= 1:
            raise ValueError("need 0 <= lomatch_overlap < match_overlap <= 1, got "
                             f"{self.lomatch_overlap} and {self.match_overlap}")
        if self.object_meshes is not None:
            object.__setattr__(self, "object_meshes", os.fspath(self.object_meshes))
            mesh_files(self.object_meshes)

    @property
    def num_fragments(self) -> int:
        return self.frames // self.frames_per_fragment

    @property
    def intrinsic_matrix(self) -> np.ndarray:
        """3x3 pinhole matrix: fx = fy = 525 at 640 px, principal point at the image centre."""
        focal = BASE_FOCAL * self.width / BASE_WIDTH
        return np.array([[focal, 0.0, (self.width - 1) / 2],
                         [0.0, focal, (self.height - 1) / 2],
                         [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        """The settings; `object_meshes` only when set (JSON-friendly)."""
        values = asdict(self)
        if values["object_meshes"] is None:
            del values["object_meshes"]
        return values

    @classmethod
    def from_dict(cls, values: dict) -> "SynthConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown synthetic settings {sorted(unknown)}")
        return cls(**values)
