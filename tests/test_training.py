"""Training: losses against brute force, targets, augmentation, data readers, the trainer
(loss goes down, both 3DMatch configs train, exact resume, stop signal, CLI).

Trainer tests run on two tiny generated synthetic scenes (160x120 px, 4 fragments each) with
clouds cut to a few thousand points, so that each step takes about a second.
"""
from __future__ import annotations

import dataclasses

import json
import math
import os
import pickle
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from scipy.spatial import cKDTree

from cli import main
from conftest import require_shared
from o3d_geotr import load_model
from o3d_geotr.config import get_config
from o3d_geotr.inputs import voxel_downsample
from pipelines.training.augmentation import AugmentConfig, augment_pair
from pipelines.training.averaging import WeightAverage
from pipelines.training.carry import carry_dataset
from pipelines.training.datasets import (PairDataset, PairRecord, fragment_folder_pairs, open_pairs,
                                         predator_pairs, read_points, select_overlap, split_scenes)
from pipelines.training.losses import (LossConfig, coarse_matching_loss, point_matching_labels,
                                       point_matching_loss)
from pipelines.training.run_config import TrainConfig, resolve_config
from pipelines.training.targets import sample_node_targets
from pipelines.training.trainer import Trainer
from pipelines.io_formats import read_gt_log
from pipelines.synthetic import SynthConfig, generate_dataset

TINY_SYNTH = SynthConfig(width=160, height=120, frames=60, frames_per_fragment=15)
TINY_AUGMENT = AugmentConfig(point_limit=1500)


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: on this shared 2-core machine two threads make the small training
    steps ~10x slower (each parallel region waits for a descheduled thread)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


# -- brute-force references ---------------------------------------------------------------
def brute_circle_loss(ref_feats, src_feats, overlaps, cfg: LossConfig) -> float:
    """The reference's weighted circle loss with plain loops over anchors."""
    f_ref, f_src = ref_feats.tolist(), src_feats.tolist()
    dist = [[math.sqrt(sum((a - b) ** 2 for a, b in zip(r, s))) for s in f_src] for r in f_ref]

    def side(anchors, others, d, o):
        values = []
        for i in range(anchors):
            pos = [j for j in range(others) if o(i, j) > cfg.positive_overlap]
            neg = [j for j in range(others) if o(i, j) == 0]
            if not pos or not neg:
                continue
            pos_terms = [cfg.log_scale * (d(i, j) - cfg.positive_margin)
                         * max(d(i, j) - cfg.positive_optimal, 0) * math.sqrt(o(i, j)) for j in pos]
            neg_terms = [cfg.log_scale * (cfg.negative_margin - d(i, j))
                         * max(cfg.negative_optimal - d(i, j), 0) for j in neg]
            # logsumexp over all others: masked entries contribute exp(0) each in the reference
            pos_terms += [0.0] * (others - len(pos))
            neg_terms += [0.0] * (others - len(neg))
            lse = math.log(sum(math.exp(t) for t in pos_terms)) + math.log(sum(math.exp(t) for t in neg_terms))
            values.append(math.log1p(math.exp(lse)) / cfg.log_scale)
        return sum(values) / len(values)

    n, m = len(f_ref), len(f_src)
    rows = side(n, m, lambda i, j: dist[i][j], lambda i, j: overlaps[i][j])
    cols = side(m, n, lambda i, j: dist[j][i], lambda i, j: overlaps[j][i])
    return (rows + cols) / 2


def _tiny_features(seed: int, n: int, m: int, dim: int = 4):
    g = torch.Generator().manual_seed(seed)
    ref = torch.nn.functional.normalize(torch.randn(n, dim, generator=g, dtype=torch.float64), dim=1)
    src = torch.nn.functional.normalize(torch.randn(m, dim, generator=g, dtype=torch.float64), dim=1)
    overlaps = torch.zeros(n, m, dtype=torch.float64)
    overlaps[0, 0], overlaps[1, 1], overlaps[1, 2], overlaps[2, 3] = 0.8, 0.3, 0.05, 0.5
    overlaps[3, 3] = 0.2
    return ref, src, overlaps


def test_circle_loss_equals_brute_force():
    cfg = LossConfig()
    for seed in range(3):
        ref, src, overlaps = _tiny_features(seed, 5, 6)
        indices = torch.nonzero(overlaps)
        loss = coarse_matching_loss(ref, src, indices, overlaps[overlaps > 0], cfg)
        assert float(loss) == pytest.approx(brute_circle_loss(ref, src, overlaps.tolist(), cfg), rel=1e-9)


def test_circle_loss_gradient_pulls_positives_together():
    ref, src, overlaps = _tiny_features(7, 5, 6, dim=8)
    ref_raw, src_raw = ref.clone().requires_grad_(), src.clone().requires_grad_()
    indices = torch.nonzero(overlaps)
    positives = overlaps > 0.1

    def positive_distances(a, b):
        d = torch.cdist(torch.nn.functional.normalize(a, dim=1), torch.nn.functional.normalize(b, dim=1))
        return d[positives]

    before = positive_distances(ref_raw, src_raw).detach()
    loss = coarse_matching_loss(torch.nn.functional.normalize(ref_raw, dim=1),
                                torch.nn.functional.normalize(src_raw, dim=1),
                                indices, overlaps[overlaps > 0])
    loss.backward()
    with torch.no_grad():
        after = positive_distances(ref_raw - 0.05 * ref_raw.grad, src_raw - 0.05 * src_raw.grad)
    assert bool((after < before).all()), (before, after)


def test_point_matching_loss_equals_brute_force():
    g = torch.Generator().manual_seed(3)
    batch, k, radius = 3, 5, 0.3
    ref_pts = torch.rand(batch, k, 3, generator=g, dtype=torch.float64)
    src_pts = ref_pts + 0.2 * torch.randn(batch, k, 3, generator=g, dtype=torch.float64)
    ref_masks = torch.rand(batch, k, generator=g) > 0.2
    src_masks = torch.rand(batch, k, generator=g) > 0.2
    transform = torch.eye(4, dtype=torch.float64)
    transform[:3, 3] = torch.tensor([0.01, -0.02, 0.0])
    scores = torch.log_softmax(torch.randn(batch, k + 1, k + 1, generator=g, dtype=torch.float64), -1)
    labels = point_matching_labels(ref_pts, src_pts - transform[:3, 3], ref_masks, src_masks,
                                   transform, radius)
    terms = []
    for b in range(batch):
        matched_rows, matched_cols = set(), set()
        for x in range(k):
            for y in range(k):
                if ref_masks[b, x] and src_masks[b, y] and \
                        float(torch.sum((ref_pts[b, x] - src_pts[b, y]) ** 2)) < radius ** 2:
                    terms.append(float(scores[b, x, y]))
                    matched_rows.add(x)
                    matched_cols.add(y)
        terms += [float(scores[b, x, k]) for x in range(k) if ref_masks[b, x] and x not in matched_rows]
        terms += [float(scores[b, k, y]) for y in range(k) if src_masks[b, y] and y not in matched_cols]
    assert float(point_matching_loss(scores, labels)) == pytest.approx(-sum(terms) / len(terms), rel=1e-9)


def test_target_sampler_threshold_limit_and_seed():
    indices = torch.stack([torch.arange(300), torch.arange(300) % 7], dim=1)
    overlaps = torch.linspace(0.0, 1.0, 300)
    ref, src, ov = sample_node_targets(indices, overlaps, np.random.default_rng(4), 128, 0.1)
    assert len(ref) == 128 and bool((ov > 0.1).all())
    again = sample_node_targets(indices, overlaps, np.random.default_rng(4), 128, 0.1)
    assert torch.equal(ref, again[0]) and torch.equal(src, again[1])
    few = sample_node_targets(indices[:40], overlaps[:40], np.random.default_rng(4), 128, 0.1)
    assert len(few[0]) == int((overlaps[:40] > 0.1).sum())


def test_augmentation_keeps_the_transform_exact():
    rng = np.random.default_rng(0)
    src = rng.random((500, 3))
    transform = np.eye(4)
    transform[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0] * np.sign(np.linalg.det(np.linalg.qr(rng.normal(size=(3, 3)))[0]))
    transform[:3, :3] *= np.sign(np.linalg.det(transform[:3, :3]))
    transform[:3, 3] = [0.3, -1.0, 2.0]
    ref = src @ transform[:3, :3].T + transform[:3, 3]
    for seed in range(4):   # both coin sides
        aug_ref, aug_src, aug_t = augment_pair(ref, src, transform, AugmentConfig(noise=0.0, point_limit=None),
                                               np.random.default_rng(seed))
        np.testing.assert_allclose(aug_src @ aug_t[:3, :3].T + aug_t[:3, 3], aug_ref, atol=1e-9)
        assert not np.allclose(aug_t, transform)
    noisy = augment_pair(ref, src, transform, AugmentConfig(point_limit=100), np.random.default_rng(1))
    assert len(noisy[0]) == len(noisy[1]) == 100
    for seed in range(8):   # bounded rotation: exact transform, and the turn stays within 20 degrees
        mild = augment_pair(ref, src, transform, AugmentConfig(noise=0.0, point_limit=None,
                                                               rotation_degrees=20.0),
                            np.random.default_rng(seed))
        np.testing.assert_allclose(mild[1] @ mild[2][:3, :3].T + mild[2][:3, 3], mild[0], atol=1e-9)
        turn = mild[2][:3, :3] @ transform[:3, :3].T if not np.allclose(mild[1], src) else \
            transform[:3, :3].T @ mild[2][:3, :3]
        assert np.degrees(np.arccos(np.clip((np.trace(turn) - 1) / 2, -1, 1))) <= 20.0 + 1e-6


def test_crop_and_scale_augmentation():
    """Scale jitter keeps the transform exact (a similarity folded into the translation);
    crops keep at least `crop_keep` of a cloud and only points it had."""
    rng = np.random.default_rng(0)
    src = rng.random((2000, 3))
    transform = np.eye(4)
    transform[:3, 3] = [0.3, -1.0, 2.0]
    ref = src + transform[:3, 3]
    plain = AugmentConfig(rotation=False, noise=0.0, point_limit=None)
    for seed in range(4):
        aug_ref, aug_src, aug_t = augment_pair(ref, src, transform, dataclasses.replace(plain, scale=0.1),
                                               np.random.default_rng(seed))
        np.testing.assert_allclose(aug_src @ aug_t[:3, :3].T + aug_t[:3, 3], aug_ref, atol=1e-9)
        factor = aug_src[0, 0] / src[0, 0]
        assert 0.9 <= factor <= 1.1 and not np.isclose(factor, 1.0)
        cropped = augment_pair(ref, src, transform, dataclasses.replace(plain, crop=1.0, crop_keep=0.6),
                               np.random.default_rng(seed))
        for original, kept in zip((ref, src), cropped[:2]):
            assert 0.6 * len(original) - 1 <= len(kept) < len(original)
            assert len(np.unique(np.vstack([original, kept]), axis=0)) == len(original)
    # drawn after the reference's augmentation: the rotation and noise stay as without them
    default = augment_pair(ref, src, transform, AugmentConfig(), np.random.default_rng(5))
    scaled = augment_pair(ref, src, transform, AugmentConfig(scale=0.1), np.random.default_rng(5))
    factor = scaled[1][0, 0] / default[1][0, 0]
    np.testing.assert_allclose(scaled[1], default[1] * factor, atol=1e-12)
    np.testing.assert_allclose(scaled[2][:3, :3], default[2][:3, :3], atol=1e-12)
    with pytest.raises(ValueError, match="crop_keep"):
        AugmentConfig(crop_keep=0.0)


# -- data -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def synth_data(tmp_path_factory):
    folder = tmp_path_factory.mktemp("train_synth") / "data"
    generate_dataset(folder, scenes=2, seed=3, config=TINY_SYNTH)
    return folder


def test_fragment_folder_pairs_map_src_onto_ref(synth_data):
    records = fragment_folder_pairs(synth_data)
    assert len(records) == 12 and len({r.scene for r in records}) == 2
    record = records[0]
    ref, src = read_points(record.ref_path), read_points(record.src_path)
    moved = src @ record.transform[:3, :3].T + record.transform[:3, 3]
    close = cKDTree(ref).query(moved)[0] < 0.0375
    assert close.mean() > 0.5 * record.overlap
    assert cKDTree(ref).query(src)[0].mean() > 2 * cKDTree(ref).query(moved)[0].mean()
    train, val = split_scenes(records, 1)
    assert {r.scene for r in val} == {max(r.scene for r in records)}
    assert not {r.scene for r in train} & {r.scene for r in val}
    assert all(0.9 < r.overlap <= 1 for r in select_overlap(records, 0.9))
    with pytest.raises(ValueError, match="hold out 2 of 2 scenes"):
        split_scenes(records, 2)


def test_predator_metadata_matches_the_benchmark_gt_log():
    meta = require_shared("data", "3dmatch_metadata", "3DMatch.pkl")
    records = predator_pairs("/nonexistent", meta)
    assert len(records) == 1623
    gt = read_gt_log(require_shared("data", "3dmatch_benchmark", "3DMatch", "7-scenes-redkitchen",
                                    "gt.log")).matrices
    kitchen = [r for r in records if r.scene == "7-scenes-redkitchen"]
    for record in kitchen[:5]:
        i, j = (int(p.stem.split("_")[-1]) for p in (record.ref_path, record.src_path))
        np.testing.assert_allclose(record.transform, gt[(i, j)], atol=1e-3)
    assert str(records[0].ref_path).endswith("test/7-scenes-redkitchen/cloud_bin_0.pth")


def test_predator_layout_reads_torch_saved_arrays(tmp_path):
    rng = np.random.default_rng(0)
    scene = tmp_path / "train" / "kitchen"
    scene.mkdir(parents=True)
    clouds = [rng.random((200, 3)).astype(np.float32) for _ in range(2)]
    for i, cloud in enumerate(clouds):
        torch.save(cloud, scene / f"cloud_bin_{i}.pth")
    meta = [{"overlap": 0.5, "pcd0": "train/kitchen/cloud_bin_0.pth", "pcd1": "train/kitchen/cloud_bin_1.pth",
             "rotation": np.eye(3), "translation": np.array([0.1, 0.0, 0.0]), "scene_name": "kitchen",
             "frag_id0": 0, "frag_id1": 1}]
    (tmp_path / "train.pkl").write_bytes(pickle.dumps(meta))
    dataset = PairDataset(predator_pairs(tmp_path, tmp_path / "train.pkl"), AugmentConfig(point_limit=None))
    pair = dataset.original(0)
    np.testing.assert_array_equal(pair.ref_points, clouds[0])
    assert pair.transform[0, 3] == pytest.approx(0.1)
    assert dataset.sample(0, 0).ref_points.shape == (200, 3)
    np.testing.assert_array_equal(dataset.sample(0, 3).src_points, dataset.sample(0, 3).src_points)
    (tmp_path / "bad.pkl").write_bytes(pickle.dumps([{"pcd0": "x"}]))
    with pytest.raises(ValueError, match="lacks pcd1"):
        predator_pairs(tmp_path, tmp_path / "bad.pkl")


# -- trainer ----------------------------------------------------------------------------
def _trainer(synth_data, run_dir, config="3dmatch-lite", steps=4, **changes):
    records = fragment_folder_pairs(synth_data)
    train, val = split_scenes(records, 1)
    cfg = TrainConfig(steps=steps, checkpoint_every=2, val_every=0, augment=TINY_AUGMENT, **changes)
    trainer = Trainer(resolve_config(config)[0], cfg, PairDataset(train, cfg.augment),
                      run_dir, PairDataset(val, cfg.augment), progress=False)
    return trainer


def test_few_steps_on_one_pair_lower_the_loss(synth_data, tmp_path):
    """The same 2000-point pair, no augmentation: the loss falls within a few steps."""
    record = fragment_folder_pairs(synth_data)[0]
    rng = np.random.default_rng(0)
    paths = []
    for side, path in (("ref", record.ref_path), ("src", record.src_path)):
        points = read_points(path)
        paths.append(tmp_path / f"{side}.npy")
        np.save(paths[-1], points[rng.permutation(len(points))[:2000]])
    pair = PairRecord("tiny", paths[0], paths[1], record.transform, record.overlap)
    cfg = TrainConfig(steps=8, checkpoint_every=100, val_every=0,
                      augment=AugmentConfig(rotation=False, noise=0.0, point_limit=None))
    trainer = Trainer(get_config("3dmatch-lite"), cfg, PairDataset([pair], cfg.augment),
                      tmp_path / "run", progress=False)
    trainer.start()
    losses = [r["loss"] for r in trainer.run().history["train"]]
    assert len(losses) == 8 and np.mean(losses[-3:]) < 0.9 * losses[0], losses


@pytest.mark.parametrize("config", ["3dmatch", "3dmatch-lite"])
def test_both_3dmatch_configs_train(synth_data, tmp_path, config):
    trainer = _trainer(synth_data, tmp_path / "run", config, steps=2)
    trainer.start()
    result = trainer.run()
    assert result.step == 2 and len(result.history["train"]) == 2
    loaded = load_model(result.checkpoint)
    assert loaded.cfg.name == config and loaded.cfg.lite == config.endswith("lite")
    assert loaded.neighbor_limits == list(trainer.model_cfg.neighbor_limits)


def test_resume_equals_an_uninterrupted_run(synth_data, tmp_path):
    whole = _trainer(synth_data, tmp_path / "whole", steps=4)
    whole.start()
    whole.run()
    first = _trainer(synth_data, tmp_path / "parts", steps=2)
    first.start()
    first.run()
    second = _trainer(synth_data, tmp_path / "parts", steps=4)
    second.resume()
    assert second.step == 2
    second.run()
    for key, value in whole.model.state_dict().items():
        assert torch.equal(value, second.model.state_dict()[key]), key
    assert whole.history["train"] == second.history["train"]
    with pytest.raises(ValueError, match="only --steps may change"):
        _trainer(synth_data, tmp_path / "parts", steps=4, seed=5).resume()


def test_weight_average_is_the_moving_average_of_the_steps():
    model = torch.nn.Linear(3, 2)
    first = {k: v.clone() for k, v in model.state_dict().items()}
    average = WeightAverage(model, decay=0.75)
    with torch.no_grad():
        model.weight.add_(1.0)
    average.update(model)
    expected = 0.75 * first["weight"] + 0.25 * model.weight
    torch.testing.assert_close(average.state_dict()["weight"], expected, rtol=0, atol=1e-7)
    with average.applied(model):
        assert torch.equal(model.weight, average.state_dict()["weight"])
    assert torch.equal(model.weight, first["weight"] + 1.0)
    with pytest.raises(ValueError, match="decay"):
        WeightAverage(model, decay=1.0)


def test_weight_average_resumes_exactly_validates_and_is_exported(synth_data, tmp_path):
    """ema_decay > 0: the average is checkpointed (2 + 2 resumed steps = 4 steps), validation
    measures the averaged weights, and export-weights writes them."""
    whole = _trainer(synth_data, tmp_path / "whole", steps=4, ema_decay=0.5)
    whole.start()
    whole.run()
    first = _trainer(synth_data, tmp_path / "parts", steps=2, ema_decay=0.5)
    first.start()
    first.run()
    second = _trainer(synth_data, tmp_path / "parts", steps=4, ema_decay=0.5)
    second.resume()
    second.run()
    averaged = whole.average.state_dict()
    for key, value in averaged.items():
        assert torch.equal(value, second.average.state_dict()[key]), key
    assert not all(torch.equal(v, whole.model.state_dict()[k]) for k, v in averaged.items())
    plain = _trainer(synth_data, tmp_path / "plain", steps=4)
    plain.start()
    plain.model.load_state_dict(averaged)
    assert whole.validate() == {**plain.validate(), "step": whole.step}
    out = tmp_path / "averaged.pth"
    result = CliRunner().invoke(main, ["export-weights", str(tmp_path / "whole"), str(out)])
    assert result.exit_code == 0, result.output
    saved = torch.load(out, weights_only=True)
    assert saved["provenance"]["weights"] == "moving average"
    assert all(torch.equal(v, averaged[k]) for k, v in saved["model"].items())


def test_stop_signal_checkpoints_and_resumes(synth_data, tmp_path):
    """SIGINT mid-run checkpoints and stops; the caller's SIGINT handler is restored (the
    default one, or SIG_IGN where the suite runs as a background job)."""
    handler_before = signal.getsignal(signal.SIGINT)
    trainer = _trainer(synth_data, tmp_path / "run", steps=1000)
    trainer.start()
    timer = threading.Timer(3.0, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    try:
        result = trainer.run()
    finally:
        timer.cancel()
    assert result.interrupted and 0 < result.step < 1000
    again = _trainer(synth_data, tmp_path / "run", steps=1000)
    again.resume()
    assert again.step == result.step
    assert signal.getsignal(signal.SIGINT) is handler_before


def test_cli_trains_validates_and_resumes(synth_data, tmp_path):
    run, data = tmp_path / "run", tmp_path / "data"
    shutil.copytree(synth_data, data)
    args = ["train", "--config", "3dmatch-lite", "--data", str(data), "--out", str(run),
            "--steps", "2", "--val-every", "2", "--val-pairs", "1", "--point-limit", "2500",
            "--quiet"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "PIR" in result.output and "FMR" in result.output and "RR" in result.output
    saved = json.loads((run / "config.json").read_text())
    assert saved["model"]["name"] == "3dmatch-lite" and saved["training"]["augment"]["point_limit"] == 2500
    assert saved["data"]["val_scenes_held_out"] == ["synth-001-room"]
    again = CliRunner().invoke(main, ["train", "--out", str(run), "--resume", "--steps", "3", "--quiet"])
    assert again.exit_code == 0, again.output
    assert "done at step 3" in again.output
    used = CliRunner().invoke(main, args)
    assert used.exit_code == 2 and "--resume" in used.output
    overlap_log = data / "synth-000-corridor" / "fragments" / "gt_overlap.log"
    lines = overlap_log.read_text().splitlines()
    overlap_log.write_text("\n".join(["0,1,0.0500"] + lines[1:]) + "\n")   # pair 0-1 leaves the band
    changed = CliRunner().invoke(main, ["train", "--out", str(run), "--resume", "--steps", "4"])
    assert changed.exit_code == 2 and "changed since the run started" in changed.output


def test_cli_validates_on_pair_folders(synth_data, tmp_path):
    """--val-data takes the real-validation layout (source.npy, target.npy, gt.txt per pair):
    the run validates on those pairs, with their gt as given."""
    pairs = tmp_path / "pairs"
    for record in fragment_folder_pairs(synth_data)[:2]:
        folder = pairs / record.name.replace("/", "_")
        folder.mkdir(parents=True)
        np.save(folder / "source.npy", read_points(record.src_path))
        np.save(folder / "target.npy", read_points(record.ref_path))
        np.savetxt(folder / "gt.txt", record.transform)
    records = open_pairs(pairs)
    assert [r.scene for r in records] == sorted(p.name for p in pairs.iterdir())
    original = fragment_folder_pairs(synth_data)[0]
    np.testing.assert_allclose(records[0].transform, original.transform, atol=1e-12)
    assert np.array_equal(read_points(records[0].ref_path), read_points(original.ref_path))
    run = tmp_path / "run"
    result = CliRunner().invoke(main, [
        "train", "--config", "3dmatch-lite", "--data", str(synth_data), "--val-data", str(pairs),
        "--out", str(run), "--steps", "1", "--val-every", "1", "--val-pairs", "2",
        "--point-limit", "2500", "--quiet"])
    assert result.exit_code == 0, result.output
    assert "validation on 2 pairs" in result.output
    saved = json.loads((run / "config.json").read_text())
    assert saved["data"]["val_scenes_held_out"] == [r.scene for r in records]


def test_training_runs_where_open3d_is_not_installed(synth_data, tmp_path):
    """An accelerator image has torch but not Open3D: the data carried as voxelised .npy
    (`carry_dataset`: the same pairs and ground truth), `python -m pipelines.training.cli`
    trains on the fragments and validates on pair folders with Open3D unimportable."""
    data = tmp_path / "npy"
    written = carry_dataset(synth_data, data, 0.05)
    assert written["clouds"] == len(list(data.glob("*/cloud_bin_*.npy"))) > 0
    original, carried = fragment_folder_pairs(synth_data), fragment_folder_pairs(data)
    assert [(r.scene, r.overlap) for r in carried] == [(r.scene, r.overlap) for r in original]
    assert all(np.array_equal(a.transform, b.transform) for a, b in zip(original, carried))
    assert np.array_equal(read_points(carried[0].ref_path),
                          voxel_downsample(read_points(original[0].ref_path), 0.05).astype(np.float32))
    pairs = tmp_path / "pairs"
    record = original[0]
    (pairs / "one").mkdir(parents=True)
    np.save(pairs / "one" / "source.npy", read_points(record.src_path))
    np.save(pairs / "one" / "target.npy", read_points(record.ref_path))
    np.savetxt(pairs / "one" / "gt.txt", record.transform)
    carry_dataset(pairs, tmp_path / "pairs_npy", 0.05)
    code = ("import runpy, sys; sys.modules['open3d'] = None; "
            "sys.argv = ['train'] + sys.argv[1:]; "
            "runpy.run_module('pipelines.training.cli', run_name='__main__')")
    run = subprocess.run([sys.executable, "-c", code, "--config", "3dmatch-lite", "--data", str(data),
                          "--val-data", str(tmp_path / "pairs_npy"), "--input-voxel-size", "0",
                          "--out", str(tmp_path / "run"), "--steps", "1",
                          "--val-every", "1", "--val-pairs", "1", "--point-limit", "2500", "--quiet"],
                         capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    assert run.returncode == 0, run.stderr[-2000:]
    assert "validation on 1 pairs" in run.stdout and "done at step 1" in run.stdout
    assert json.loads((tmp_path / "run" / "config.json").read_text())["data"]["train_pairs"] == 12


@pytest.mark.parametrize("args,message", [
    (["--config", "nope", "--data", "{data}"], "unknown model config"),
    (["--config", "3dmatch", "--data", "{tmp}/missing"], "data folder not found"),
    (["--config", "3dmatch", "--data", "{data}", "--val-scenes", "5"], "hold out 5"),
    (["--resume"], "cannot resume"),
])
def test_cli_bad_input(synth_data, tmp_path, args, message):
    args = [a.format(data=synth_data, tmp=tmp_path) for a in args]
    result = CliRunner().invoke(main, ["train", "--out", str(tmp_path / "run"), *args])
    assert result.exit_code == 2 and message in result.output, result.output


def test_export_weights_then_fine_tune_from_them(synth_data, tmp_path):
    """`export-weights` keeps only what inference needs (loads with load_model, registers the
    same as the run checkpoint); `train --init` starts a new run from exactly those weights."""
    trainer = _trainer(synth_data, tmp_path / "run", steps=2)
    trainer.start()
    trainer.run()
    exported = tmp_path / "weights.pth"
    result = CliRunner().invoke(main, ["export-weights", str(tmp_path / "run"), str(exported)])
    assert result.exit_code == 0, result.output
    saved = torch.load(exported, weights_only=True)
    assert set(saved) == {"model", "config", "neighbor_limits", "provenance"}
    assert saved["provenance"]["step"] == 2
    assert exported.stat().st_size < 0.5 * (tmp_path / "run" / "checkpoint.pth").stat().st_size
    record = fragment_folder_pairs(synth_data)[0]
    ref, src = read_points(record.ref_path), read_points(record.src_path)
    from_run = load_model(tmp_path / "run" / "checkpoint.pth").match(src, ref).transformation
    np.testing.assert_array_equal(load_model(exported).match(src, ref).transformation, from_run)

    tuned = _trainer(synth_data, tmp_path / "tuned", steps=1)
    tuned.start(torch.load(exported, weights_only=True))
    assert list(tuned.model_cfg.neighbor_limits) == saved["neighbor_limits"]
    for key, value in trainer.model.state_dict().items():
        assert torch.equal(value, tuned.model.state_dict()[key]), key
    other = _trainer(synth_data, tmp_path / "wrong", config="3dmatch", steps=1)
    with pytest.raises(ValueError, match="does not match"):
        other.start(torch.load(exported, weights_only=True))
    bad = CliRunner().invoke(main, ["export-weights", str(tmp_path / "nothing"), str(tmp_path / "x.pth")])
    assert bad.exit_code == 2 and "not found" in bad.output and not (tmp_path / "x.pth").exists()


def test_export_weights_with_inference_settings(synth_data, tmp_path):
    """--inference overrides inference-only config keys (recorded in the provenance); training
    keys and malformed JSON are refused without writing anything."""
    trainer = _trainer(synth_data, tmp_path / "run", steps=1)
    trainer.start()
    trainer.run()
    exported = tmp_path / "tuned.pth"
    settings = '{"num_correspondences": 64, "lgr": {"acceptance_radius": 0.2}}'
    result = CliRunner().invoke(main, ["export-weights", str(tmp_path / "run"), str(exported),
                                       "--inference", settings])
    assert result.exit_code == 0, result.output
    model = load_model(exported)
    assert model.model.cfg.num_correspondences == 64 and model.model.cfg.lgr.acceptance_radius == 0.2
    assert model.model.cfg.lgr.k == trainer.model_cfg.lgr.k
    assert torch.load(exported, weights_only=True)["provenance"]["inference_settings"] == json.loads(settings)
    again = tmp_path / "again.pth"   # exporting an export adds to its settings
    result = CliRunner().invoke(main, ["export-weights", str(exported), str(again),
                                       "--inference", '{"orientations": 3}'])
    assert result.exit_code == 0, result.output
    assert torch.load(again, weights_only=True)["provenance"]["inference_settings"] == {
        **json.loads(settings), "orientations": 3}
    assert load_model(again).cfg.orientations == 3 and load_model(again).cfg.num_correspondences == 64
    for bad, message in (('{"hidden_dim": 64}', "not inference-only"), ("{nope", "not valid JSON"),
                         ('{"lgr": {"radius": 1}}', "radius")):
        out = tmp_path / "bad.pth"
        result = CliRunner().invoke(main, ["export-weights", str(tmp_path / "run"), str(out),
                                           "--inference", bad])
        assert result.exit_code == 2 and message in result.output and not out.exists(), result.output


def test_export_weights_interpolated_with_the_base_run(synth_data, tmp_path):
    """--interpolate-from BASE --alpha A exports (1 - A) * BASE + A * RUN weight for weight
    (A = 0 and 1 give either run exactly); different models and A outside [0, 1] are refused."""
    base = _trainer(synth_data, tmp_path / "base", steps=1)
    base.start()
    base.run()
    tuned = _trainer(synth_data, tmp_path / "tuned", steps=2)
    tuned.start(torch.load(tmp_path / "base" / "checkpoint.pth", weights_only=True))
    tuned.run()
    states = [torch.load(tmp_path / name / "checkpoint.pth", weights_only=True)["model"]
              for name in ("base", "tuned")]
    for alpha in (0.0, 0.25, 1.0):
        out = tmp_path / f"mix{alpha}.pth"
        result = CliRunner().invoke(main, ["export-weights", str(tmp_path / "tuned"), str(out),
                                           "--interpolate-from", str(tmp_path / "base"),
                                           "--alpha", str(alpha)])
        assert result.exit_code == 0, result.output
        saved = torch.load(out, weights_only=True)
        assert saved["provenance"]["interpolated_from"]["alpha"] == alpha
        for key, value in saved["model"].items():
            expected = (1 - alpha) * states[0][key].double() + alpha * states[1][key].double() \
                if value.is_floating_point() else states[1][key]
            torch.testing.assert_close(value.double(), expected.double(), rtol=0, atol=1e-7,
                                       msg=key)
        if alpha in (0.0, 1.0):
            assert all(torch.equal(v, states[int(alpha)][k]) for k, v in saved["model"].items())
    load_model(tmp_path / "mix0.25.pth")
    other = _trainer(synth_data, tmp_path / "other", config="3dmatch", steps=1)
    other.start()
    other.run()
    for base_run, alpha, message in ((tmp_path / "other", "0.5", "different model configs"),
                                     (tmp_path / "base", "1.5", "not in the range")):
        out = tmp_path / "bad.pth"
        result = CliRunner().invoke(main, ["export-weights", str(tmp_path / "tuned"), str(out),
                                           "--interpolate-from", str(base_run), "--alpha", alpha])
        assert result.exit_code == 2 and message in result.output and not out.exists(), result.output


@pytest.mark.parametrize("content,message", [("{not json", "is not valid JSON"),
                                             ('{"model": {}}', "is not a run config")])
def test_cli_resume_with_a_damaged_run_config_is_a_clear_error(tmp_path, content, message):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(content)
    result = CliRunner().invoke(main, ["train", "--out", str(run), "--resume"])
    assert result.exit_code == 2 and message in result.output, result.output
