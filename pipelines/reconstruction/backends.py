"""Global registration back-ends for loop closures: `geotransformer`, `fpfh-ransac`, `fgr`,
`kiss-matcher` (an optional extra).

The classical back-ends are `o3d_geotr.baselines` (Open3D tutorial settings, seeded); the
learned one is `o3d_geotr.registration_geotransformer`. All return an Open3D
`RegistrationResult` mapping source into target; `register_global_with_confidence` adds what
the back-end itself says of its answer (GeoTransformer: LGR's inliers and the answer's
ambiguity; the classical back-ends report nothing beyond the result's fitness).
"""
from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import open3d as o3d

from o3d_geotr import baselines
from o3d_geotr.api import DEFAULT_WEIGHTS

from .config import ReconstructionConfig
from .pair_cache import digest_of

RegistrationResult = o3d.pipelines.registration.RegistrationResult
#: What the GeoTransformer back-end reports of its own answer (`o3d_geotr.Correspondences`).
GEOTRANSFORMER_CONFIDENCE = ("lgr_inliers", "lgr_inlier_score", "ambiguity")


def backend_settings(backend: str, config: ReconstructionConfig) -> dict[str, Any]:
    """The settings that determine a back-end's answer (part of the pair-cache key); for
    GeoTransformer the weight file's digest too, so updated weights or inference settings
    (a new package version, a re-export) are never answered from the cache."""
    if backend == "fpfh-ransac":
        return {"voxel_size": config.registration.voxel_size, "seed": config.registration.seed,
                "max_iteration": config.registration.ransac_max_iteration,
                "confidence": config.registration.ransac_confidence}
    if backend == "fgr":
        return {"voxel_size": config.registration.voxel_size, "seed": config.registration.seed}
    if backend == "kiss-matcher":
        return {"voxel_size": config.registration.voxel_size}
    weights = config.registration.geotransformer_weights
    settings = {"weights": weights, "seed": config.registration.seed,
                "weights_digest": digest_of(Path(weights) if weights else DEFAULT_WEIGHTS),
                "reports": list(GEOTRANSFORMER_CONFIDENCE)}
    orientations = config.registration.geotransformer_orientations
    # One pass (the default) keys pairs as before the setting existed: their answers stand.
    return settings if orientations == 1 else {**settings, "orientations": orientations}


@functools.lru_cache(maxsize=2)
def geotransformer_model(weights: str) -> Any:
    """Load GeoTransformer weights once per process ("" -> the package's bundled weights)."""
    import o3d_geotr
    return o3d_geotr.load_model(weights or None, config="3dmatch", device="cpu")


def check_backend(backend: str, config: ReconstructionConfig) -> None:
    """Fail early (before hours of fragment making) if the back-end cannot run."""
    if backend == "kiss-matcher":
        try:
            import kiss_matcher  # noqa: F401
        except ImportError:
            raise ValueError("kiss-matcher (as --backend or second_opinion) needs the KISS-Matcher "
                             "package: pip install kiss-matcher (or pip install "
                             "'o3d_geotr[kiss]')") from None
    if backend == "geotransformer":
        try:
            geotransformer_model(config.registration.geotransformer_weights)
        except AttributeError:
            raise ValueError("this o3d_geotr has no GeoTransformer API (load_model); use "
                             "--backend fpfh-ransac or fgr") from None
        except ValueError as error:
            raise ValueError(f"{error} (here: --weights PATH, or --backend fpfh-ransac / "
                             "fgr)") from None


def register_global(backend: str, source: o3d.geometry.PointCloud,
                    target: o3d.geometry.PointCloud,
                    config: ReconstructionConfig) -> RegistrationResult:
    """Register `source` onto `target` without an initial guess using `backend`."""
    return register_global_with_confidence(backend, source, target, config)[0]


def register_global_with_confidence(backend: str, source: o3d.geometry.PointCloud,
                                    target: o3d.geometry.PointCloud, config: ReconstructionConfig
                                    ) -> tuple[RegistrationResult, dict[str, Any]]:
    """`register_global`'s result and the back-end's own confidence in it: for GeoTransformer
    `GEOTRANSFORMER_CONFIDENCE` (ambiguity None where its LGR runs without the verification),
    for the classical back-ends nothing (an empty dict)."""
    if backend == "fpfh-ransac":
        return baselines.registration_fpfh_ransac(
            source, target, voxel_size=config.registration.voxel_size,
            max_iteration=config.registration.ransac_max_iteration,
            confidence=config.registration.ransac_confidence, seed=config.registration.seed), {}
    if backend == "fgr":
        return baselines.registration_fgr(source, target, voxel_size=config.registration.voxel_size,
                                          seed=config.registration.seed), {}
    if backend == "kiss-matcher":
        return baselines.registration_kiss_matcher(source, target,
                                                   voxel_size=config.registration.voxel_size), {}
    result, details = geotransformer_model(config.registration.geotransformer_weights).register_with_details(
        source, target, seed=config.registration.seed,
        orientations=config.registration.geotransformer_orientations)
    return result, {"lgr_inliers": details.counts["lgr_inliers"],
                    "lgr_inlier_score": details.counts["lgr_inlier_score"],
                    "ambiguity": None if details.ambiguity is None else round(details.ambiguity, 6)}
