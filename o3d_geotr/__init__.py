"""o3d_geotr: GeoTransformer learned point cloud registration as an Open3D-style plugin.

    import o3d_geotr
    result = o3d_geotr.registration_geotransformer(source, target)   # RegistrationResult

The registration API (`o3d_geotr.api`, which needs Open3D) loads when one of its names is
first used, so the model and its training also import where Open3D is not installed (an
accelerator image).

MKL's matrix products split their sums across threads differently on some CPUs (AVX-512), so
the same pair gave answers 1e-7 apart at one and two threads; MKL's strict conditional
numerical reproducibility (`MKL_CBWR`, set here unless the caller set it) makes them
bit-identical at no measured cost (`tests/test_budgets.py`). MKL reads it at its first
product: importing torch before o3d_geotr is fine, running torch products before it is not.
"""
import os

os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")

from .config import CONFIGS, GeoTransformerConfig, get_config  # noqa: E402

_API_NAMES = ("Correspondences", "GeoTransformerRegistration", "evaluate", "get_information_matrix",
              "load_model", "registration_geotransformer")

__all__ = ["CONFIGS", "GeoTransformerConfig", "get_config", *_API_NAMES]
__version__ = "0.1.0"


def __getattr__(name: str):
    if name in _API_NAMES:
        from . import api
        return getattr(api, name)
    raise AttributeError(f"module 'o3d_geotr' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API_NAMES))
