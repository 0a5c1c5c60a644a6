"""The training loop: Adam with exponential decay, gradient clipping, checkpoints every N
steps and on SIGINT/SIGTERM, exact resume, progress bar, periodic validation.

Exact resume (bit for bit on CPU, where deterministic kernels are switched on): the data order and augmentation of step s depend only on (seed, s), the
target sampling draws from a stream seeded by (seed, s), and the checkpoint holds the
model, optimizer, global RNG states and history, so k steps + resume to 2k steps gives the
same weights as 2k uninterrupted steps.
"""
from __future__ import annotations

import json
import math
import signal
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from pipelines.atomic import atomic_write_text

from o3d_geotr.allocator import tune_malloc
from o3d_geotr.checkpoint import check_state_dict
from o3d_geotr.config import GeoTransformerConfig, config_from_dict
from o3d_geotr.model import GeoTransformer
from o3d_geotr.ops.pyramid import calibrate_neighbor_limits
from .averaging import WeightAverage
from .datasets import PairDataset, RegistrationPair
from .metrics import pair_metrics, summarize
from .objective import inference_losses, training_losses
from .run_config import TrainConfig, train_config_from_dict
from .state import CHECKPOINT, load_checkpoint, restore_rng_states, rng_states, save_checkpoint
from .targets import node_correspondences

RUN_CONFIG = "config.json"
HISTORY = "history.json"
CALIBRATION_PAIRS = 16


@dataclass
class TrainResult:
    step: int
    interrupted: bool
    history: dict = field(default_factory=dict)
    checkpoint: Path | None = None


def learning_rate(cfg: TrainConfig, step: int) -> float:
    return cfg.learning_rate * cfg.lr_decay ** (step // cfg.decay_steps)


def step_rng(seed: int, step: int) -> np.random.Generator:
    """The target-sampling stream of one step."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(step, 2)))


@contextmanager
def stop_requests():
    """Yields a dict whose 'stop' turns True on SIGINT/SIGTERM; a second signal aborts."""
    flag = {"stop": False}
    previous = {}

    def handler(signum, frame):
        if flag["stop"]:
            raise KeyboardInterrupt
        flag["stop"] = True

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    try:
        yield flag
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


@contextmanager
def deterministic_algorithms(enabled: bool):
    """Deterministic kernels (CPU scatter-adds of the backward pass are not by default)."""
    previous = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(enabled or previous)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(previous)


class Trainer:
    """Trains `GeoTransformer(model_cfg)` on `train` pairs into `run_dir`."""

    def __init__(self, model_cfg: GeoTransformerConfig, cfg: TrainConfig, train: PairDataset,
                 run_dir: str | Path, val: PairDataset | None = None, device: str = "cpu",
                 data_info: dict | None = None, progress: bool = True):
        self.cfg, self.train, self.val, self.progress = cfg, train, val, progress
        self.run_dir = Path(run_dir)
        self.device = torch.device(device)
        if self.device.type == "cpu":
            tune_malloc()   # training allocates the same large tensors every step
        self.data_info = data_info or {}
        self.model_cfg = model_cfg
        self.model: GeoTransformer | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.average: WeightAverage | None = None
        self.step = 0
        self.history: dict = {"train": [], "validation": []}

    # -- set-up -------------------------------------------------------------------------
    def _build(self, model_cfg: GeoTransformerConfig) -> None:
        self.model_cfg = model_cfg
        torch.manual_seed(self.cfg.seed)
        self.model = GeoTransformer(model_cfg).to(self.device).train()
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.cfg.learning_rate,
                                          weight_decay=self.cfg.weight_decay)

    def _calibrate(self) -> list[int]:
        order = self.train.epoch_order(0)[:CALIBRATION_PAIRS]
        samples = []
        for index in order:
            pair = self.train.sample(int(index), 0)
            samples.append((np.concatenate([pair.ref_points, pair.src_points]),
                            np.array([len(pair.ref_points), len(pair.src_points)])))
        return calibrate_neighbor_limits(samples, self.model_cfg.num_stages,
                                         self.model_cfg.voxel_size, self.model_cfg.init_radius)

    def _run_config(self) -> dict:
        return {"model": self.model_cfg.to_dict(), "training": self.cfg.to_dict(),
                "data": self.data_info}

    def start(self, init: dict | None = None) -> None:
        """A new run: refuse a run folder that has a checkpoint, calibrate neighbour limits,
        write config.json and the step-0 checkpoint (so any run can be resumed).

        `init` (a `read_checkpoint` dict) fine-tunes: its weights, and its neighbour limits
        when it carries them, replace the random start and the calibration."""
        if (self.run_dir / CHECKPOINT).exists():
            raise ValueError(f"{self.run_dir} already holds a training run; pass --resume to "
                             "continue it or choose another --out folder")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        limits = (init or {}).get("neighbor_limits") or self._calibrate()
        self._build(self.model_cfg.replace(neighbor_limits=tuple(limits)))
        if init is not None:
            check_state_dict(self.model, init["model"], self.model_cfg.name)
            self.model.load_state_dict(init["model"], strict=True)
        if self.cfg.ema_decay > 0:
            self.average = WeightAverage(self.model, self.cfg.ema_decay)
        np.random.seed(self.cfg.seed)
        atomic_write_text(self.run_dir / RUN_CONFIG, json.dumps(self._run_config(), indent=1) + "\n")
        self.save()

    def resume(self) -> None:
        """Continue from RUN_DIR/checkpoint.pth with the settings saved there."""
        checkpoint = load_checkpoint(self.run_dir)
        saved = train_config_from_dict(checkpoint["training"])
        if saved.replace(steps=self.cfg.steps) != self.cfg:
            raise ValueError(f"cannot resume {self.run_dir}: its training settings differ from "
                             "the ones given (only --steps may change); rerun with the same options")
        self._build(config_from_dict(checkpoint["config"]))
        self.model.load_state_dict(checkpoint["model"])
        self.optimizer.load_state_dict(checkpoint["optimizer"])
        if self.cfg.ema_decay > 0:
            self.average = WeightAverage(self.model, self.cfg.ema_decay)
            self.average.load_state_dict(checkpoint["average"])
        self.step = int(checkpoint["step"])
        self.history = checkpoint["history"]
        restore_rng_states(checkpoint["rng"])

    # -- checkpoints --------------------------------------------------------------------
    def save(self) -> Path:
        payload = {"model": self.model.state_dict(), "config": self.model_cfg.to_dict(),
                   "neighbor_limits": list(self.model_cfg.neighbor_limits),
                   "optimizer": self.optimizer.state_dict(), "step": self.step,
                   "training": self.cfg.to_dict(), "history": self.history, "rng": rng_states()}
        if self.average is not None:
            payload["average"] = self.average.state_dict()
        path = save_checkpoint(self.run_dir, payload)
        atomic_write_text(self.run_dir / HISTORY, json.dumps(self.history, indent=1) + "\n")
        return path

    # -- steps ----------------------------------------------------------------------------
    def _pyramid(self, pair: RegistrationPair):
        return self.model.pyramid(pair.ref_points, pair.src_points,
                                  list(self.model_cfg.neighbor_limits))

    def sample_of_step(self, step: int) -> RegistrationPair:
        epoch, position = divmod(step, len(self.train))
        return self.train.sample(int(self.train.epoch_order(epoch)[position]), epoch)

    def train_step(self) -> dict | None:
        """One optimizer step on the pair of `self.step`; None if the pair had no targets."""
        pair = self.sample_of_step(self.step)
        transform = torch.from_numpy(pair.transform).to(self.device)
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate(self.cfg, self.step)
        self.optimizer.zero_grad(set_to_none=True)
        losses = training_losses(self.model, self._pyramid(pair), transform,
                                 step_rng(self.cfg.seed, self.step), self.cfg.loss,
                                 self.cfg.num_targets)
        if losses is None or not torch.isfinite(losses.total):
            return None
        losses.total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip_norm)
        if not torch.isfinite(grad_norm):   # never let one bad pair turn the weights into NaN
            return None
        self.optimizer.step()
        if self.average is not None:
            self.average.update(self.model)
        return {"step": self.step, "loss": float(losses.total.detach()),
                "coarse": float(losses.coarse.detach()), "fine": float(losses.fine.detach()),
                "grad_norm": float(grad_norm)}

    @torch.no_grad()
    def validate(self) -> dict:
        """PIR, IR, FMR, RR (and eval-mode losses) on `val_pairs` held-out pairs spread evenly
        over the validation set (the same pairs every time), of the weight average if the run
        keeps one (the weights it exports)."""
        if self.average is not None:
            with self.average.applied(self.model):
                return self._validate()
        return self._validate()

    def _validate(self) -> dict:
        self.model.eval()
        per_pair, losses = [], []
        try:
            count = min(self.cfg.val_pairs, len(self.val))
            for index in np.linspace(0, len(self.val) - 1, count).round().astype(int):
                pair = self.val.original(int(index))
                transform = torch.from_numpy(pair.transform).to(self.device)
                pyramid = self._pyramid(pair)
                out = self.model(pyramid)
                corr = node_correspondences(out["ref"], out["src"], transform,
                                            self.model_cfg.matching_radius)
                src_points = torch.from_numpy(pyramid.points[0][len(pair.ref_points):]).to(self.device)
                per_pair.append(pair_metrics(out, transform, corr, src_points))
                if len(corr[0]):
                    losses.append(float(inference_losses(out, transform, corr, self.cfg.loss).total))
        finally:
            self.model.train()
        summary = summarize(per_pair)
        summary.update(step=self.step, pairs=len(per_pair),
                       loss=float(np.mean(losses)) if losses else math.nan)
        return summary

    # -- the loop -------------------------------------------------------------------------
    def run(self) -> TrainResult:
        """Train until `cfg.steps` or a stop signal; checkpoint on the way and at the end."""
        validating = self.val is not None and self.cfg.val_every > 0 and self.cfg.val_pairs > 0
        interrupted = False
        bar = tqdm(total=self.cfg.steps, initial=self.step, desc="train", unit="pair",
                   disable=not self.progress, dynamic_ncols=True)
        started, done, recent = time.perf_counter(), 0, []
        with stop_requests() as request, deterministic_algorithms(self.device.type == "cpu"):
            while self.step < self.cfg.steps:
                record = self.train_step()
                self.step += 1
                done += 1
                if record is not None:
                    self.history["train"].append(record)
                    recent = (recent + [record["loss"]])[-20:]
                bar.update(1)
                bar.set_postfix(loss=f"{np.mean(recent):.3f}" if recent else "-",
                                pairs_s=f"{done / (time.perf_counter() - started):.3f}")
                if validating and self.step % self.cfg.val_every == 0:
                    summary = self.validate()
                    self.history["validation"].append(summary)
                    bar.write(format_validation(summary))
                if request["stop"]:
                    interrupted = True
                    break
                if self.step % self.cfg.checkpoint_every == 0:
                    self.save()
        bar.close()
        path = self.save()
        return TrainResult(self.step, interrupted, self.history, path)


def format_validation(summary: dict) -> str:
    return (f"step {summary['step']}: validation on {summary['pairs']} pairs  "
            f"PIR {summary.get('PIR', math.nan):.3f}  IR {summary.get('IR', math.nan):.3f}  "
            f"FMR {summary.get('FMR', math.nan):.3f}  RR {summary.get('RR', math.nan):.3f}  "
            f"loss {summary['loss']:.3f}")
