"""Multiway reconstruction, synthetic data generation and evaluation for o3d_geotr."""
from .reconstruction import reconstruct

__all__ = ["reconstruct"]
