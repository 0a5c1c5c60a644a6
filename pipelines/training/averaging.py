"""Exponential moving average of a model's weights (Polyak averaging).

The average moves slower than the weights the optimizer steps: like the weight-space
midpoint of two checkpoints (`export.interpolate_weights`) it is a weight-space ensemble,
smoother and usually more robust off the training data than the last step. A run that keeps
one validates and exports the averaged weights."""
from __future__ import annotations

from contextlib import contextmanager

import torch


class WeightAverage:
    """avg <- decay * avg + (1 - decay) * weights after each optimizer step."""

    def __init__(self, model: torch.nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"decay must lie in (0, 1), got {decay}")
        self.decay = decay
        self.weights = {key: value.detach().clone() for key, value in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        for key, value in model.state_dict().items():
            average = self.weights[key]
            if average.is_floating_point():
                average.lerp_(value, 1.0 - self.decay)
            else:
                average.copy_(value)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.weights

    def load_state_dict(self, weights: dict[str, torch.Tensor]) -> None:
        if set(weights) != set(self.weights):
            raise ValueError("the saved weight average does not match the model's weights")
        self.weights = {key: value.detach().clone() for key, value in weights.items()}

    @contextmanager
    def applied(self, model: torch.nn.Module):
        """The model holds the averaged weights inside the block, its own ones after."""
        own = {key: value.detach().clone() for key, value in model.state_dict().items()}
        model.load_state_dict(self.weights)
        try:
            yield model
        finally:
            model.load_state_dict(own)
