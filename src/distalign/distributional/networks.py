"""Quantile networks batched over independent runs.

Every parameter carries a leading run axis R, so R independent learners (seeds, reward
settings, hyperparameter values) train in one set of tensor ops: ``torch.baddbmm`` per layer
and one Adam over the stacked parameters (Adam is elementwise, so each run's update is exactly
the update it would get alone). R = 1 is an ordinary single run.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class BatchedQuantileMLP(nn.Module):
    """MLP torso + quantile head: obs (R, K, D) -> quantile locations (R, K, A, N).

    Each run is initialised from its own seed with PyTorch's ``nn.Linear`` default
    (U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases), so run r starts from the
    same weights whatever else shares its batch.
    """

    def __init__(self, in_dim: int, n_actions: int, n_quantiles: int, hidden: tuple[int, ...],
                 seeds: list[int], device: torch.device | str = "cpu"):
        super().__init__()
        self.n_actions = n_actions
        self.n_quantiles = n_quantiles
        sizes = [in_dim, *hidden, n_actions * n_quantiles]
        r = len(seeds)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            self.weights.append(nn.Parameter(torch.empty(r, fan_in, fan_out, device=device)))
            self.biases.append(nn.Parameter(torch.empty(r, 1, fan_out, device=device)))
        self.reset_parameters(seeds)

    @torch.no_grad()
    def reset_parameters(self, seeds: list[int]) -> None:
        for i, seed in enumerate(seeds):
            g = torch.Generator().manual_seed(int(seed))
            for w, b in zip(self.weights, self.biases, strict=True):
                bound = 1.0 / math.sqrt(w.shape[1])
                w[i].copy_(torch.empty(w.shape[1:]).uniform_(-bound, bound, generator=g))
                b[i].copy_(torch.empty(b.shape[1:]).uniform_(-bound, bound, generator=g))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = torch.relu(h)
        r, k, _ = h.shape
        return h.view(r, k, self.n_actions, self.n_quantiles)
