"""PEBBLE's storage: the replay buffer of transitions (relabelled with the learned reward
after every feedback session) and the buffer of labelled segment pairs.

See docs/algorithms/preference.md#pebble.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from distalign.errors import require

if TYPE_CHECKING:
    from distalign.preference.reward_model import RewardEnsemble


class ReplayBuffer:
    """Transitions (s, a, r_hat, s') as preallocated tensors; capacity = total steps."""

    FIELDS = ("obs", "act", "reward", "next_obs")

    def __init__(self, obs_dim: int, act_dim: int, capacity: int,
                 device: str | torch.device = "cpu") -> None:
        self.capacity, self.n = int(capacity), 0
        dev = torch.device(device)
        self.obs = torch.empty((self.capacity, obs_dim), device=dev)
        self.act = torch.empty((self.capacity, act_dim), device=dev)
        self.reward = torch.empty(self.capacity, device=dev)
        self.next_obs = torch.empty((self.capacity, obs_dim), device=dev)

    def add(self, obs: torch.Tensor, act: torch.Tensor, reward: torch.Tensor,
            next_obs: torch.Tensor) -> None:
        m = obs.shape[0]
        require(self.n + m <= self.capacity, f"replay buffer full ({self.capacity})")
        for name, x in zip(self.FIELDS, (obs, act, reward, next_obs), strict=True):
            getattr(self, name)[self.n:self.n + m] = x
        self.n += m

    def sample(self, idx: np.ndarray) -> tuple[torch.Tensor, ...]:
        i = torch.as_tensor(idx, device=self.obs.device)
        return self.obs[i], self.act[i], self.reward[i], self.next_obs[i]

    def relabel(self, model: RewardEnsemble, chunk: int = 10_000) -> None:
        """Every stored reward := ensemble-mean r_hat(s, a) (B-Pref ``relabel_with_predictor``)."""
        for i in range(0, self.n, chunk):
            j = min(i + chunk, self.n)
            self.reward[i:j] = model.mean_reward(self.obs[i:j], self.act[i:j])

    def state_dict(self) -> dict[str, torch.Tensor]:
        # clone: saving a view would save the whole preallocated storage
        return {name: getattr(self, name)[:self.n].clone() for name in self.FIELDS}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        n = int(state["obs"].shape[0])
        require(n <= self.capacity, f"checkpoint replay ({n}) exceeds capacity {self.capacity}")
        self.n = 0
        self.add(*(state[name].to(self.obs.device) for name in self.FIELDS))


class LabelBuffer:
    """The labelled pairs so far: segments (N, T, obs_dim + act_dim) and labels (N,)."""

    def __init__(self, capacity: int, length: int, width: int,
                 device: str | torch.device = "cpu") -> None:
        self.n, dev = 0, torch.device(device)
        self.first = torch.empty((capacity, length, width), device=dev)
        self.second = torch.empty((capacity, length, width), device=dev)
        self.label = torch.empty(capacity, device=dev)

    def add(self, first: torch.Tensor, second: torch.Tensor, label: torch.Tensor) -> None:
        m = first.shape[0]
        require(self.n + m <= self.label.shape[0], "label buffer full")
        self.first[self.n:self.n + m] = first
        self.second[self.n:self.n + m] = second
        self.label[self.n:self.n + m] = label
        self.n += m

    def data(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.first[:self.n], self.second[:self.n], self.label[:self.n]

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {k: v.clone() for k, v in zip(("first", "second", "label"), self.data(),
                                             strict=True)}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.n = 0
        dev = self.label.device
        self.add(state["first"].to(dev), state["second"].to(dev), state["label"].to(dev))
