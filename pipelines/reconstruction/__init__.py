"""Multiway reconstruction: RGB-D or fragment folders -> pose graphs, trajectory, scene.

    from pipelines import reconstruct
    report = reconstruct("scan/", "out/", {"global_registration": "fpfh-ransac"})

CLI: `o3d-geotr reconstruct [INPUT] [--out DIR] [--config config.json] [--backend ...]`.

Stages (each a function here): `make_fragment` (RGB-D odometry, fragment pose graph, TSDF),
`register_fragments` (odometry edges + back-end loop closures, weak-edge rule),
`optimize_pose_graph` (LM + line processes), `discover_loop_closures` (pairs the optimised
poses overlap), `refine_pose_graph` (multi-scale ICP), second optimisation,
`solve_frame_pose_graph` (RGB-D input: all frames, fragments that bend, fragment edges
checked by frame pairs), `integrate_scene` / `merge_fragments`.

Out folder:
    fragments/fragment_NNN.{json,ply}, fragment_optimized_NNN.json   (RGB-D input only)
    scene/global_registration.json, global_registration_optimized.json,
          refined_registration.json, refined_registration_optimized.json,
          frame_registration.json, frame_registration_optimized.json (RGB-D input)
                                                                  (Open3D JSON)
    scene/trajectory.log (Redwood, camera-to-world per frame; per fragment for fragment
          input), scene/trajectory_tum.txt (TUM, timestamp = index / frame_rate)
    scene/integrated.ply (TSDF mesh; the merged points for fragment input),
          scene/integrated_points.ply, scene/scene.glb (binary glTF, vertex colours)
    report.json (per stage: seconds, counts, every edge with kept/rejected and why)
    cache/pairs/*.json (per-pair results keyed by inputs + settings), .state/ (resume)
Config keys and defaults: `DEFAULT_CONFIG` in `config.py`.
"""
from .config import DEFAULT_CONFIG, load_config
from .fragments import make_fragment, make_fragment_pose_graph
from .frame_level import optimize_frame_pose_graph, solve_frame_pose_graph
from .inputs import discover_input
from .optimization import optimize_pose_graph
from .pipeline import reconstruct
from .refinement import discover_loop_closures, refine_pose_graph
from .registration import register_fragments
from .scene import integrate_scene, merge_fragments

__all__ = ["DEFAULT_CONFIG", "load_config", "discover_input", "make_fragment",
           "make_fragment_pose_graph", "register_fragments", "optimize_pose_graph",
           "discover_loop_closures", "refine_pose_graph", "solve_frame_pose_graph",
           "optimize_frame_pose_graph", "integrate_scene", "merge_fragments", "reconstruct"]
