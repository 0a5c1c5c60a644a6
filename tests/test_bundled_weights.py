"""The weights shipped inside the package: small, self-describing, the default of
`load_model()`, and they register the real 3DMatch demo pair (RMSE < 0.2 m, the benchmark's
success criterion)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import o3d_geotr
from conftest import require_shared
from o3d_geotr.api import DEFAULT_WEIGHTS
from pipelines.evaluation.pairs import transformation_rmse
from pipelines.io_formats import read_gt_info

MAX_BYTES = 25 * 1024 ** 2


@pytest.fixture(scope="module")
def bundled():
    return o3d_geotr.load_model()


def test_bundled_file_is_small_and_says_how_it_was_made():
    assert DEFAULT_WEIGHTS.is_file() and DEFAULT_WEIGHTS.stat().st_size <= MAX_BYTES
    saved = torch.load(DEFAULT_WEIGHTS, weights_only=True)
    assert set(saved) == {"model", "config", "neighbor_limits", "provenance"}
    assert saved["provenance"]["step"] > 0 and saved["provenance"]["last_validation"] is not None


def test_default_model_is_the_bundled_one(bundled):
    assert bundled.cfg.name == torch.load(DEFAULT_WEIGHTS, weights_only=True)["config"]["name"]
    assert bundled.input_voxel_size("auto") == bundled.cfg.voxel_size


def test_bundled_model_registers_the_real_demo_pair(bundled):
    folder = require_shared("data", "demo_pair")
    src, ref, gt = (np.load(folder / name) for name in ("src.npy", "ref.npy", "gt.npy"))
    info = read_gt_info(require_shared("data", "3dmatch_benchmark", "3DMatch", "7-scenes-redkitchen",
                                       "gt.info")).matrices[(0, 6)]
    result = o3d_geotr.registration_geotransformer(src, ref)
    assert transformation_rmse(np.asarray(result.transformation), gt, info) < 0.2
