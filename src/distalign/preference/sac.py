"""Soft actor-critic (Haarnoja et al. 2018) as in B-Pref's ``agent/sac.py``: PEBBLE's learner.

Tanh-squashed diagonal Gaussian actor, double-Q critic with a Polyak target, learnable
temperature with target entropy -|A|, orthogonal initialisation. The schedule that drives it
(one update per env step, batched after each episode) is :mod:`distalign.preference.pebble`'s;
see docs/algorithms/preference.md#pebble.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

if TYPE_CHECKING:
    from distalign.preference.pebble import PebbleConfig


def mlp(d_in: int, hidden: int, d_out: int, depth: int, activation: type[nn.Module]
         ) -> nn.Sequential:
    """``depth`` hidden layers of width ``hidden`` (B-Pref's ``mlp``/``gen_net`` shape)."""
    layers: list[nn.Module] = []
    for _ in range(depth):
        layers += [nn.Linear(d_in, hidden), activation()]
        d_in = hidden
    layers.append(nn.Linear(d_in, d_out))
    return nn.Sequential(*layers)


def orthogonal_init(module: nn.Module) -> None:
    """B-Pref's ``weight_init``: orthogonal weights, zero biases (SAC networks only)."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight)
            nn.init.zeros_(m.bias)


def n_params(*modules: nn.Module) -> int:
    """Number of parameters of ``modules`` together (the size tables of App. C.4.5)."""
    return sum(p.numel() for m in modules for p in m.parameters())


class SquashedGaussianActor(nn.Module):
    """B-Pref's ``DiagGaussianActor``: a = tanh(u), u ~ N(mu(s), diag sigma(s)^2).

    The trunk outputs (mu, raw); log sigma = lo + (hi - lo) (tanh(raw) + 1) / 2 lies in
    ``log_std_bounds``. log pi(a|s) includes the tanh Jacobian in the stable form
    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, depth: int,
                 log_std_bounds: tuple[float, float]) -> None:
        super().__init__()
        self.trunk = mlp(obs_dim, hidden, 2 * act_dim, depth, nn.ReLU)
        self.log_std_min, self.log_std_max = (float(b) for b in log_std_bounds)
        orthogonal_init(self)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, log_std), each (..., act_dim); mu is the pre-squash mean."""
        mu, raw = self.trunk(obs).chunk(2, dim=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (
            torch.tanh(raw) + 1.0)
        return mu, log_std

    def rsample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action (..., act_dim) and its log-density (...,)."""
        mu, log_std = self(obs)
        eps = torch.randn_like(mu)
        u = mu + log_std.exp() * eps
        log_prob = (-0.5 * eps**2 - log_std - 0.5 * math.log(2 * math.pi)
                    - 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
        return torch.tanh(u), log_prob


class DoubleQCritic(nn.Module):
    """Two independent Q(s, a) MLPs (B-Pref's ``DoubleQCritic``)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, depth: int) -> None:
        super().__init__()
        self.q1 = mlp(obs_dim + act_dim, hidden, 1, depth, nn.ReLU)
        self.q2 = mlp(obs_dim + act_dim, hidden, 1, depth, nn.ReLU)
        orthogonal_init(self)

    def forward(self, obs: torch.Tensor, act: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        sa = torch.cat([obs, act], dim=-1)
        return self.q1(sa)[..., 0], self.q2(sa)[..., 0]


class DeterministicPolicy:
    """The actor's evaluation policy: ``act(obs) = tanh(mu(obs))`` (B-Pref ``sample=False``).

    It wraps the live actor: use it inside the ``on_eval`` callback, do not keep it."""

    def __init__(self, actor: SquashedGaussianActor, device: torch.device) -> None:
        self.actor, self.device = actor, device

    def act(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        with torch.no_grad():
            mu, _ = self.actor(torch.as_tensor(np.asarray(obs, np.float32), device=self.device))
        return torch.tanh(mu).cpu().numpy()


class SAC:
    """Soft actor-critic exactly as B-Pref's ``SACAgent`` (docs/algorithms/preference.md#pebble)."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: PebbleConfig,
                 device: str | torch.device = "cpu") -> None:
        self.cfg, self.device = cfg, torch.device(device)
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.actor = SquashedGaussianActor(obs_dim, act_dim, cfg.hidden, cfg.depth,
                                           cfg.log_std_bounds).to(self.device)
        self._new_critic()
        self.log_alpha = torch.tensor(math.log(cfg.init_temperature), device=self.device,
                                      requires_grad=True)
        self.target_entropy = -float(act_dim)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr)

    def _new_critic(self) -> None:
        cfg = self.cfg
        self.critic = DoubleQCritic(self.obs_dim, self.act_dim, cfg.hidden,
                                    cfg.depth).to(self.device)
        # B-Pref instantiates the target as a second network, then copies the weights
        self.critic_target = DoubleQCritic(self.obs_dim, self.act_dim, cfg.hidden,
                                           cfg.depth).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)

    def reset_critic(self) -> None:
        """Fresh critic, target and critic optimiser (PEBBLE after pre-training)."""
        self._new_critic()

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    def update_critic(self, obs: torch.Tensor, act: torch.Tensor, reward: torch.Tensor,
                      next_obs: torch.Tensor) -> float:
        """One step on sum_i (Q_i(s, a) - y)^2, y = r + gamma (min_i Q'_i(s', a') - alpha
        log pi(a'|s')), a' ~ pi(.|s'). No terminal masks: MetaWorld episodes only truncate."""
        with torch.no_grad():
            next_act, next_logp = self.actor.rsample(next_obs)
            tq1, tq2 = self.critic_target(next_obs, next_act)
            target = reward + self.cfg.discount * (torch.min(tq1, tq2)
                                                   - self.alpha * next_logp)
        q1, q2 = self.critic(obs, act)
        loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.critic_opt.zero_grad()
        loss.backward()
        self.critic_opt.step()
        return float(loss.detach())

    def update_actor_and_alpha(self, obs: torch.Tensor) -> None:
        """Actor: min E[alpha log pi(a|s) - min_i Q_i(s, a)]; temperature:
        min E[alpha (-log pi - target_entropy)] (when learnable)."""
        self.critic.requires_grad_(False)  # B-Pref's critic weight gradients are discarded
        act, logp = self.actor.rsample(obs)
        q1, q2 = self.critic(obs, act)
        loss = (self.alpha.detach() * logp - torch.min(q1, q2)).mean()
        self.actor_opt.zero_grad()
        loss.backward()
        self.actor_opt.step()
        self.critic.requires_grad_(True)
        if self.cfg.learnable_temperature:
            alpha_loss = (self.alpha * (-logp - self.target_entropy).detach()).mean()
            self.alpha_opt.zero_grad()
            alpha_loss.backward()
            self.alpha_opt.step()

    @torch.no_grad()
    def soft_update(self) -> None:
        tau = self.cfg.critic_tau
        for p, tp in zip(self.critic.parameters(), self.critic_target.parameters(),
                         strict=True):
            tp.copy_(tau * p + (1.0 - tau) * tp)

    def update(self, obs: torch.Tensor, act: torch.Tensor, reward: torch.Tensor,
               next_obs: torch.Tensor, step: int) -> None:
        """B-Pref's ``update`` at env step ``step`` (one gradient update)."""
        self.update_critic(obs, act, reward, next_obs)
        if step % self.cfg.actor_update_freq == 0:
            self.update_actor_and_alpha(obs)
        if step % self.cfg.critic_target_update_freq == 0:
            self.soft_update()

    def act(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Exploration: ``(tanh(mu + sigma eps), mu)`` with eps from ``rng`` (float32)."""
        with torch.no_grad():
            mu, log_std = self.actor(torch.as_tensor(obs, dtype=torch.float32,
                                                     device=self.device))
        mu_np = mu.cpu().numpy().astype(np.float64)
        std = np.exp(log_std.cpu().numpy().astype(np.float64))
        action = np.tanh(mu_np + std * rng.standard_normal(mu_np.shape))
        return action.astype(np.float32), mu_np.astype(np.float32)

    def policy(self) -> DeterministicPolicy:
        return DeterministicPolicy(self.actor, self.device)

    def n_parameters(self) -> dict[str, int]:
        return {"actor": n_params(self.actor), "critic": n_params(self.critic),
                "critic_target": n_params(self.critic_target), "log_alpha": 1}

    def state_dict(self) -> dict[str, Any]:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                "log_alpha": self.log_alpha.detach().clone(),
                "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(),
                "alpha_opt": self.alpha_opt.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])
