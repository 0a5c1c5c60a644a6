"""Training ground truth and losses equal the reference's on the golden 3DMatch pairs.

The model runs on the reference-ordered pyramid (see test_golden.py), so superpoint indices
are the reference's. Golden losses are the reference's eval-mode values (fine loss over the
256 predicted patch pairs, labels from the true transform).
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import GOLDEN
from test_golden import PAIRS, reference_order_pyramid
from pipelines.training.metrics import pair_metrics
from pipelines.training.objective import inference_losses
from pipelines.training.targets import node_correspondences

LOSS_RTOL = 1e-4


@pytest.fixture(scope="module")
def evaluated(golden_model, golden_vectors):
    """Per pair: (golden vectors, model output, gt node correspondences, transform)."""
    cache = {}

    def get(name: str):
        if name not in cache:
            g = golden_vectors(name)
            model = golden_model.model
            pyramid = reference_order_pyramid(g, "golden" if name == "crop" else "oracle")
            transform = torch.from_numpy(g["gt_transform"])
            with torch.no_grad():
                out = model(pyramid)
                # The fine stage on the golden superpoint pairs (the top-256 may swap near ties).
                out.update(model.match_points(out, torch.from_numpy(g["ref_node_corr_indices"]),
                                              torch.from_numpy(g["src_node_corr_indices"]),
                                              torch.from_numpy(g["node_corr_scores"])))
                out["ref_node_corr_indices"] = torch.from_numpy(g["ref_node_corr_indices"])
                out["src_node_corr_indices"] = torch.from_numpy(g["src_node_corr_indices"])
            corr = node_correspondences(out["ref"], out["src"], transform, model.cfg.matching_radius)
            cache[name] = g, out, corr, transform
        return cache[name]
    return get


@pytest.mark.parametrize("name", PAIRS)
def test_gt_node_correspondences_equal_reference(evaluated, name):
    g, _, (indices, overlaps), _ = evaluated(name)
    np.testing.assert_array_equal(indices.numpy(), g["gt_node_corr_indices"])
    np.testing.assert_allclose(overlaps.numpy(), g["gt_node_corr_overlaps"], rtol=1e-6)


@pytest.mark.parametrize("name", PAIRS)
def test_losses_equal_reference(evaluated, name):
    g, out, corr, transform = evaluated(name)
    losses = inference_losses(out, transform, corr)
    for key, value in (("coarse", losses.coarse), ("fine", losses.fine), ("total", losses.total)):
        assert float(value) == pytest.approx(float(g[f"loss_{key}"]), rel=LOSS_RTOL), key


@pytest.mark.parametrize("name", PAIRS)
def test_metrics_equal_reference_evaluator(evaluated, name):
    g, out, corr, transform = evaluated(name)
    official = json.loads((GOLDEN / f"golden_3dmatch_{name}.json").read_text())["official_evaluator"]
    ours = pair_metrics(out, transform, corr, torch.from_numpy(g["src_points"]))
    for key in ("PIR", "IR", "RMSE", "RR", "RRE", "RTE"):
        assert ours[key] == pytest.approx(official[key], rel=1e-3, abs=1e-5), key
