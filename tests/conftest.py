"""Shared test fixtures: the read-only ../shared folder (paper, reference vectors, real data)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
GOLDEN = SHARED / "reference" / "golden"

torch.set_num_threads(2)


def require_shared(*parts: str) -> Path:
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} not available (../shared is not beside the repository)")
    return path


def blank_depth(path: Path) -> None:
    """Make depth image `path` all zero (a sensor dropout); copies of ../shared are read-only."""
    import open3d as o3d
    path.chmod(0o644)
    blank = np.zeros_like(np.asarray(o3d.io.read_image(str(path))))
    o3d.io.write_image(str(path), o3d.geometry.Image(blank))


@pytest.fixture(scope="session")
def golden_state_dict():
    """The reference's deterministic test weights for a config name."""
    require_shared("reference", "golden_weights.py")
    sys.path.insert(0, str(SHARED / "reference"))
    try:
        from golden_weights import golden_state_dict as make
    finally:
        sys.path.pop(0)
    cache: dict[str, dict] = {}

    def get(config: str = "3dmatch") -> dict:
        if config not in cache:
            cache[config] = make(config)
        return cache[config]
    return get


@pytest.fixture(scope="session")
def golden_vectors():
    cache: dict[str, dict] = {}

    def get(name: str) -> dict:
        if name not in cache:
            path = require_shared("reference", "golden", f"golden_3dmatch_{name}.npz")
            with np.load(path) as data:
                cache[name] = {k: data[k] for k in data.files}
        return cache[name]
    return get


@pytest.fixture(scope="session")
def golden_model(golden_state_dict):
    """GeoTransformerRegistration with the golden 3DMatch weights."""
    import o3d_geotr
    return o3d_geotr.load_model(golden_state_dict("3dmatch"), config="3dmatch")


@pytest.fixture(scope="session")
def demo_pair():
    folder = require_shared("data", "demo_pair")
    return (np.load(folder / "src.npy"), np.load(folder / "ref.npy"), np.load(folder / "gt.npy"))


@pytest.fixture
def without_bundled_weights(monkeypatch, tmp_path):
    """An install without the bundled weights: the default path points nowhere, and no model
    loaded earlier by another test (api's default, the back-ends' cache) stands in for them."""
    from o3d_geotr import api
    from pipelines.reconstruction.backends import geotransformer_model
    monkeypatch.setattr(api, "DEFAULT_WEIGHTS", tmp_path / "absent.pth")
    monkeypatch.setattr(api, "_DEFAULT", None)
    geotransformer_model.cache_clear()
    yield
    geotransformer_model.cache_clear()
