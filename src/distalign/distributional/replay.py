"""Uniform replay memory for R synchronous runs, preallocated as tensors.

All runs add one transition per agent step, so they share one write pointer and one size;
each run samples its own minibatch indices. Discrete observations are stored as int64 state
indices (one-hot expansion happens in the learner), byte images (Atari, MinAtar) as uint8,
others as float32 arrays.
"""

from __future__ import annotations

import torch

from distalign.errors import require


class RunReplay:
    def __init__(self, n_runs: int, capacity: int, obs_shape: tuple[int, ...], discrete_obs: bool,
                 device: torch.device | str = "cpu", obs_dtype: torch.dtype | None = None):
        """``obs_dtype`` defaults to int64 (state indices) or float32; image observations
        pass uint8 and take a quarter of the memory (Atari frames are bytes)."""
        self.n_runs = n_runs
        self.capacity = capacity
        if obs_dtype is None:
            obs_dtype = torch.int64 if discrete_obs else torch.float32
        shape = (n_runs, capacity) if discrete_obs else (n_runs, capacity, *obs_shape)
        self.obs = torch.zeros(shape, dtype=obs_dtype, device=device)
        self.next_obs = torch.zeros(shape, dtype=obs_dtype, device=device)
        self.actions = torch.zeros((n_runs, capacity), dtype=torch.int64, device=device)
        self.rewards = torch.zeros((n_runs, capacity), dtype=torch.float32, device=device)
        self.terminated = torch.zeros((n_runs, capacity), dtype=torch.float32, device=device)
        self.pos = 0
        self.size = 0

    def add(self, obs, actions, rewards, next_obs, terminated) -> None:
        """Add one transition per run. ``terminated`` excludes truncation: a time-limit end
        still bootstraps from ``next_obs`` (the true final observation)."""
        p = self.pos
        self.obs[:, p] = obs
        self.next_obs[:, p] = next_obs
        self.actions[:, p] = actions
        self.rewards[:, p] = rewards
        self.terminated[:, p] = terminated
        self.pos = (p + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator):
        """Uniform indices per run: returns tensors shaped (R, B, ...)."""
        idx = torch.randint(0, self.size, (self.n_runs, batch_size), generator=generator)
        idx = idx.to(self.actions.device)

        def take(x: torch.Tensor) -> torch.Tensor:
            if x.dim() == 2:
                return x.gather(1, idx)
            flat = idx.view(*idx.shape, *([1] * (x.dim() - 2))).expand(-1, -1, *x.shape[2:])
            return x.gather(1, flat)

        return (take(self.obs), take(self.actions), take(self.rewards), take(self.next_obs),
                take(self.terminated))

    def state_dict(self) -> dict:
        return {k: getattr(self, k) for k in
                ("obs", "next_obs", "actions", "rewards", "terminated")} | {
            "pos": torch.tensor(self.pos), "size": torch.tensor(self.size)}

    def load_state_dict(self, sd: dict) -> None:
        """Restore, possibly into a larger buffer (a resumed run asked for more steps): the
        saved transitions go to the same slots, which is exact while the saved buffer had not
        wrapped around."""
        old_cap = sd["actions"].shape[1]
        pos, size = int(sd["pos"]), int(sd["size"])
        require(old_cap <= self.capacity, f"checkpoint replay holds {old_cap} slots, more than "
                f"this run's capacity {self.capacity}")
        require(old_cap == self.capacity or size < old_cap or pos == 0,
                "cannot grow a replay buffer that has wrapped around; resume with the same steps")
        for k in ("obs", "next_obs", "actions", "rewards", "terminated"):
            getattr(self, k)[:, :old_cap].copy_(sd[k])
        self.size = size
        self.pos = size % self.capacity if old_cap != self.capacity else pos
