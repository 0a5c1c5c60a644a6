"""Synthetic RGB-D scans of procedural indoor scenes with exact ground truth.

Python API:
    generate_dataset(out_dir, scenes, seed, SynthConfig(...))  -> list[SceneResult]
    generate_scene(out_dir, seed, SynthConfig(...), index)     -> SceneResult
    build_scene(rng, kind), Renderer, make_trajectory            for in-memory use
CLI: `o3d-geotr synth OUT --scenes N --seed S --frames F --frames-per-fragment K`
(`--object-meshes DIR`: real meshes among the furniture and objects, `meshes.py`).
The folder layout is described in `pipelines.synthetic.generate`.
"""
from .config import SynthConfig
from .generate import SceneResult, generate_dataset, generate_scene, scene_name
from .render import Renderer
from .scene import SyntheticScene, build_scene
from .trajectory import make_trajectory

__all__ = ["SynthConfig", "SceneResult", "generate_dataset", "generate_scene", "scene_name",
           "Renderer", "SyntheticScene", "build_scene", "make_trajectory"]
