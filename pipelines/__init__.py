"""Multiway reconstruction, synthetic data generation and evaluation for o3d_geotr.

`reconstruct` (which needs Open3D) loads when first used, so training imports where Open3D
is not installed (an accelerator image)."""

__all__ = ["reconstruct"]


def __getattr__(name: str):
    if name == "reconstruct":
        from .reconstruction import reconstruct
        return reconstruct
    raise AttributeError(f"module 'pipelines' has no attribute {name!r}")
