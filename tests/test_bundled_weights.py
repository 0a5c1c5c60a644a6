"""The weights shipped inside the package: the default of `load_model()` and of
`registration_geotransformer(model=None)`, small enough to ship, and they register the real
3DMatch demo pair."""
from __future__ import annotations

import numpy as np
import pytest

import o3d_geotr
from o3d_geotr import api
from pipelines.evaluation.pairs import transformation_rmse
from pipelines.evaluation.rotations import motions_about_centroid, rotated_pair_errors
from pipelines.io_formats import read_gt_info

from conftest import require_shared

MAX_SHIPPED_BYTES = 25 * 10 ** 6
MIN_ROTATED_REGISTERED = 6      # of 8 random rotations of the demo pair's source


def test_bundled_weights_ship_inside_the_package_and_load_by_default():
    assert api.DEFAULT_WEIGHTS.is_file()
    assert api.DEFAULT_WEIGHTS.stat().st_size <= MAX_SHIPPED_BYTES
    model = o3d_geotr.load_model()
    assert model.cfg.voxel_size == pytest.approx(0.05)
    assert model.cfg.lite and model.cfg.orientations == 1 and model.cfg.lgr.k == 5


def _demo_pair():
    folder = require_shared("data", "demo_pair")
    src, ref, gt = (np.load(folder / f) for f in ("src.npy", "ref.npy", "gt.npy"))
    info = read_gt_info(require_shared("data", "3dmatch_benchmark", "3DMatch", "7-scenes-redkitchen",
                                       "gt.info")).matrices[(0, 6)]
    return src, ref, gt, info


def test_bundled_model_registers_the_real_demo_pair_deterministically():
    src, ref, gt, info = _demo_pair()
    first = np.asarray(o3d_geotr.registration_geotransformer(src, ref).transformation)
    again = np.asarray(o3d_geotr.registration_geotransformer(src, ref).transformation)
    np.testing.assert_array_equal(first, again)
    assert transformation_rmse(first, gt, info) < 0.2


def test_bundled_model_registers_the_real_demo_pair_in_most_orientations():
    """The backbone is not rotation invariant: for sources in arbitrary orientations the
    orientation ensemble (`orientations=3`) must register the real pair under most random
    rotations of its source (7 of 8 here; one pass, the default, 5 of 8: MODEL_CARD.md)."""
    src, ref, gt, info = _demo_pair()
    model = o3d_geotr.load_model()
    errors = rotated_pair_errors(
        lambda s, r: np.asarray(o3d_geotr.registration_geotransformer(
            s, r, model=model, orientations=3).transformation),
        src, ref, gt, info, motions_about_centroid(src, 8, seed=0)[1:])
    assert (errors < 0.2).sum() >= MIN_ROTATED_REGISTERED, errors


def test_bundled_model_registers_most_real_validation_pairs():
    """The real 3DMatch validation pairs as given (bench/accuracy.py --real): the bundled
    one-pass model registers at least 11 of the 12 in the 3DMatch band (the weights bundled
    before registered 6)."""
    from pipelines.evaluation import stage_metrics
    model = o3d_geotr.load_model()
    pairs = stage_metrics.read_real_pairs(require_shared("data", "real_validation"))
    registered = [stage_metrics.motion_errors(
        np.asarray(o3d_geotr.registration_geotransformer(p.source, p.target, model=model).transformation),
        p.transformation, p.source)["RR"] for p in pairs if p.band == "3DMatch"]
    assert sum(registered) >= 11, registered
