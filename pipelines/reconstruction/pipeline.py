"""The multiway reconstruction pipeline: `reconstruct(input, out, config)` and its stages,
in order:

- fragments     (RGB-D input only) odometry, fragment pose graphs, TSDF fragments
- registration  odometry edges + loop closures by the back-end, weak edges rejected
- optimization  global LM optimisation with line processes
- refinement    multi-scale (coloured) ICP of every kept edge (and, with
                `discover_loop_closures`, of the pairs the optimised poses overlap), second
                optimisation; fragment folders then ICP every pair that overlaps under
                that placement, from it, and optimise a third time
- frames        (RGB-D input, `frame_level_optimization`) a frame-level pose graph in which
                fragments bend where the fragment edges say so, those edges then checked
                frame by frame and the graph solved again (`frame_level/`)
- scene         all frames fused with the final poses; mesh, points, .glb, trajectories
- preview       scene/preview.png, an offscreen render of the scene
Each stage resumes from what an interrupted run finished (see `state.py`, `pair_cache.py`).
"""
from __future__ import annotations

import time
import warnings
from concurrent.futures import as_completed
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import open3d as o3d
from tqdm import tqdm

from ..atomic import write_json_atomic
from .backends import GEOTRANSFORMER_CONFIDENCE, check_backend
from .consistency import edges_off_placement, unconfirmed_fragments
from .config import STAGE_SETTINGS, ReconstructionConfig, read_config_file, unused_open3d_keys
from .fragments import (FRAGMENT_POINT_CLOUD, FRAGMENT_POSE_GRAPH_OPTIMIZED,
                        boundary_odometry, fragment_frame_ranges, fragment_poses,
                        make_fragment, warn_frames_without_depth)
from .frame_level import FrameLevelSolution, solve_frame_pose_graph
from .geometry_files import read_pose_graph, write_pose_graph
from .inputs import FragmentSet, RGBDSequence, discover_input, read_fragment
from .odometry import CheckedOdometry
from .optimization import count_loop_closures, optimize_pose_graph
from .pair_cache import PairCache, digest_of
from .preview import SCENE_PREVIEW, write_preview
from .refinement import discover_loop_closures, refine_pose_graph
from .registration import not_placed_reasons, register_fragments
from .scene import (SCENE_GLB, SCENE_MESH, SCENE_POINTS, TRAJECTORY_LOG, TRAJECTORY_TUM,
                    compose_frame_poses, integrate_scene, merge_fragments)
from .state import RunState, check_out_folder, remove_stale_temporaries, stage_key
from .workers import process_pool, worker_count

GLOBAL_POSE_GRAPH = "scene/global_registration.json"
GLOBAL_POSE_GRAPH_OPTIMIZED = "scene/global_registration_optimized.json"
REFINED_POSE_GRAPH = "scene/refined_registration.json"
REFINED_POSE_GRAPH_OPTIMIZED = "scene/refined_registration_optimized.json"
FRAME_POSE_GRAPH = "scene/frame_registration.json"
FRAME_POSE_GRAPH_OPTIMIZED = "scene/frame_registration_optimized.json"
REPORT = "report.json"
PAIR_CACHE = "cache/pairs"
# Part of every stage key: bumped when a stage's results change for the same settings
# (a stage's key chains into all later stages, so those are redone too).
PIPELINE_VERSION = "2"
# Per stage, bumped when that stage's results change for the same settings, so that runs made
# before resume from the stage before it.
STAGE_VERSIONS = {"fragments": 6, "registration": 11, "optimization": 2, "refinement": 4,
                  "frames": 6}

class _Run:
    """State shared by the stages of one `reconstruct` call."""

    def __init__(self, source: RGBDSequence | FragmentSet, out: Path,
                 config: ReconstructionConfig, progress: bool):
        self.source, self.out, self.config, self.progress = source, out, config, progress
        self.state = RunState(out)
        self.cache = PairCache(out / PAIR_CACHE)
        self.report: dict[str, Any] = {"stages": {}}
        self.key = stage_key(PIPELINE_VERSION, config, (), _input_fingerprint(source))
        self._clouds: list[o3d.geometry.PointCloud] | None = None

    def bar(self, description: str, total: int) -> tqdm:
        return tqdm(total=total, desc=description, unit="step", disable=not self.progress,
                    leave=False)

    def stage(self, name: str, outputs: list[str | Path],
              work: Callable[[], dict[str, Any]]) -> None:
        """Run `work` unless stage `name` is already done with the same key; record it."""
        self.key = stage_key(self.key, self.config, STAGE_SETTINGS[name],
                             STAGE_VERSIONS.get(name))
        paths = [self.out / p for p in outputs]
        stored = self.state.done(name, self.key, paths)
        if stored is not None:
            self.report["stages"][name] = {**stored, "resumed": True}
            return
        start = time.perf_counter()
        result = work()
        result["seconds"] = round(time.perf_counter() - start, 3)
        self.state.mark(name, self.key, result)
        self.report["stages"][name] = {**result, "resumed": False}
        write_json_atomic(self.out / REPORT, self.report)

    @property
    def fragment_paths(self) -> list[Path]:
        if isinstance(self.source, FragmentSet):
            return list(self.source.files)
        n = len(fragment_frame_ranges(len(self.source),
                                      self.config.fragments.n_frames_per_fragment))
        return [self.out / FRAGMENT_POINT_CLOUD.format(i) for i in range(n)]

    @property
    def clouds(self) -> list[o3d.geometry.PointCloud]:
        if self._clouds is None:
            self._clouds = (list(self.source.clouds) if isinstance(self.source, FragmentSet)
                            else [read_fragment(p) for p in self.fragment_paths])
        return self._clouds

    @property
    def graph_nodes(self) -> list[int]:
        """Fragment index of each global pose-graph node (set by the registration stage)."""
        return self.report["stages"]["registration"]["fragments_in_graph"]


def _input_fingerprint(source: RGBDSequence | FragmentSet) -> dict[str, Any]:
    if isinstance(source, FragmentSet):
        return {"fragments": [digest_of(p) for p in source.files]}
    return {"frames": [[p.name, p.stat().st_size] for p in source.color_files + source.depth_files],
            "intrinsic": np.asarray(source.intrinsic.intrinsic_matrix).tolist(),
            "size": [source.intrinsic.width, source.intrinsic.height]}


def make_fragments(run: _Run) -> dict[str, Any]:
    """Stage "fragments": one fragment per `n_frames_per_fragment` frames, each resumable on
    its own."""
    sequence, config = run.source, run.config
    ranges = fragment_frame_ranges(len(sequence), config.fragments.n_frames_per_fragment)
    stats: dict[int, dict[str, Any]] = {}
    pending = []
    with run.bar("fragments", len(sequence)) as bar:
        for fragment_id, frames in enumerate(ranges):
            key = stage_key(run.key, config, (), [frames.start, frames.stop])
            outputs = [run.out / FRAGMENT_POINT_CLOUD.format(fragment_id),
                       run.out / FRAGMENT_POSE_GRAPH_OPTIMIZED.format(fragment_id)]
            done = run.state.done(f"fragment_{fragment_id:03d}", key, outputs)
            if done is None:
                pending.append((fragment_id, frames, key))
            else:
                stats[fragment_id] = done
                bar.update(len(frames))
        workers = worker_count(len(pending)) if config.fragments.python_multi_threading else 1

        def finish(fragment_id: int, key: str, done: dict[str, Any]) -> None:
            run.state.mark(f"fragment_{fragment_id:03d}", key, done)
            stats[fragment_id] = done
        if workers == 1:
            for fragment_id, frames, key in pending:
                finish(fragment_id, key, make_fragment(sequence, fragment_id, frames, config,
                                                       run.out, lambda: bar.update()))
        else:
            with process_pool(workers) as pool:
                futures = {pool.submit(_make_fragment_in_worker, sequence, fragment_id, frames,
                                       config, run.out): (fragment_id, frames, key)
                           for fragment_id, frames, key in pending}
                for future in as_completed(futures):
                    fragment_id, frames, key = futures[future]
                    finish(fragment_id, key, future.result())
                    bar.update(len(frames))
    stats = [stats[i] for i in range(len(ranges))]
    without_depth = [frame for s in stats for frame in s["frames_without_depth"]]
    warn_frames_without_depth(sequence, without_depth)
    return {"fragments": len(ranges), "frames": len(sequence), "workers": workers,
            "odometry_failures": sum(s["odometry_failures"] for s in stats),
            "frames_without_depth": len(without_depth),
            "odometry_replaced_by_icp": sum(s["odometry_replaced_by_icp"] for s in stats),
            "odometry_icp_overruled_by_colour": sum(s["odometry_icp_overruled_by_colour"]
                                                    for s in stats),
            "odometry_degenerate": sum(s["odometry_degenerate"] for s in stats),
            "keyframe_loop_closures_weak": sum(s["keyframe_loop_closures_weak"] for s in stats),
            "keyframe_loop_closures": sum(s["keyframe_loop_closures"] for s in stats),
            "keyframe_loop_closures_kept": sum(s["keyframe_loop_closures_kept"] for s in stats),
            "fragment_points": [s["points"] for s in stats]}


def _make_fragment_in_worker(*args: Any) -> dict[str, Any]:
    """`make_fragment` in a worker process, with `reconstruct`'s Open3D verbosity."""
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        return make_fragment(*args)


def _odometry_between_fragments(run: _Run) -> Callable[[int], np.ndarray]:
    """Initial guess s -> s+1: `boundary_odometry` from fragment s's last frame to s+1's
    first frame."""
    ranges = fragment_frame_ranges(len(run.source), run.config.fragments.n_frames_per_fragment)
    rgbd_odometry = CheckedOdometry(run.source, run.config)

    def init(s: int) -> np.ndarray:
        fragment_graph = read_pose_graph(run.out / FRAGMENT_POSE_GRAPH_OPTIMIZED.format(s))
        success, last_to_next, _ = boundary_odometry(rgbd_odometry, fragment_graph,
                                                     ranges[s][-1], ranges[s + 1][0],
                                                     run.config)
        step = last_to_next if success else np.identity(4)
        return step @ np.linalg.inv(fragment_graph.nodes[-1].pose)
    return init


def register(run: _Run) -> dict[str, Any]:
    """Stage "registration": the global pose graph from odometry edges and accepted loop
    closures."""
    n = len(run.fragment_paths)
    odometry_init = _odometry_between_fragments(run) if isinstance(run.source,
                                                                   RGBDSequence) else None
    with run.bar("registration", n * (n - 1) // 2) as bar:
        pose_graph, edges, nodes = register_fragments(run.fragment_paths, run.clouds,
                                                      run.config, run.cache, odometry_init,
                                                      lambda: bar.update())
    write_pose_graph(run.out / GLOBAL_POSE_GRAPH, pose_graph)
    loops = [e for e in edges if e["kind"] != "odometry"]
    unconfirmed = {} if odometry_init is not None else {
        i: pairs for i, pairs in unconfirmed_fragments(n, edges).items() if i in nodes}
    return {"backend": run.config.registration.global_registration, "pairs": len(edges),
            "fragments_in_graph": nodes,
            "fragments_not_placed": [{"fragment": str(run.fragment_paths[i]), "reason": reason}
                                     for i, reason in not_placed_reasons(n, nodes,
                                                                         edges).items()],
            "fragments_unconfirmed": [{"fragment": str(run.fragment_paths[i]),
                                       "edges": [f"{s}-{t}" for s, t in pairs]}
                                      for i, pairs in unconfirmed.items()],
            "odometry_edges": len(edges) - len(loops),
            "loop_closure_candidates": len(loops),
            "loop_closures_kept": sum(e["kept"] for e in loops),
            "loop_closures_rejected": sum(not e["kept"] for e in loops),
            "edges": [{"source": e["source"], "target": e["target"], "kind": e["kind"],
                       "kept": e["kept"], "reason": e["reason"],
                       "contradicted": bool(e.get("contradicted")),
                       "transformation": np.asarray(e["transformation"]).round(6).tolist(),
                       "overlap": e.get("overlap"), "fitness": e.get("fitness"),
                       "inlier_rmse": e.get("inlier_rmse"),
                       "weakest_direction": e.get("weakest_direction"),
                       **{name: e.get(name) for name in GEOTRANSFORMER_CONFIDENCE if name in e},
                       **({"second_opinion": e["second_opinion"]} if "second_opinion" in e else {}),
                       "seconds": e.get("seconds")}
                      for e in edges]}


def optimize_global_pose_graph(graph: o3d.pipelines.registration.PoseGraph,
                               config: ReconstructionConfig, fragment_folder: bool = False
                               ) -> o3d.pipelines.registration.PoseGraph:
    """A global (fragment-level) pose graph optimised with the "optimization" settings (the
    "refinement" stage's optimisations use them too). A fragment folder's fragments lie in
    arbitrary frames, metres and any angle apart, so its optimiser weighs the information in
    Open3D's residual convention (`reexpress_information`), which makes the result
    independent of those frames; an RGB-D sequence's fragments start at nearby cameras, and
    keep Open3D's reconstruction system's weighing (docs/design.md, "Information in the pose
    graph's convention")."""
    return optimize_pose_graph(graph, 1.4 * config.registration.voxel_size,
                               config.optimization.preference_loop_closure_registration,
                               config.optimization.edge_prune_threshold,
                               reexpress_information=fragment_folder)


def _optimize(run: _Run, source: str, target: str) -> dict[str, Any]:
    """The pose graph in file `source`, optimised into file `target`; its counts."""
    return _optimize_graph(run, read_pose_graph(run.out / source), target)[0]


def _optimize_graph(run: _Run, graph: o3d.pipelines.registration.PoseGraph, target: str
                    ) -> tuple[dict[str, Any], o3d.pipelines.registration.PoseGraph]:
    """`graph` optimised and written to `target`: the counts (edges in and out, loop
    closures pruned) and the optimised graph."""
    optimized = optimize_global_pose_graph(graph, run.config,
                                           isinstance(run.source, FragmentSet))
    write_pose_graph(run.out / target, optimized)
    return ({"edges_in": len(graph.edges), "edges_out": len(optimized.edges),
             "loop_closures_pruned": count_loop_closures(graph) - count_loop_closures(optimized)},
            optimized)


def refine(run: _Run) -> dict[str, Any]:
    """Stage "refinement": multi-scale ICP per kept edge (and per discovered loop closure, when
    configured), then the second optimisation."""
    optimized = read_pose_graph(run.out / GLOBAL_POSE_GRAPH_OPTIMIZED)
    clouds = [run.clouds[i] for i in run.graph_nodes]
    discovered = (discover_loop_closures(clouds, optimized, run.config)
                  if run.config.refinement.discover_loop_closures else [])
    refined, diverged, optimization, optimized = _refine_and_optimize(
        run, optimized, clouds, discovered, "refinement",
        from_edges=isinstance(run.source, FragmentSet))
    summary = {"edges_refined": len(refined.edges), "icp_kept_initial": diverged,
               "loop_closures_discovered": _fragment_pairs(run, discovered)}
    if isinstance(run.source, FragmentSet):
        summary["edges_off_placement"] = _drop_edges_off_placement(run, refined, optimized,
                                                                   clouds)
        if summary["edges_off_placement"]:
            optimization, optimized = _optimize_graph(run, refined, REFINED_POSE_GRAPH_OPTIMIZED)
        if run.config.refinement.refine_from_placement:
            optimization, summary["from_placement"] = _refine_from_placement(run, optimized,
                                                                             clouds)
    return {**summary, **optimization}


def _refine_and_optimize(run: _Run, placed: o3d.pipelines.registration.PoseGraph,
                         clouds: Sequence[o3d.geometry.PointCloud],
                         added: Sequence[tuple[int, int]], description: str,
                         from_edges: bool = False
                         ) -> tuple[o3d.pipelines.registration.PoseGraph, int, dict[str, Any],
                                    o3d.pipelines.registration.PoseGraph]:
    """`refine_pose_graph` of `placed` and the `added` pairs under a progress bar, written
    as the refined graph and optimised: the refined graph, how many edges kept their start,
    the optimisation's counts and the optimised graph."""
    with run.bar(description, len(placed.edges) + len(added)) as bar:
        refined, diverged = refine_pose_graph([run.fragment_paths[i] for i in run.graph_nodes],
                                              clouds, placed, run.config, run.cache, added,
                                              lambda: bar.update(), from_edges=from_edges)
    write_pose_graph(run.out / REFINED_POSE_GRAPH, refined)
    optimization, optimized = _optimize_graph(run, refined, REFINED_POSE_GRAPH_OPTIMIZED)
    return refined, diverged, optimization, optimized


def _fragment_pairs(run: _Run, pairs: Sequence[tuple[int, int]]) -> list[list[int]]:
    """Graph-node pairs as the fragment numbers the report uses."""
    return [[run.graph_nodes[s], run.graph_nodes[t]] for s, t in pairs]


def _refine_from_placement(run: _Run, placed: o3d.pipelines.registration.PoseGraph,
                           clouds: Sequence[o3d.geometry.PointCloud]
                           ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Fragment folders' last pass (`refine_from_placement`): each edge of the refined
    placement `placed`, and each pair that overlaps under its poses (added as uncertain
    edges), registered by ICP from those poses; written as the refined graph and optimised.
    Returns the optimisation's counts and the pass's own (edges refined, pairs added, ICP
    kept its start)."""
    added = discover_loop_closures(clouds, placed, run.config)
    refined, diverged, optimization, _ = _refine_and_optimize(
        run, placed, clouds, added, "refinement from the placement")
    return optimization, {"edges_refined": len(refined.edges),
                          "pairs_added": _fragment_pairs(run, added),
                          "icp_kept_initial": diverged}


def _drop_edges_off_placement(run: _Run, refined: o3d.pipelines.registration.PoseGraph,
                              optimized: o3d.pipelines.registration.PoseGraph,
                              clouds: Sequence[o3d.geometry.PointCloud]
                              ) -> list[dict[str, Any]]:
    """Fragment folders: refined edges that the placement `optimized` (the optimisation of
    `refined`) contradicts and that the other edges can spare
    (`consistency.edges_off_placement`) leave `refined`, which is written again for the
    caller to optimise again. Returns them (fragment numbers, metres off)."""
    edges = [(e.source_node_id, e.target_node_id, np.asarray(e.transformation))
             for e in optimized.edges]
    off = edges_off_placement(edges, [np.asarray(n.pose) for n in optimized.nodes],
                              [np.asarray(c.get_center()) for c in clouds])
    if not off:
        return []
    dropped = {(edges[k][0], edges[k][1]) for k, _ in off}
    kept = [e for e in refined.edges if (e.source_node_id, e.target_node_id) not in dropped]
    refined.edges.clear()
    refined.edges.extend(kept)
    write_pose_graph(run.out / REFINED_POSE_GRAPH, refined)
    return [{"source": run.graph_nodes[edges[k][0]], "target": run.graph_nodes[edges[k][1]],
             "metres_off": error} for k, error in off]


def _frame_level(run: _Run) -> bool:
    """Whether the frames stage runs: RGB-D input, and enabled."""
    return isinstance(run.source, RGBDSequence) and run.config.frames.frame_level_optimization


def run_frame_pose_graph(out: Path, sequence: RGBDSequence, config: ReconstructionConfig,
                         nodes: Sequence[int], final: o3d.pipelines.registration.PoseGraph,
                         clouds: Sequence[o3d.geometry.PointCloud]
                         ) -> tuple[FrameLevelSolution, list[o3d.pipelines.registration.PoseGraph]]:
    """The "frames" stage for run folder `out`: from the final fragment-level graph `final`, whose
    nodes are fragments `nodes` (point clouds `clouds`, in node order), and those fragments'
    stored optimised graphs. Also returns the fragment graphs."""
    inner = [read_pose_graph(out / FRAGMENT_POSE_GRAPH_OPTIMIZED.format(i)) for i in nodes]
    ranges = fragment_frame_ranges(len(sequence), config.fragments.n_frames_per_fragment)
    return solve_frame_pose_graph(inner, final, clouds, sequence, [ranges[i] for i in nodes],
                                  config), inner


def optimize_frames(run: _Run) -> dict[str, Any]:
    """Stage "frames": the frame-level pose graph from the final fragment-level graph, optimised."""
    final = read_pose_graph(run.out / REFINED_POSE_GRAPH_OPTIMIZED)
    solution, inner = run_frame_pose_graph(run.out, run.source, run.config, run.graph_nodes,
                                           final, [run.clouds[i] for i in run.graph_nodes])
    graph, optimized = solution.graph, solution.optimized
    write_pose_graph(run.out / FRAME_POSE_GRAPH, graph)
    write_pose_graph(run.out / FRAME_POSE_GRAPH_OPTIMIZED, optimized)
    shift = [np.linalg.norm(np.asarray(a.pose)[:3, 3] - np.asarray(b.pose)[:3, 3])
             for a, b in zip(graph.nodes, optimized.nodes)]
    checked = {pair.edge for pair in solution.frame_pairs}
    return {"frames": len(graph.nodes), "edges": len(graph.edges),
            "odometry_between_fragments": len(graph.edges) - len(final.edges) + len(checked)
            - len(solution.frame_pairs) - sum(len(g.edges) for g in inner),
            "anchors": [[run.graph_nodes[edge.source_node_id], a,
                         run.graph_nodes[edge.target_node_id], b]
                        for edge, (a, b) in zip(final.edges, solution.anchors)],
            "fragment_edges_checked_by_frame_pairs": len(checked),
            "frame_pairs": solution.verdicts,
            "frame_shift_m": {"max": round(float(max(shift)), 6),
                              "rms": round(float(np.sqrt(np.mean(np.square(shift)))), 6)}}


def integrate(run: _Run) -> dict[str, Any]:
    """Stage "scene": the scene from the final frame poses (fragment poses for fragment input)."""
    final = read_pose_graph(run.out / REFINED_POSE_GRAPH_OPTIMIZED)
    fragment_world = [np.asarray(node.pose) for node in final.nodes]
    if isinstance(run.source, FragmentSet):
        return merge_fragments([run.clouds[i] for i in run.graph_nodes], fragment_world,
                               run.graph_nodes, run.config, run.out)
    if _frame_level(run):
        poses = [np.asarray(node.pose)
                 for node in read_pose_graph(run.out / FRAME_POSE_GRAPH_OPTIMIZED).nodes]
    else:
        poses = compose_frame_poses(fragment_world, [fragment_poses(run.out, i)
                                                     for i in range(len(fragment_world))])
    with run.bar("scene", len(poses)) as bar:
        return integrate_scene(run.source, poses, run.config, run.out, lambda: bar.update())


def preview(run: _Run) -> dict[str, Any]:
    """Stage "preview": scene/preview.png; a machine that cannot render loses only the picture."""
    reason = write_preview(run.out / SCENE_MESH, run.out / SCENE_PREVIEW)
    if reason is not None:
        warnings.warn(f"{SCENE_PREVIEW} not written: {reason}", stacklevel=2)
        return {"written": False, "reason": reason}
    return {"written": True}


def reconstruct(input: str | Path, out: str | Path,
                config: ReconstructionConfig | Mapping[str, Any] | str | Path | None = None,
                progress: bool = False) -> dict[str, Any]:
    """Reconstruct INPUT (RGB-D folder or fragment folder) into OUT; return the report.

    `config` is a `ReconstructionConfig`, a dict of Open3D reconstruction-system keys, a JSON
    file of them, or None for the defaults. Rerunning with the same arguments after an
    interruption resumes where it stopped.
    """
    if isinstance(config, ReconstructionConfig):
        raw, settings = config.to_open3d(), config
    else:
        raw = read_config_file(config) if isinstance(config, (str, Path)) else dict(config or {})
        settings = ReconstructionConfig.from_open3d(raw)
    out = Path(out)
    check_out_folder(out)
    source = discover_input(input, settings)
    depth_max_auto = None                  # fragment folders read no depth
    if isinstance(source, RGBDSequence):   # the stage keys and the report hold the metres used
        depth_max_auto = settings.input.depth_max == "auto"
        settings = settings.replace(depth_max=source.depth_max)
    check_backend(settings.registration.global_registration, settings)
    if settings.registration.second_opinion != "none":
        check_backend(settings.registration.second_opinion, settings)
    run = _Run(source, out, settings, progress)
    stale = remove_stale_temporaries(out) if out.is_dir() else 0
    run.state.claim()
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        if isinstance(source, RGBDSequence):
            run.stage("fragments", run.fragment_paths, lambda: make_fragments(run))
        run.stage("registration", [GLOBAL_POSE_GRAPH], lambda: register(run))
        run.stage("optimization", [GLOBAL_POSE_GRAPH_OPTIMIZED],
                  lambda: _optimize(run, GLOBAL_POSE_GRAPH, GLOBAL_POSE_GRAPH_OPTIMIZED))
        run.stage("refinement", [REFINED_POSE_GRAPH_OPTIMIZED], lambda: refine(run))
        if _frame_level(run):
            run.stage("frames", [FRAME_POSE_GRAPH_OPTIMIZED], lambda: optimize_frames(run))
        run.stage("scene", [SCENE_MESH, SCENE_POINTS, SCENE_GLB, TRAJECTORY_LOG,
                            TRAJECTORY_TUM], lambda: integrate(run))
        if settings.output.render_preview:
            run.stage("preview", [SCENE_PREVIEW], lambda: preview(run))
    run.report.update({
        "input": str(Path(input)), "input_kind": "rgbd" if isinstance(source, RGBDSequence)
        else "fragments", "config": settings.to_open3d(), "depth_max_auto": depth_max_auto,
        "ignored_config_keys": unused_open3d_keys(raw),
        "intrinsic": getattr(source, "intrinsic_source", None),
        "stale_temporary_files_removed": stale,
        "frame_level_optimization_used": _frame_level(run),
        "outputs": {"mesh": SCENE_MESH, "points": SCENE_POINTS, "glb": SCENE_GLB,
                    "preview": SCENE_PREVIEW if settings.output.render_preview else None,
                    "trajectory_log": TRAJECTORY_LOG,
                    "trajectory_tum": TRAJECTORY_TUM,
                    "pose_graphs": [GLOBAL_POSE_GRAPH, GLOBAL_POSE_GRAPH_OPTIMIZED,
                                    REFINED_POSE_GRAPH, REFINED_POSE_GRAPH_OPTIMIZED]
                    + ([FRAME_POSE_GRAPH, FRAME_POSE_GRAPH_OPTIMIZED]
                       if "frames" in run.report["stages"] else [])}})
    write_json_atomic(out / REPORT, run.report)
    return run.report
