"""PEBBLE's reward side: the k-NN state-entropy bonus, the reward ensemble, query selection.

The pieces of B-Pref's ``reward_model.py`` (and ``compute_state_entropy``) that
:mod:`distalign.preference.pebble` combines; see docs/algorithms/preference.md#pebble.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.special import entr
from torch import nn

from distalign.errors import require
from distalign.preference.losses import preference_loss
from distalign.preference.sac import mlp, n_params
from distalign.validation import is_int

QUERY_KINDS = ("uniform", "disagreement", "entropy")


def _int_at_least(value: object, name: str, low: int) -> None:
    require(is_int(value) and value >= low,
            f"{name} must be an integer >= {low}, got {value!r}")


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
            nn.Sequential(mlp(obs_dim + act_dim, hidden, 1, depth, nn.LeakyReLU), nn.Tanh())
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
        return n_params(self)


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
