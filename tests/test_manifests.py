"""Our state_dict layout equals the released checkpoints' manifests, and they load strictly."""
from __future__ import annotations

import pytest
import torch

from conftest import require_shared
from o3d_geotr.config import get_config
from o3d_geotr.model import GeoTransformer


def read_manifest(config: str) -> dict[str, tuple[int, ...]]:
    path = require_shared("reference", f"state_dict_{config}.tsv")
    rows = {}
    for line in path.read_text().splitlines():
        name, shape, _ = line.split("\t")
        rows[name] = tuple(int(x) for x in shape.strip("()").split(",") if x.strip())
    return rows


@pytest.mark.parametrize("config", ["3dmatch", "kitti", "modelnet"])
def test_state_dict_keys_and_shapes_equal_manifest(config):
    ours = {k: tuple(v.shape) for k, v in GeoTransformer(get_config(config)).state_dict().items()}
    assert ours == read_manifest(config)


@pytest.mark.parametrize("config", ["3dmatch", "kitti", "modelnet"])
def test_released_layout_loads_strictly(golden_state_dict, config):
    import o3d_geotr
    weights = golden_state_dict(config)
    registration = o3d_geotr.load_model(weights, config=config)
    loaded = registration.model.state_dict()
    for key, value in weights.items():
        assert torch.equal(loaded[key], torch.from_numpy(value)), key


def test_checkpoint_file_with_model_key_loads(tmp_path, golden_state_dict):
    import o3d_geotr
    path = tmp_path / "geotransformer-3dmatch.pth.tar"
    weights = {k: torch.from_numpy(v) for k, v in golden_state_dict("3dmatch").items()}
    torch.save({"model": weights, "epoch": 40, "iteration": 1234}, path)
    registration = o3d_geotr.load_model(str(path), config="3dmatch")
    assert torch.equal(registration.model.state_dict()["optimal_transport.alpha"], weights["optimal_transport.alpha"])


def test_lite_variant_shares_one_geometric_projection():
    standard = GeoTransformer(get_config("3dmatch")).state_dict()
    lite = GeoTransformer(get_config("3dmatch-lite")).state_dict()
    assert set(lite) - set(standard) == {"transformer.embedding.proj_r.weight", "transformer.embedding.proj_r.bias"}
    assert {k for k in set(standard) - set(lite)} == {
        f"transformer.transformer.layers.{i}.attention.attention.proj_p.{p}"
        for i in (0, 2, 4) for p in ("weight", "bias")}
