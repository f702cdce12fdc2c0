"""P-IQL: a Bradley-Terry reward model, then Implicit Q-Learning on the relabelled data.

The reward-based baseline of §5.3.1 (Hejna & Sadigh 2023, after Kostrikov et al. 2022):
1. r_phi(s, a) is fit to the preferences by the score-based model of §5.1.1 with the partial
   return as the score: P[zeta+ > zeta-] = sigma(sum_t r_phi(s+_t, a+_t) - r_phi(s-_t, a-_t)).
2. IQL learns V by expectile regression of Q (expectile tau), Q by TD on r_phi + gamma V(s'),
   and the Gaussian actor by advantage-weighted regression exp(beta (Q - V)) log pi(a|s).
   The targets use Polyak-averaged twin Q networks.
Transitions (s_t, a_t, s_{t+1}) come from consecutive steps inside each segment. The 250-step
protocol has no terminal states, so nothing is masked.

Table C.3 gives gamma = 1 for every method. For IQL's TD targets that does not converge, so
gamma = 0.99 (IQL's and CPL's P-IQL value) is the default, and the choice is documented here.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from distalign.errors import require
from distalign.preference import losses as L
from distalign.preference.data import DensePairs, PreferenceSet, SegmentSet
from distalign.preference.gaussian import GaussianPolicy, sample_pairs
from distalign.validation import check_config


@dataclass(frozen=True)
class PIQLConfig:
    hidden: tuple[int, ...] = (256, 256)
    log_std: float = -1.5
    lr: float = 1e-4
    batch: int = 96  # pairs for the reward model
    transition_batch: int = 256
    reward_steps: int = 50_000
    steps: int = 500_000
    gamma: float = 0.99
    expectile: float = 0.7
    beta: float = 3.0
    polyak: float = 0.005
    max_weight: float = 100.0

    def __post_init__(self) -> None:
        check_config(self)
        require(self.lr > 0 and self.batch >= 1 and self.transition_batch >= 1,
                "lr must be > 0 and batch sizes >= 1")
        require(self.reward_steps >= 0 and self.steps >= 0, "step counts must be >= 0")
        require(0 <= self.gamma < 1, f"gamma must be in [0, 1), got {self.gamma}")
        require(0.5 <= self.expectile < 1, f"expectile must be in [0.5, 1), got "
                                           f"{self.expectile}")
        require(self.beta > 0 and 0 < self.polyak <= 1, "beta > 0 and polyak in (0, 1]")

    def replace(self, **kw) -> PIQLConfig:
        return dataclasses.replace(self, **kw)


def _mlp(d_in: int, hidden: tuple[int, ...], d_out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(d_in, h), nn.ReLU()]
        d_in = h
    layers.append(nn.Linear(d_in, d_out))
    return nn.Sequential(*layers)


def expectile_loss(diff: torch.Tensor, tau: float) -> torch.Tensor:
    """|tau - 1{diff < 0}| diff^2, mean: IQL's asymmetric L2 (Kostrikov et al. 2022, Eq. 5)."""
    weight = torch.where(diff < 0, 1.0 - tau, tau)
    return (weight * diff**2).mean()


class PIQL:
    """Reward model, twin Q, V and the actor; ``fit`` runs both phases."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: PIQLConfig):
        self.cfg = cfg
        self.reward = _mlp(obs_dim + act_dim, cfg.hidden, 1)
        self.q = nn.ModuleList([_mlp(obs_dim + act_dim, cfg.hidden, 1) for _ in range(2)])
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.v = _mlp(obs_dim, cfg.hidden, 1)
        self.policy = GaussianPolicy(obs_dim, act_dim, cfg.hidden, cfg.log_std)

    def r(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.reward(torch.cat([obs, act], -1))[..., 0]

    def fit(self, segments: SegmentSet, pairs: DensePairs | PreferenceSet, seed: int,
            on_eval=None, eval_every: int = 5_000) -> PIQL:
        """Both phases; ``on_eval(step, policy)`` every ``eval_every`` steps (reward-model
        steps included in the count)."""
        require(not segments.discrete_actions and not segments.discrete_obs,
                "P-IQL here needs continuous observations and actions")
        require(segments.length >= 2, "P-IQL needs segments of at least 2 steps (transitions)")
        cfg = self.cfg
        torch.manual_seed(seed)
        rng = np.random.default_rng(seed)
        obs = torch.from_numpy(np.array(segments.obs, dtype=np.float32))
        act = torch.from_numpy(np.array(segments.actions, dtype=np.float32))
        opt = torch.optim.Adam(self.reward.parameters(), lr=cfg.lr)
        for _ in range(cfg.reward_steps):  # phase 1: Bradley-Terry on partial returns
            ps = sample_pairs(pairs, rng, cfg.batch)
            f, s2 = torch.from_numpy(np.array(ps.first)), torch.from_numpy(np.array(ps.second))
            y = torch.from_numpy(np.array(ps.label, dtype=np.float32))
            logits = self.r(obs[f], act[f]).sum(-1) - self.r(obs[s2], act[s2]).sum(-1)
            loss = L.preference_loss(logits, y)
            opt.zero_grad()
            loss.backward()
            opt.step()
        step = cfg.reward_steps
        s, a, s_next = obs[:, :-1].reshape(-1, obs.shape[-1]), act[:, :-1].reshape(
            -1, act.shape[-1]), obs[:, 1:].reshape(-1, obs.shape[-1])
        with torch.no_grad():
            rew = self.r(s, a)
        opt_q = torch.optim.Adam(self.q.parameters(), lr=cfg.lr)
        opt_v = torch.optim.Adam(self.v.parameters(), lr=cfg.lr)
        opt_pi = torch.optim.Adam(self.policy.parameters(), lr=cfg.lr)
        n = s.shape[0]
        for _ in range(cfg.steps):  # phase 2: IQL on the relabelled transitions
            idx = torch.from_numpy(rng.integers(0, n, size=cfg.transition_batch))
            sb, ab, nb, rb = s[idx], a[idx], s_next[idx], rew[idx]
            sa = torch.cat([sb, ab], -1)
            with torch.no_grad():
                q_t = torch.min(self.q_target[0](sa), self.q_target[1](sa))[..., 0]
            v = self.v(sb)[..., 0]
            loss_v = expectile_loss(q_t - v, cfg.expectile)
            opt_v.zero_grad()
            loss_v.backward()
            opt_v.step()
            with torch.no_grad():
                target = rb + cfg.gamma * self.v(nb)[..., 0]
            loss_q = sum(((qn(sa)[..., 0] - target) ** 2).mean() for qn in self.q)
            opt_q.zero_grad()
            loss_q.backward()
            opt_q.step()
            with torch.no_grad():
                adv = q_t - self.v(sb)[..., 0]
                w = torch.exp(cfg.beta * adv).clamp(max=cfg.max_weight)
                for p, pt in zip(self.q.parameters(), self.q_target.parameters(),
                                 strict=True):
                    pt.mul_(1 - cfg.polyak).add_(cfg.polyak * p)
            loss_pi = -(w * self.policy.log_prob(sb, ab)).mean()
            opt_pi.zero_grad()
            loss_pi.backward()
            opt_pi.step()
            step += 1
            if on_eval is not None and step % eval_every == 0:
                on_eval(step, self.policy)
        return self

    def n_parameters(self) -> int:
        """All networks P-IQL trains (reward, twin Q, V, actor): Table C.3 counts them."""
        mods = (self.reward, self.q, self.v, self.policy)
        return sum(p.numel() for m in mods for p in m.parameters())
