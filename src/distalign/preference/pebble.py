"""PEBBLE (Lee, Smith & Abbeel 2021), the online preference-RL baseline of §5.3.4 / App. C.4.5.

PEBBLE learns a reward model from a scripted teacher's preferences between pairs of segments
of its own experience and runs SAC on that learned reward. Its pieces, as in the official
B-Pref code (``train_PEBBLE.py``, ``reward_model.py``, ``agent/sac.py``):

1. **Seed steps** (``num_seed_steps``): uniformly random actions, no updates.
2. **Unsupervised pre-training** (``num_unsup_steps``): SAC on the intrinsic reward
   r_int(s) = ||s - s^(k)|| / std, the distance from s to its k-th nearest neighbour among all
   states in the replay buffer (a particle estimate of the state entropy, Liu & Abbeel 2021),
   divided by a running standard deviation (:func:`knn_state_entropy`,
   :class:`RunningMeanStd`). It makes the first queries informative.
3. **Feedback sessions**: at the end of pre-training and then every ``num_interact`` env
   steps while the budget ``max_feedback`` lasts. ``reward_batch`` pairs of length-T windows
   of recent episodes are chosen from ``large_batch x reward_batch`` uniformly drawn
   candidate pairs by the ensemble's disagreement (std over members of P[first > second]) or
   entropy, or uniformly (:func:`select_queries`); the first session is always uniform.
   The teacher (:func:`distalign.preference.teacher.teacher_answers`) labels them.
4. **Reward model**: an ensemble of ``ensemble_size`` MLPs r_hat(s, a) in (-1, 1) (LeakyReLU,
   tanh output) fit by the Bradley-Terry cross-entropy
   P[first > second] = sigma(sum_t r_hat(first_t) - sum_t r_hat(second_t)) over *all* labels
   so far, ``reward_update`` epochs per session, stopping once the training accuracy
   exceeds 0.97 (:class:`RewardEnsemble`).
5. **Relabelling**: after every session the whole replay buffer's rewards are replaced by the
   ensemble-mean r_hat(s, a) ("relabelling experience", PEBBLE's off-policy fix); new
   transitions are stored with the current r_hat.
6. **Critic reset** after the first session, followed by ``reset_update`` SAC updates on the
   relabelled buffer (B-Pref's ``update_after_reset``): the pre-trained critic estimated the
   intrinsic return, the actor is kept.
7. **SAC** (Haarnoja et al. 2018) as in B-Pref: tanh-squashed diagonal Gaussian actor with
   log-std squashed into ``log_std_bounds``, double-Q critic with a Polyak target updated
   every ``critic_target_update_freq`` steps, learnable temperature with target entropy -|A|,
   orthogonal initialisation, one gradient update per env step.

Defaults (:class:`PebbleConfig`) are B-Pref's MetaWorld PEBBLE runs
(``scripts/*/run_PEBBLE.sh``): actor/critic 256 x 3 layers, lr 3e-4, batch 512, alpha_lr
1e-4, init temperature 0.1, 1000 seed + 9000 unsupervised steps, k = 5, feedback every
5000 steps, 50 queries per session up to 10000, segments of 50, 3 members, reward lr 3e-4,
10 reward epochs per session, candidate pool 10 x 50, 100 reset updates, 1M steps.

Deviations from B-Pref, all deliberate:

* **Batched updates after each episode.** :func:`distalign.envs.metaworld.record_episode`
  collects a whole 250-step episode (and its oracle scores) in one call, so the 250 SAC
  updates that B-Pref interleaves with the episode's env steps (``gradient_update=1``) run
  in a batch right after it, each with the schedule B-Pref would use at that env step
  (target update when ``step % critic_target_update_freq == 0`` etc.). The update-to-data
  ratio stays 1; the actor is frozen within an episode (so, e.g., the first post-seed
  episode is collected by the initial actor), and the updates of an episode can sample its
  later transitions. Feedback sessions, evaluations and checkpoints happen at episode
  boundaries, so every schedule length must be a multiple of the 250-step episode.
* **Episodes** are the dissertation's 250-step goal-observable MetaWorld v3 episodes
  (:func:`~distalign.envs.metaworld.make_env`); B-Pref used v2 with 500 steps and
  ``NormalizedBoxEnv`` (a no-op on MetaWorld's [-1, 1] actions).
* **Query windows** are ``record_episode``'s back-to-back windows (random offset per
  episode) rather than one uniformly random start per query; candidate pairs are two
  independently uniform windows among the last ``query_episodes`` episodes (B-Pref's
  ``max_size = 100``), redrawn so that a window is never compared with itself.
* **Oracle score.** ``scorer="reward"`` is B-Pref's partial return; ``"advantage"``
  (default) scores windows by CPL's optimal-advantage sum, the dissertation's teacher.
  The teacher's margin ``scale`` (for the skip/equal thresholds) is B-Pref's "mean return of
  the last 10 episodes x T / episode length", computed from the oracle score: the mean
  window score of the last 10 episodes (its absolute value, since optimal advantages are
  <= 0). B-Pref's later sessions pass ``margin * eps`` to setters that multiply by ``eps``
  again (threshold margin x eps^2; the first session gets margin x eps); we use margin x eps
  throughout (irrelevant for the default oracle teacher, eps = 0).
* **Labels** are P(first) in {0, 0.5, 1} with the binary cross-entropy of
  :func:`~distalign.preference.losses.preference_loss` (= B-Pref's cross-entropy for hard
  labels and its soft loss for "equal" answers with ``label_margin = 0``). Training and
  held-out accuracies count hard labels only.
* **Running std of the intrinsic reward.** B-Pref's ``update_mean_var_count_from_moments``
  has a typo (``mean + delta + n / N`` for ``mean + delta * n / N``): its "running" mean is
  the latest batch's mean plus n/N, and the offsets between consecutive batches (about 1 at
  the first update) leak into the variance. Its std is inflated early (5x after two updates
  for rewards of std 0.1) and, as the mean follows the latest batch, it tracks the recent
  spread rather than the all-time one when the reward drifts. We use the correct parallel
  update (the paper's "running std") by default; ``bpref_running_mean=True`` reproduces
  B-Pref's code.
* **k-NN distances** are computed from the Gram matrix in float64 (fast on CPU) instead of
  explicit differences; the values agree to rounding.
* **Randomness.** Seed-phase actions (B-Pref: ``action_space.sample()``) and the actor's
  exploration noise come from the run's NumPy generator, so a checkpoint (which stores it)
  resumes bit-for-bit; the distributions are unchanged. The actor loss does not compute the
  critic's weight gradients (B-Pref computes and discards them).
* **Evaluation** is the caller's: ``on_eval(env_step, policy)`` every ``eval_every`` env
  steps, with a policy whose ``act(obs)`` is the deterministic tanh(mean) action, B-Pref's
  evaluation action (``experiments.ppl_metaworld.evaluate_success`` takes such a policy).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from scipy.special import entr
from torch import nn

from distalign.envs.metaworld import (
    ACTION_DIM,
    EPISODE_LENGTH,
    ExpertPolicy,
    make_env,
    record_episode,
    resolve_task,
)
from distalign.errors import require
from distalign.integrity import CorruptFile, config_hash, load_checked, save_checked, unfit
from distalign.preference.losses import preference_loss
from distalign.preference.teacher import TeacherConfig, teacher_answers
from distalign.validation import check_config, check_device, check_seed

QUERY_KINDS = ("uniform", "disagreement", "entropy")
SCORERS = ("advantage", "reward")
CHECKPOINT_VERSION = 1
CHECKPOINT_KIND = "PEBBLE checkpoint"
_RESUMABLE_FIELDS = ("total_steps", "checkpoint_every", "device")
"""Config fields a resumed run may change (the rest must match the checkpoint)."""


# --------------------------------------------------------------------------------- config


def _is_int(x: object) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool)


def _int_at_least(value: object, name: str, low: int) -> None:
    require(_is_int(value) and value >= low,
            f"{name} must be an integer >= {low}, got {value!r}")


def _episodes(value: object, name: str, low: int) -> None:
    """A schedule length: a multiple of the episode (updates run at episode boundaries)."""
    require(_is_int(value) and value >= low and value % EPISODE_LENGTH == 0,
            f"{name} must be a multiple of the episode length {EPISODE_LENGTH}, >= {low} "
            f"(PEBBLE's schedule runs at episode boundaries here), got {value!r}")


def _positive(value: object, name: str) -> None:
    require(isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value) and value > 0, f"{name} must be finite and > 0, "
                                                    f"got {value!r}")


@dataclass(frozen=True)
class PebbleConfig:
    """PEBBLE's hyperparameters; defaults are B-Pref's MetaWorld PEBBLE runs.

    SAC: ``hidden`` x ``depth`` ReLU layers for the actor and each Q network; the rest as in
    B-Pref's ``sac.yaml`` with the MetaWorld overrides. Reward model: ``reward_hidden`` x
    ``reward_depth`` LeakyReLU layers, tanh output. ``max_feedback`` counts *asked* queries
    (skipped ones too, B-Pref's ``total_feedback``). ``query`` is B-Pref's ``feed_type``
    0/1/2. ``query_episodes`` is B-Pref's ``max_size`` (recent episodes queries come from).
    The replay capacity is ``total_steps`` (B-Pref: ``replay_buffer_capacity =
    num_train_steps``). Schedule lengths are multiples of the 250-step episode.
    """

    hidden: int = 256
    depth: int = 3
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 1e-4
    init_temperature: float = 0.1
    learnable_temperature: bool = True
    batch: int = 512
    discount: float = 0.99
    critic_tau: float = 0.005
    critic_target_update_freq: int = 2
    actor_update_freq: int = 1
    log_std_bounds: tuple[float, float] = (-5.0, 2.0)
    num_seed_steps: int = 1000
    num_unsup_steps: int = 9000
    topk: int = 5
    num_interact: int = 5000
    reward_batch: int = 50
    max_feedback: int = 10_000
    segment: int = 50
    ensemble_size: int = 3
    reward_hidden: int = 256
    reward_depth: int = 3
    reward_lr: float = 3e-4
    reward_update: int = 10
    reward_train_batch: int = 128
    reward_stop_accuracy: float = 0.97
    large_batch: int = 10
    query: str = "disagreement"
    query_episodes: int = 100
    reset_update: int = 100
    total_steps: int = 1_000_000
    eval_every: int = 10_000
    checkpoint_every: int = 50_000
    scorer: str = "advantage"
    bpref_running_mean: bool = False
    entropy_chunk: int = 10_000
    device: str = "cpu"

    def __post_init__(self) -> None:
        check_config(self)
        require(self.query in QUERY_KINDS, f"unknown query selection {self.query!r}; "
                                           f"choose one of {', '.join(QUERY_KINDS)}")
        require(self.scorer in SCORERS, f"unknown oracle scorer {self.scorer!r}; "
                                        f"choose one of {', '.join(SCORERS)}")
        for name in ("hidden", "depth", "reward_hidden", "reward_depth", "topk",
                     "reward_update", "reward_train_batch", "large_batch", "query_episodes",
                     "critic_target_update_freq", "actor_update_freq", "entropy_chunk"):
            _int_at_least(getattr(self, name), name, 1)
        _int_at_least(self.batch, "batch", 2)  # the running std needs two samples
        _int_at_least(self.reward_batch, "reward_batch (queries per session)", 1)
        _int_at_least(self.max_feedback, "max_feedback (the query budget)", 1)
        _int_at_least(self.reset_update, "reset_update", 0)
        _int_at_least(self.ensemble_size, "ensemble_size", 1)
        require(self.query != "disagreement" or self.ensemble_size >= 2,
                "disagreement sampling needs an ensemble of at least 2 members")
        _int_at_least(self.segment, "segment", 1)
        require(self.segment <= EPISODE_LENGTH,
                f"segment must be <= the episode length {EPISODE_LENGTH}, got {self.segment}")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "reward_lr", "init_temperature"):
            _positive(getattr(self, name), name)
        require(isinstance(self.discount, int | float) and 0 <= self.discount < 1,
                f"discount must be in [0, 1), got {self.discount!r}")
        require(isinstance(self.critic_tau, int | float) and 0 < self.critic_tau <= 1,
                f"critic_tau must be in (0, 1], got {self.critic_tau!r}")
        require(isinstance(self.reward_stop_accuracy, int | float)
                and 0 < self.reward_stop_accuracy <= 1,
                f"reward_stop_accuracy must be in (0, 1], got {self.reward_stop_accuracy!r}")
        for name in ("learnable_temperature", "bpref_running_mean"):
            require(isinstance(getattr(self, name), bool),
                    f"{name} must be True or False, got {getattr(self, name)!r}")
        bounds = self.log_std_bounds
        require(isinstance(bounds, tuple | list) and len(bounds) == 2
                and all(isinstance(b, int | float) and math.isfinite(b) for b in bounds)
                and bounds[0] < bounds[1],
                f"log_std_bounds must be two finite numbers (low, high), low < high, "
                f"got {bounds!r}")
        _episodes(self.num_seed_steps, "num_seed_steps", 0)
        _episodes(self.num_unsup_steps, "num_unsup_steps", 0)
        require(self.num_seed_steps + self.num_unsup_steps >= EPISODE_LENGTH,
                "num_seed_steps + num_unsup_steps must cover at least one episode: the first "
                "feedback session queries the episodes collected before it")
        _episodes(self.num_interact, "num_interact", EPISODE_LENGTH)
        _episodes(self.total_steps, "total_steps", EPISODE_LENGTH)
        _episodes(self.eval_every, "eval_every", EPISODE_LENGTH)
        _episodes(self.checkpoint_every, "checkpoint_every", EPISODE_LENGTH)
        require(isinstance(self.device, str), f"device must be a string, got {self.device!r}")
        check_device(self.device)  # parsable, and present on this machine

    def replace(self, **kw: Any) -> PebbleConfig:
        return dataclasses.replace(self, **kw)

    @property
    def feedback_start(self) -> int:
        """The env step of the first feedback session (end of seed + unsupervised steps)."""
        return self.num_seed_steps + self.num_unsup_steps


# ----------------------------------------------------------------- unsupervised exploration


def knn_state_entropy(x: torch.Tensor, pool: torch.Tensor, k: int, chunk: int = 10_000,
                      self_in_pool: bool = True) -> torch.Tensor:
    """Distance from each row of ``x`` (B, d) to its k-th nearest neighbour in ``pool`` (N, d).

    PEBBLE's state-entropy reward (B-Pref ``compute_state_entropy``): the pool is the whole
    replay buffer, scanned in chunks of ``chunk`` rows, and the batch ``x`` is drawn from it.
    Each point is then in the pool at distance 0, so, like B-Pref's ``kthvalue(k + 1)``, we
    take the (k+1)-th smallest distance: the k-th neighbour *other than the point itself*
    (``self_in_pool=False`` takes the k-th smallest, for queries outside the pool). Only
    one zero is skipped: an exact duplicate of x in the pool counts as a neighbour at 0.

    Squared distances come from the Gram matrix in float64 (|x|^2 + |p|^2 - 2 x.p, clamped
    at 0); a running top-(k+1) over chunks keeps the memory at B x (chunk + k + 1).

    Returns:
        (B,) distances, in ``x``'s dtype.
    """
    require(x.ndim == 2 and pool.ndim == 2 and x.shape[1] == pool.shape[1],
            f"x (B, d) and pool (N, d) must share d, got {tuple(x.shape)} and "
            f"{tuple(pool.shape)}")
    _int_at_least(k, "k", 1)
    _int_at_least(chunk, "chunk", 1)
    order = k + 1 if self_in_pool else k
    require(pool.shape[0] >= order, f"the pool has {pool.shape[0]} points; the k-th "
                                    f"neighbour needs at least {order}")
    xd = x.detach().double()
    sq_x = (xd * xd).sum(1, keepdim=True)
    best: torch.Tensor | None = None
    for start in range(0, pool.shape[0], chunk):
        p = pool[start:start + chunk].detach().to(device=xd.device, dtype=torch.float64)
        d2 = (sq_x + (p * p).sum(1)[None, :] - 2.0 * xd @ p.T).clamp_min_(0.0)
        if best is not None:
            d2 = torch.cat([best, d2], dim=1)
        best = torch.topk(d2, min(order, d2.shape[1]), dim=1, largest=False).values
    assert best is not None
    return best[:, order - 1].sqrt().to(x.dtype)


class RunningMeanStd:
    """Running mean and variance of a scalar stream (Chan et al.'s parallel update).

    B-Pref divides the k-NN reward by the running std of all rewards seen so far
    (``TorchRunningMeanStd``, initial mean 0, variance 1, count 1e-4, unbiased batch
    variance). ``bpref_typo=True`` reproduces B-Pref's mean update ``mean + delta + n/N``.
    """

    def __init__(self, epsilon: float = 1e-4, bpref_typo: bool = False) -> None:
        self.mean, self.var, self.count = 0.0, 1.0, float(epsilon)
        self.bpref_typo = bool(bpref_typo)

    def update(self, x: torch.Tensor | np.ndarray) -> None:
        """Fold in a batch of values (any shape; all elements count)."""
        v = torch.as_tensor(x).detach().double().reshape(-1)
        n = int(v.numel())
        if n == 0:
            return
        batch_mean = float(v.mean())
        batch_var = float(v.var()) if n > 1 else 0.0
        delta = batch_mean - self.mean
        total = self.count + n
        if self.bpref_typo:
            self.mean = self.mean + delta + n / total
        else:
            self.mean = self.mean + delta * n / total
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.var = m2 / total
        self.count = total

    @property
    def std(self) -> float:
        return math.sqrt(self.var)

    def state_dict(self) -> dict[str, float]:
        return {"mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, state: dict[str, float]) -> None:
        self.mean, self.var, self.count = (float(state[k]) for k in ("mean", "var", "count"))


# ------------------------------------------------------------------------ networks


def _mlp(d_in: int, hidden: int, d_out: int, depth: int, activation: type[nn.Module]
         ) -> nn.Sequential:
    """``depth`` hidden layers of width ``hidden`` (B-Pref's ``mlp``/``gen_net`` shape)."""
    layers: list[nn.Module] = []
    for _ in range(depth):
        layers += [nn.Linear(d_in, hidden), activation()]
        d_in = hidden
    layers.append(nn.Linear(d_in, d_out))
    return nn.Sequential(*layers)


def _orthogonal_init(module: nn.Module) -> None:
    """B-Pref's ``weight_init``: orthogonal weights, zero biases (SAC networks only)."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight)
            nn.init.zeros_(m.bias)


def _n_params(*modules: nn.Module) -> int:
    return sum(p.numel() for m in modules for p in m.parameters())


class RewardEnsemble(nn.Module):
    """PEBBLE's reward model: ``size`` independent MLPs r_hat_m(s, a) in (-1, 1).

    Each member is ``depth`` x ``hidden`` LeakyReLU layers and a tanh output (B-Pref's
    ``gen_net`` with ``activation=tanh``, PyTorch's default initialisation); one Adam
    optimiser (``self.opt``) trains all members on the sum of their losses. Segments are
    (B, T, obs_dim + act_dim) tensors of concatenated state-action pairs.
    """

    def __init__(self, obs_dim: int, act_dim: int, size: int = 3, hidden: int = 256,
                 depth: int = 3, lr: float = 3e-4, device: str | torch.device = "cpu") -> None:
        super().__init__()
        _int_at_least(size, "ensemble size", 1)
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.members = nn.ModuleList([
            nn.Sequential(_mlp(obs_dim + act_dim, hidden, 1, depth, nn.LeakyReLU), nn.Tanh())
            for _ in range(size)])
        self.to(device)
        self.opt = torch.optim.Adam(self.parameters(), lr=lr)

    @property
    def size(self) -> int:
        return len(self.members)

    def reward_sa(self, sa: torch.Tensor) -> torch.Tensor:
        """(M, ...) r_hat of every member at state-action rows ``sa`` (..., obs_dim+act_dim)."""
        return torch.stack([m(sa)[..., 0] for m in self.members])

    def reward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """(M, ...) r_hat_m(obs, act) for obs (..., obs_dim) and act (..., act_dim)."""
        return self.reward_sa(torch.cat([obs, act], dim=-1))

    @torch.no_grad()
    def mean_reward(self, obs: torch.Tensor, act: torch.Tensor, chunk: int = 10_000
                    ) -> torch.Tensor:
        """(N,) the ensemble mean r_hat(s, a) that PEBBLE stores in the replay (rows of obs)."""
        sa = torch.cat([obs, act], dim=-1)
        if sa.shape[0] == 0:
            return sa.new_zeros(0)
        return torch.cat([self.reward_sa(sa[i:i + chunk]).mean(0)
                          for i in range(0, sa.shape[0], chunk)])

    def logits(self, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
        """(M, B) Bradley-Terry logits sum_t r_hat_m(first_t) - sum_t r_hat_m(second_t)."""
        return self.reward_sa(first).sum(-1) - self.reward_sa(second).sum(-1)

    @torch.no_grad()
    def preference_probs(self, first: torch.Tensor, second: torch.Tensor,
                         chunk: int = 1024) -> np.ndarray:
        """(M, B) float64 P_m[first > second] per member (B-Pref ``p_hat_member``)."""
        out = [torch.sigmoid(self.logits(first[i:i + chunk], second[i:i + chunk]))
               for i in range(0, first.shape[0], chunk)]
        if not out:
            return np.zeros((self.size, 0))
        return torch.cat(out, dim=1).double().cpu().numpy()

    def train_epochs(self, first: torch.Tensor, second: torch.Tensor, labels: torch.Tensor,
                     epochs: int, batch: int, rng: np.random.Generator,
                     stop_accuracy: float = 0.97) -> list[float]:
        """B-Pref's ``train_reward`` called up to ``epochs`` times.

        Each epoch is one pass over all N labelled pairs, each member in its own random
        order, minibatches of ``batch`` pairs; the loss is the sum over members of
        :func:`preference_loss` (labels y = P(first) in [0, 1]). Training stops after the
        first epoch whose running training accuracy (mean over members and hard labels,
        measured on the minibatches as they are trained) exceeds ``stop_accuracy``.

        Returns:
            the training accuracy of each epoch run (NaN when every label is 0.5).
        """
        n = int(labels.shape[0])
        require(n >= 1 and first.shape[0] == n and second.shape[0] == n,
                "train_epochs needs N >= 1 pairs with N labels")
        y_all = labels.to(dtype=torch.float32)
        hard_all = y_all != 0.5
        accuracies: list[float] = []
        for _ in range(int(epochs)):
            perms = [torch.as_tensor(rng.permutation(n), device=first.device)
                     for _ in range(self.size)]
            correct, counted = 0, 0
            for b0 in range(0, n, batch):
                loss = first.new_zeros(())
                for m, member in enumerate(self.members):
                    idx = perms[m][b0:b0 + batch]
                    y = y_all[idx]
                    logit = member(first[idx])[..., 0].sum(-1) - member(second[idx])[..., 0].sum(-1)
                    loss = loss + preference_loss(logit, y)
                    with torch.no_grad():
                        hard = hard_all[idx]
                        correct += int(((logit > 0) == (y > 0.5))[hard].sum())
                        counted += int(hard.sum())
                self.opt.zero_grad()
                loss.backward()
                self.opt.step()
            accuracy = correct / counted if counted else math.nan
            accuracies.append(accuracy)
            if accuracy > stop_accuracy:
                break
        return accuracies

    def n_parameters(self) -> int:
        return _n_params(self)


def select_queries(kind: str, probs: np.ndarray | None, n: int, rng: np.random.Generator,
                   pool_size: int | None = None) -> np.ndarray:
    """Indices of the ``n`` candidate pairs to ask, by B-Pref's sampling schemes.

    Args:
        kind: ``"uniform"`` (n distinct candidates at random), ``"disagreement"`` (the n
            largest std over members of P_m[first > second], B-Pref ``disagreement_sampling``)
            or ``"entropy"`` (the n largest mean over members of the binary entropy
            H(P_m), B-Pref ``entropy_sampling`` via ``get_entropy``; it averages the
            members' entropies rather than taking the entropy of the mean P).
        probs: (M, C) P_m[first > second] of each member for the C candidates (may be None
            for ``uniform`` when ``pool_size`` is given).
        n: how many to pick, <= C.

    Returns:
        (n,) int64 indices into the candidates, distinct; ties break towards the lower index.
    """
    require(kind in QUERY_KINDS, f"unknown query selection {kind!r}; choose one of "
                                 f"{', '.join(QUERY_KINDS)}")
    if probs is not None:
        probs = np.asarray(probs, dtype=np.float64)
        require(probs.ndim == 2, f"probs must be (members, candidates), got {probs.shape}")
        pool_size = probs.shape[1]
    require(pool_size is not None, "select_queries needs probs or pool_size")
    _int_at_least(n, "number of queries", 0)
    require(n <= pool_size, f"cannot pick {n} queries from {pool_size} candidates")
    if kind == "uniform":
        return rng.choice(int(pool_size), size=int(n), replace=False).astype(np.int64)
    require(probs is not None, f"{kind} sampling needs the members' probabilities")
    if kind == "disagreement":
        score = probs.std(axis=0)
    else:
        score = (entr(probs) + entr(1.0 - probs)).mean(axis=0)
    return np.argsort(-score, kind="stable")[:n].astype(np.int64)


class SquashedGaussianActor(nn.Module):
    """B-Pref's ``DiagGaussianActor``: a = tanh(u), u ~ N(mu(s), diag sigma(s)^2).

    The trunk outputs (mu, raw); log sigma = lo + (hi - lo) (tanh(raw) + 1) / 2 lies in
    ``log_std_bounds``. log pi(a|s) includes the tanh Jacobian in the stable form
    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, depth: int,
                 log_std_bounds: tuple[float, float]) -> None:
        super().__init__()
        self.trunk = _mlp(obs_dim, hidden, 2 * act_dim, depth, nn.ReLU)
        self.log_std_min, self.log_std_max = (float(b) for b in log_std_bounds)
        _orthogonal_init(self)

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
        self.q1 = _mlp(obs_dim + act_dim, hidden, 1, depth, nn.ReLU)
        self.q2 = _mlp(obs_dim + act_dim, hidden, 1, depth, nn.ReLU)
        _orthogonal_init(self)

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
    """Soft actor-critic exactly as B-Pref's ``SACAgent`` (see the module docstring)."""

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
        return {"actor": _n_params(self.actor), "critic": _n_params(self.critic),
                "critic_target": _n_params(self.critic_target), "log_alpha": 1}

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


# ------------------------------------------------------------------------ buffers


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


# ------------------------------------------------------------------------ the learner


class Pebble:
    """One PEBBLE run's whole state and its steps; :func:`train_pebble` drives it.

    ``advance()`` runs one episode boundary to the next: a feedback session if one is due,
    one episode, then the episode's 250 updates. ``step`` counts env steps.
    """

    def __init__(self, task: str, cfg: PebbleConfig, teacher: TeacherConfig, seed: int
                 ) -> None:
        require(isinstance(cfg, PebbleConfig), "cfg must be a PebbleConfig")
        require(isinstance(teacher, TeacherConfig), "teacher_cfg must be a TeacherConfig")
        require(_is_int(seed), f"seed must be an integer, got {seed!r}")
        self.device = torch.device(cfg.device)
        require(self.device.type != "cuda" or torch.cuda.is_available(),
                f"device {cfg.device!r} asked for but CUDA is not available")
        self.task, self.cfg, self.teacher, self.seed = resolve_task(task), cfg, teacher, int(seed)
        torch.manual_seed(self.seed)
        self.rng = np.random.default_rng(self.seed)
        self.env = make_env(self.task, self.seed)
        self.scratch, self.expert = None, None
        if cfg.scorer == "advantage":  # the oracle's V* rollouts run in a separate env
            self.scratch = make_env(self.task, self.seed + 1_000_003)
            self.expert = ExpertPolicy(self.task)
        obs_dim = int(self.env.observation_space.shape[0])
        self.obs_dim = obs_dim
        self.sac = SAC(obs_dim, ACTION_DIM, cfg, self.device)
        self.reward_model = RewardEnsemble(obs_dim, ACTION_DIM, cfg.ensemble_size,
                                           cfg.reward_hidden, cfg.reward_depth, cfg.reward_lr,
                                           self.device)
        self.replay = ReplayBuffer(obs_dim, ACTION_DIM, cfg.total_steps, self.device)
        self.labels = LabelBuffer(cfg.max_feedback, cfg.segment, obs_dim + ACTION_DIM,
                                  self.device)
        self.windows: deque[tuple[torch.Tensor, np.ndarray]] = deque(maxlen=cfg.query_episodes)
        self.recent_scores: deque[float] = deque(maxlen=10)
        self.ent_stats = RunningMeanStd(bpref_typo=cfg.bpref_running_mean)
        self.step = 0
        self.total_feedback = 0
        self.labeled_feedback = 0
        self.seconds = 0.0
        self.history: dict[str, list] = {k: [] for k in (
            "eval_steps", "eval_success", "feedback", "session_steps", "session_asked",
            "session_kept", "label_accuracy", "train_accuracy", "reward_epochs")}
        self.on_session: Callable[[dict[str, Any]], None] | None = None

    # ------------------------------------------------------------------ schedule
    def session_due(self) -> bool:
        """B-Pref's rule at the current step: the first session at the end of pre-training,
        then every ``num_interact`` steps while fewer than ``max_feedback`` queries were
        asked."""
        s0, step = self.cfg.feedback_start, self.step
        if step < s0:
            return False
        if step == s0:
            return True
        return ((step - s0) % self.cfg.num_interact == 0
                and self.total_feedback < self.cfg.max_feedback)

    def advance(self) -> None:
        """Session (if due), one episode, then its ``EPISODE_LENGTH`` updates."""
        if self.session_due():
            self.feedback_session(first=self.step == self.cfg.feedback_start)
        self.collect_episode()
        start = self.step
        self.step += EPISODE_LENGTH
        for s in range(start, start + EPISODE_LENGTH):
            self._update(s)

    # ------------------------------------------------------------------ experience
    def collect_episode(self) -> None:
        """One episode with the current actor (random actions during the seed steps); its
        transitions go to the replay with the current r_hat, its windows to the query pool."""
        cfg = self.cfg
        if self.step < cfg.num_seed_steps:
            def act(obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
                return rng.uniform(-1.0, 1.0, ACTION_DIM), np.zeros(ACTION_DIM)
        else:
            act = self.sac.act
        ep = record_episode(self.env, act, self.rng, cfg.segment, cfg.scorer,
                            self.scratch, self.expert)
        dev = self.device
        obs = torch.as_tensor(ep["obs"], device=dev)
        actions = torch.as_tensor(ep["actions"], device=dev)
        next_obs = torch.as_tensor(ep["next_obs"], device=dev)
        self.replay.add(obs, actions, self.reward_model.mean_reward(obs, actions), next_obs)
        idx = torch.as_tensor(ep["starts"][:, None] + np.arange(cfg.segment)[None, :],
                              device=dev)
        self.windows.append((torch.cat([obs, actions], dim=-1)[idx],
                             np.asarray(ep["terms"], dtype=np.float64)))
        self.recent_scores.append(float(np.asarray(ep["terms"]).sum(1).mean()))

    def _batch(self) -> tuple[torch.Tensor, ...]:
        return self.replay.sample(self.rng.integers(0, self.replay.n, size=self.cfg.batch))

    def _update(self, s: int) -> None:
        """The gradient update B-Pref makes at env step ``s``."""
        cfg = self.cfg
        if s == cfg.feedback_start:
            return  # the reset updates of the first session stand in for this step's update
        if s > cfg.feedback_start:
            self.sac.update(*self._batch(), step=s)
        elif s > cfg.num_seed_steps:
            obs, act, _, next_obs = self._batch()
            ent = knn_state_entropy(obs, self.replay.obs[:self.replay.n], cfg.topk,
                                    chunk=cfg.entropy_chunk)
            self.ent_stats.update(ent)
            self.sac.update(obs, act, ent / self.ent_stats.std, next_obs, step=s)

    # ------------------------------------------------------------------ feedback
    def feedback_session(self, first: bool = False) -> dict[str, Any]:
        """Ask the teacher, train the ensemble, relabel the replay (B-Pref ``learn_reward`` +
        ``relabel_with_predictor``); after the first session also reset the critic and run
        ``reset_update`` updates. Returns (and passes to ``on_session``) a summary."""
        cfg = self.cfg
        asked = min(cfg.reward_batch, cfg.max_feedback - self.total_feedback)
        require(asked >= 1, "the feedback budget is spent")
        require(len(self.windows) > 0, "no episodes to query yet")
        sa = torch.cat([w[0] for w in self.windows])
        terms = np.concatenate([w[1] for w in self.windows])
        n_windows = sa.shape[0]
        require(n_windows >= 2, "a feedback session needs at least two windows to compare "
                                "(use a shorter segment or more steps before feedback)")
        kind = "uniform" if first else cfg.query
        pool = asked if kind == "uniform" else asked * cfg.large_batch
        i = self.rng.integers(0, n_windows, size=pool)
        j = (i + 1 + self.rng.integers(0, n_windows - 1, size=pool)) % n_windows
        if kind != "uniform":
            probs = self.reward_model.preference_probs(sa[i], sa[j])
            chosen = select_queries(kind, probs, asked, self.rng)
            i, j = i[chosen], j[chosen]
        # B-Pref's margin: mean return of the last 10 episodes x T / 250, from the oracle score
        scale = abs(float(np.mean(self.recent_scores))) if self.recent_scores else 0.0
        answers = teacher_answers(self.teacher, terms[i], terms[j], self.rng, scale=scale,
                                  telescoped=cfg.scorer == "advantage")
        self.total_feedback += asked
        kept = np.flatnonzero(answers.kept)
        y = answers.label[kept]
        accuracy = math.nan
        if kept.size:
            first_sa, second_sa = sa[i[kept]], sa[j[kept]]
            p = self.reward_model.preference_probs(first_sa, second_sa).mean(0)
            hard = y != 0.5
            if hard.any():
                accuracy = float(np.mean((p[hard] > 0.5) == (y[hard] > 0.5)))
            self.labels.add(first_sa, second_sa,
                            torch.as_tensor(y, dtype=torch.float32, device=self.device))
        self.labeled_feedback += int(kept.size)
        train_acc: list[float] = []
        if self.labels.n > 0:
            train_acc = self.reward_model.train_epochs(
                *self.labels.data(), epochs=cfg.reward_update, batch=cfg.reward_train_batch,
                rng=self.rng, stop_accuracy=cfg.reward_stop_accuracy)
        self.replay.relabel(self.reward_model)
        if first:
            self.sac.reset_critic()
            for index in range(cfg.reset_update):  # B-Pref update_after_reset
                obs, act, rew, next_obs = self._batch()
                self.sac.update_critic(obs, act, rew, next_obs)
                if index % cfg.actor_update_freq == 0:
                    self.sac.update_actor_and_alpha(obs)
                if index % cfg.critic_target_update_freq == 0:
                    self.sac.soft_update()
        info = {"step": self.step, "asked": asked, "kept": int(kept.size),
                "label_accuracy": accuracy,
                "train_accuracy": train_acc[-1] if train_acc else math.nan,
                "reward_epochs": len(train_acc), "total_feedback": self.total_feedback,
                "labeled_feedback": self.labeled_feedback, "query": kind}
        h = self.history
        h["session_steps"].append(self.step)
        h["session_asked"].append(asked)
        h["session_kept"].append(int(kept.size))
        h["label_accuracy"].append(accuracy)
        h["train_accuracy"].append(info["train_accuracy"])
        h["reward_epochs"].append(len(train_acc))
        if self.on_session is not None:
            self.on_session(info)
        return info

    # ------------------------------------------------------------------ evaluation, results
    def evaluate(self, on_eval: Callable[[int, DeterministicPolicy], Any] | None) -> None:
        value = on_eval(self.step, self.sac.policy()) if on_eval is not None else None
        self.history["eval_steps"].append(self.step)
        self.history["eval_success"].append(math.nan if value is None else float(value))
        self.history["feedback"].append(self.total_feedback)

    def n_parameters(self) -> dict[str, int]:
        """Everything PEBBLE trains or keeps: actor, critic, target critic, temperature and
        the reward ensemble."""
        parts = self.sac.n_parameters()
        parts["reward_ensemble"] = self.reward_model.n_parameters()
        return parts

    def results(self) -> dict[str, Any]:
        h = self.history
        parts = self.n_parameters()
        return {
            "eval_steps": np.asarray(h["eval_steps"], dtype=np.int64),
            "eval_success": np.asarray(h["eval_success"], dtype=np.float64),
            "feedback": np.asarray(h["feedback"], dtype=np.int64),
            "session_steps": np.asarray(h["session_steps"], dtype=np.int64),
            "session_asked": np.asarray(h["session_asked"], dtype=np.int64),
            "session_kept": np.asarray(h["session_kept"], dtype=np.int64),
            "label_accuracy": np.asarray(h["label_accuracy"], dtype=np.float64),
            "train_accuracy": np.asarray(h["train_accuracy"], dtype=np.float64),
            "reward_epochs": np.asarray(h["reward_epochs"], dtype=np.int64),
            "total_feedback": self.total_feedback,
            "labeled_feedback": self.labeled_feedback,
            "n_parameters": int(sum(parts.values())),
            "n_parameters_parts": parts,
            "seconds": float(self.seconds),
            "env_steps": self.step,
        }

    # ------------------------------------------------------------------ checkpoints
    def _meta(self) -> dict[str, Any]:
        cfg = {k: v for k, v in dataclasses.asdict(self.cfg).items()
               if k not in _RESUMABLE_FIELDS}
        cfg["log_std_bounds"] = [float(b) for b in self.cfg.log_std_bounds]
        return {"task": self.task, "seed": self.seed, "config": cfg,
                "teacher": dataclasses.asdict(self.teacher)}

    def state_dict(self) -> dict[str, Any]:
        windows = None
        if self.windows:
            windows = {"sa": torch.stack([w[0] for w in self.windows]).cpu(),
                       "terms": torch.from_numpy(np.stack([w[1] for w in self.windows]))}
        state = {
            "version": CHECKPOINT_VERSION, "meta": self._meta(),
            "step": self.step, "total_feedback": self.total_feedback,
            "labeled_feedback": self.labeled_feedback, "seconds": float(self.seconds),
            "sac": self.sac.state_dict(),
            "reward_model": self.reward_model.state_dict(),
            "reward_opt": self.reward_model.opt.state_dict(),
            "ent_stats": self.ent_stats.state_dict(),
            "replay": self.replay.state_dict(), "labels": self.labels.state_dict(),
            "windows": windows, "recent_scores": list(self.recent_scores),
            "history": {k: list(v) for k, v in self.history.items()},
            "rng": self.rng.bit_generator.state,
            "env_rng": self.env.unwrapped.np_random.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
        }
        if self.device.type == "cuda":
            state["cuda_rng"] = torch.cuda.get_rng_state(self.device)
        return state

    def check_state(self, state: dict[str, Any]) -> None:
        """Refuse, in one line saying what differs, a checkpoint of another run or one whose
        counters are out of range."""
        require(state.get("version") == CHECKPOINT_VERSION,
                f"checkpoint version {state.get('version')!r} is not {CHECKPOINT_VERSION}")
        saved, current = state["meta"], self._meta()
        for key in ("task", "seed", "teacher"):
            require(saved[key] == current[key],
                    f"checkpoint was written for {key} {saved[key]!r}, not {current[key]!r}")
        differ = sorted(k for k in set(saved["config"]) | set(current["config"])
                        if saved["config"].get(k) != current["config"].get(k))
        require(not differ, "checkpoint was written with a different PEBBLE config ("
                + ", ".join(f"{k}: {saved['config'].get(k)!r} vs {current['config'].get(k)!r}"
                            for k in differ) + ")")
        require(int(state["step"]) <= self.cfg.total_steps,
                f"checkpoint is at env step {state['step']}, beyond total_steps "
                f"{self.cfg.total_steps}")
        for name in ("step", "total_feedback", "labeled_feedback"):
            require(int(state[name]) >= 0, f"checkpoint counter {name} is {state[name]}, "
                    "below 0")

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.check_state(state)
        self.step = int(state["step"])
        self.total_feedback = int(state["total_feedback"])
        self.labeled_feedback = int(state["labeled_feedback"])
        self.seconds = float(state["seconds"])
        self.sac.load_state_dict(state["sac"])
        self.reward_model.load_state_dict(state["reward_model"])
        self.reward_model.opt.load_state_dict(state["reward_opt"])
        self.ent_stats.load_state_dict(state["ent_stats"])
        self.replay.load_state_dict(state["replay"])
        self.labels.load_state_dict(state["labels"])
        self.windows.clear()
        if state["windows"] is not None:
            for sa, terms in zip(state["windows"]["sa"], state["windows"]["terms"],
                                 strict=True):
                self.windows.append((sa.to(self.device), terms.numpy().copy()))
        self.recent_scores.clear()
        self.recent_scores.extend(float(x) for x in state["recent_scores"])
        self.history = {k: list(v) for k, v in state["history"].items()}
        self.rng.bit_generator.state = state["rng"]
        self.env.unwrapped.np_random.bit_generator.state = state["env_rng"]
        torch.set_rng_state(state["torch_rng"])
        if "cuda_rng" in state and self.device.type == "cuda":
            torch.cuda.set_rng_state(state["cuda_rng"], self.device)


def train_pebble(task: str, cfg: PebbleConfig, teacher_cfg: TeacherConfig, seed: int,
                 on_eval: Callable[[int, DeterministicPolicy], Any] | None = None,
                 checkpoint: str | os.PathLike | None = None,
                 on_session: Callable[[dict[str, Any]], None] | None = None
                 ) -> dict[str, Any]:
    """Run PEBBLE on a MetaWorld ``task`` for ``cfg.total_steps`` env steps.

    Seeding: torch and the run's NumPy generator from ``seed``, the training env from
    ``make_env(task, seed)`` (and the advantage oracle's scratch env from ``seed +
    1_000_003``); evaluate on other seeds (e.g. ``10_000 + seed``).

    ``on_eval(env_step, policy)`` is called every ``cfg.eval_every`` env steps (after that
    step's updates) with a :class:`DeterministicPolicy` (``policy.act(obs)`` = tanh(mean));
    its return value (e.g. a success rate) is recorded as ``eval_success`` (NaN for None).
    ``on_session(info)`` receives each feedback session's summary.

    ``checkpoint``: a file path. The whole state is saved atomically every
    ``cfg.checkpoint_every`` env steps and at the end; if the file exists the run resumes
    from it (with ``total_steps``/``checkpoint_every``/``device`` free to differ, every other
    setting checked) and continues exactly as an uninterrupted run would.

    Returns:
        ``eval_steps``, ``eval_success``, ``feedback`` (queries asked by each evaluation),
        ``session_steps``/``session_asked``/``session_kept``, ``label_accuracy`` (the
        ensemble's accuracy on each session's new hard labels *before* training on them),
        ``train_accuracy`` and ``reward_epochs`` per session (arrays), ``total_feedback``,
        ``labeled_feedback``, ``n_parameters`` (actor + critic + target critic + temperature +
        reward ensemble) with ``n_parameters_parts``, ``seconds`` (wall time, summed over
        resumed calls) and ``env_steps``.
    """
    check_seed(seed)
    started = time.perf_counter()
    run = Pebble(task, cfg, teacher_cfg, seed)
    run.on_session = on_session
    path = None if checkpoint is None else Path(checkpoint)
    ckpt_hash = config_hash(run._meta())
    if path is not None and path.exists():
        state = load_checked(path, CHECKPOINT_KIND, ckpt_hash, map_location="cpu",
                             explain=run.check_state)
        try:
            run.load_state_dict(state)
        except CorruptFile:
            raise
        except (KeyError, RuntimeError, ValueError, TypeError, IndexError,
                AttributeError) as e:  # ValueError covers the UserErrors of the checks
            raise unfit(path, CHECKPOINT_KIND, e) from None
    previous = run.seconds

    def elapsed() -> float:
        return previous + time.perf_counter() - started

    while run.step < cfg.total_steps:
        run.advance()
        if run.step % cfg.eval_every == 0:
            run.evaluate(on_eval)
        if path is not None and (run.step % cfg.checkpoint_every == 0
                                 or run.step == cfg.total_steps):
            run.seconds = elapsed()
            save_checked(path, run.state_dict(), CHECKPOINT_KIND, ckpt_hash)
    run.seconds = elapsed()
    return run.results()
