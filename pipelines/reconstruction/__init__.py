"""Multiway reconstruction: RGB-D or fragment folders -> pose graphs, trajectory, scene."""
from .config import DEFAULT_CONFIG, load_config
from .fragments import make_fragment, make_fragment_pose_graph
from .inputs import discover_input
from .optimization import optimize_pose_graph
from .pipeline import reconstruct
from .refinement import refine_pose_graph
from .registration import register_fragments
from .scene import integrate_scene, merge_fragments

__all__ = ["DEFAULT_CONFIG", "load_config", "discover_input", "make_fragment",
           "make_fragment_pose_graph", "register_fragments", "optimize_pose_graph",
           "refine_pose_graph", "integrate_scene", "merge_fragments", "reconstruct"]
