"""Seconds per training step (forward + backward + Adam) of candidate model configs on the
real 3DMatch demo pair (../shared/data/demo_pair: 18977 + 15953 points at 2.5 cm), with the
training augmentation. Prints the median of --runs steps after one warm-up step per config.

    nice python bench/train_step_speed.py --runs 3 [--threads 1] [--configs 3dmatch narrow ...]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipelines.training.datasets import PairDataset, PairRecord  # noqa: E402
from pipelines.training.run_config import TrainConfig, resolve_config  # noqa: E402
from pipelines.training.trainer import Trainer  # noqa: E402

DEMO = ROOT.parent / "shared" / "data" / "demo_pair"
NARROW = {"base": "3dmatch-lite", "name": "3dmatch-lite-narrow", "init_dim": 32,
          "group_norm": 16, "transformer_input_dim": 512, "hidden_dim": 128, "backbone_output_dim": 128}
VOXEL_5CM = {"base": "3dmatch-lite", "name": "3dmatch-lite-5cm", "voxel_size": 0.05,
             "sigma_d": 0.4, "matching_radius": 0.1}
CANDIDATES = {"3dmatch": ("3dmatch", None), "3dmatch-lite": ("3dmatch-lite", None),
              "narrow": (NARROW, None), "lite-5cm": (VOXEL_5CM, 0.05),
              "narrow-5cm": ({**NARROW, **{k: v for k, v in VOXEL_5CM.items() if k != "name"},
                              "name": "narrow-5cm"}, 0.05)}


def step_times(spec, input_voxel: float | None, runs: int, device: str, folder: Path) -> dict:
    if isinstance(spec, dict):
        path = folder / f"{spec['name']}.json"
        path.write_text(json.dumps(spec))
        spec = path
    model_cfg, _ = resolve_config(spec)
    np.save(folder / "ref.npy", np.load(DEMO / "ref.npy"))
    np.save(folder / "src.npy", np.load(DEMO / "src.npy"))
    record = PairRecord("demo", folder / "ref.npy", folder / "src.npy", np.load(DEMO / "gt.npy"), 0.35)
    cfg = TrainConfig(steps=runs + 1, input_voxel_size=input_voxel)
    trainer = Trainer(model_cfg, cfg, PairDataset([record], cfg.augment, voxel_size=input_voxel),
                      folder / model_cfg.name, device=device, progress=False)
    trainer.start()
    times = []
    for _ in range(runs + 1):
        start = time.perf_counter()
        trainer.train_step()
        trainer.step += 1
        times.append(time.perf_counter() - start)
    params = sum(p.numel() for p in trainer.model.parameters())
    pair = trainer.sample_of_step(0)
    pyramid = trainer._pyramid(pair)
    return {"median_s": statistics.median(times[1:]), "steps_s": [round(t, 2) for t in times[1:]],
            "params_M": params / 1e6, "points": int(sum(pyramid.lengths[0])),
            "superpoints": [int(x) for x in pyramid.lengths[-1]]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--configs", nargs="*", default=list(CANDIDATES))
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.configs:
            spec, voxel = CANDIDATES[name]
            result = step_times(spec, voxel, args.runs, args.device, Path(tmp))
            print(f"{name:14s} {result['median_s']:7.2f} s/step  steps {result['steps_s']}  "
                  f"{result['params_M']:.2f} M params  {result['points']} points  "
                  f"superpoints {result['superpoints']}", flush=True)


if __name__ == "__main__":
    main()
