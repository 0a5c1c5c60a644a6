"""o3d_geotr: GeoTransformer learned point cloud registration as an Open3D-style plugin.

    import o3d_geotr
    result = o3d_geotr.registration_geotransformer(source, target)   # RegistrationResult
"""
from .api import (Correspondences, GeoTransformerRegistration, evaluate, get_information_matrix,
                  load_model, registration_geotransformer)
from .config import CONFIGS, GeoTransformerConfig, get_config

__all__ = ["CONFIGS", "Correspondences", "GeoTransformerConfig", "GeoTransformerRegistration",
           "evaluate", "get_config", "get_information_matrix", "load_model",
           "registration_geotransformer"]
__version__ = "0.1.0"
