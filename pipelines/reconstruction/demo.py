"""The embedded default input: a small synthetic RGB-D sequence, generated once and cached.

`o3d-geotr reconstruct` without INPUT runs on it: scene 0 of seed 0 of the synthetic
generator (`pipelines.synthetic.generate_scene`), DEMO_FRAMES frames at 640x480 in the
Redwood layout with its ground-truth trajectory.log, reconstructed with DEMO_CONFIG under
the user's settings. Generation writes a hidden partial folder and renames it when complete,
so an interrupted generation is never taken as done.
Cache: $O3D_GEOTR_CACHE/demo_sequence, default ~/.cache/o3d_geotr/demo_sequence.
"""
from __future__ import annotations

import os
from pathlib import Path

CACHE_VARIABLE = "O3D_GEOTR_CACHE"
DEMO_FRAMES = 150
DEMO_CONFIG = {"n_frames_per_fragment": 30}  # 5 fragments, 6 loop-closure candidates


def demo_cache_folder() -> Path:
    """Where the demo sequence is (or will be) cached."""
    root = os.environ.get(CACHE_VARIABLE) or Path.home() / ".cache" / "o3d_geotr"
    return Path(root) / "demo_sequence"


def demo_sequence(folder: str | Path | None = None, progress: bool = True) -> Path:
    """Path of the demo RGB-D sequence, generating it on first use."""
    from pipelines.synthetic import SynthConfig, generate_scene
    folder = Path(folder) if folder is not None else demo_cache_folder()
    if not (folder / "depth").is_dir():
        generate_scene(folder, seed=0, index=0, overwrite=True, progress=progress,
                       config=SynthConfig(frames=DEMO_FRAMES,
                                          frames_per_fragment=DEMO_CONFIG[
                                              "n_frames_per_fragment"]))
    return folder
