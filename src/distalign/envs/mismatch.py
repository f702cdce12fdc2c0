"""Exact MaxEnt MDPs and behaviour policies built to produce CPL's likelihood mismatch (§5.2.1).

CPL scores a segment by its optimal advantage alpha sum_t log pi*(a_t|s_t); the regret label
of §5.2.2 scores it by -sum_t Reg^{pi_b}(s_t, a_t) = alpha sum_t (log pi*(a_t|s_t)
- D-bar(pi_b || pi*; s_t, a_t)) (Eq. 5.3). The two disagree only through the sequential KL
D-bar, i.e. through what the behaviour policy pi_b does *after* each step. Behaviours that
mix pi* with the worst action in every state make D-bar move with the visible log pi* terms,
so the labels almost never contradict CPL. The constructions here move the behaviour's
suboptimality where the segment's own actions do not show it:

* :func:`local_behaviour` -- pi* except in a subset of states (suboptimal only there);
* :func:`ring_mdp` + :func:`layer_behaviour` -- a layered ring in which a behaviour acts like
  pi* for the first layers and badly from a given layer on, so segments that start at layer 0
  and end before it carry the cost only downstream;
* :func:`fork_mdp` -- Fig. 5.3 as an exact MDP: a fork whose outcome is noisy, a precise
  branch that only pi* exploits and a safe branch that every behaviour handles alike.

All constructors are deterministic given their arguments (and ``rng``), and return
:class:`~distalign.envs.finite.DiscountedMDP` objects for the exact solvers of
:mod:`distalign.envs.finite`.
"""

from __future__ import annotations

import numpy as np

from distalign.envs.finite import DiscountedMDP
from distalign.errors import require


def ring_mdp(layers: int, width: int, A: int, gamma: float, rng: np.random.Generator,
             concentration: float = 0.5, reward_scale: float = 1.0) -> DiscountedMDP:
    """A ring of ``layers`` layers of ``width`` states; every action moves from layer k to
    layer (k + 1) mod ``layers``, to a state drawn from P(.|s, a) ~ Dirichlet(concentration)
    over that layer, with reward U[0, reward_scale]. Episodes start uniformly in layer 0, so
    the depth of a state (its layer) is the number of steps after which it can be reached:
    the clock that lets a behaviour be bad *later* in a stationary MDP."""
    require(layers >= 2 and width >= 1 and A >= 2,
            f"ring_mdp needs layers >= 2, width >= 1, A >= 2, got {(layers, width, A)}")
    require(concentration > 0 and reward_scale > 0, "concentration and reward_scale must be > 0")
    S = layers * width
    P = np.zeros((S, A, S))
    for k in range(layers):
        nxt = ((k + 1) % layers) * width
        P[k * width:(k + 1) * width, :, nxt:nxt + width] = rng.dirichlet(
            np.full(width, concentration), size=(width, A))
    reward = reward_scale * rng.random((S, A))
    init = np.zeros(S)
    init[:width] = 1.0 / width
    return DiscountedMDP(P, reward, gamma, init, name="ring",
                         info=dict(layers=layers, width=width, A=A, gamma=gamma,
                                   concentration=concentration, reward_scale=reward_scale,
                                   layer=[k for k in range(layers) for _ in range(width)]))


def fork_mdp(noise: float, tail: int = 1, gamma: float = 0.9, r_precise: float = 2.0,
             r_safe: float = 1.0) -> DiscountedMDP:
    """Fig. 5.3 as an exact MDP, with two actions.

    State 0 is the fork: action 0 heads for the *precise* branch and action 1 for the *safe*
    one, and each arrives at the other branch with probability ``noise`` (outcome noise; at
    0.5 the action does not matter). Each branch is a chain of ``tail`` states leading back to
    the fork. In the precise branch action 0 pays ``r_precise`` and action 1 pays nothing; in
    the safe branch both pay ``r_safe``. With r_precise > r_safe pi* heads for the precise
    branch (the figure's +20); a behaviour that is imprecise there does better in the safe
    branch (the figure's +10), so its preferences between the branches are the reverse of
    pi*'s. ``info["precise"]`` lists the precise branch's states."""
    require(0.0 <= noise <= 0.5, f"fork noise must be in [0, 0.5], got {noise}")
    require(tail >= 1, f"fork tail must be >= 1, got {tail}")
    require(r_precise > r_safe > 0, "the fork needs r_precise > r_safe > 0")
    S = 1 + 2 * tail
    P = np.zeros((S, 2, S))
    reward = np.zeros((S, 2))
    precise = [1 + i for i in range(tail)]
    safe = [1 + tail + i for i in range(tail)]
    P[0, 0, precise[0]], P[0, 0, safe[0]] = 1.0 - noise, noise
    P[0, 1, safe[0]], P[0, 1, precise[0]] = 1.0 - noise, noise
    for branch in (precise, safe):
        for i, s in enumerate(branch):
            P[s, :, branch[i + 1] if i + 1 < tail else 0] = 1.0
    reward[precise, 0] = r_precise
    reward[safe, :] = r_safe
    return DiscountedMDP(P, reward, gamma, np.eye(S)[0], name="fork",
                         info=dict(noise=noise, tail=tail, gamma=gamma, r_precise=r_precise,
                                   r_safe=r_safe, precise=precise, safe=safe))


def local_behaviour(pi_star: np.ndarray, worst: np.ndarray, mask: np.ndarray,
                    eps: float = 1.0) -> np.ndarray:
    """(1 - eps) pi* + eps worst in the states where ``mask`` is True, pi* elsewhere (S, A).

    A behaviour that is suboptimal only in some states: its segments look optimal to CPL
    wherever they avoid those states, while its regret (Eq. 5.3's D-bar) already counts the
    visits to come."""
    pi_star = np.asarray(pi_star, dtype=np.float64)
    worst = np.asarray(worst, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    require(pi_star.shape == worst.shape and pi_star.ndim == 2,
            f"pi* {pi_star.shape} and the worst policy {worst.shape} must both be (S, A)")
    require(mask.shape == (pi_star.shape[0],),
            f"mask must have shape ({pi_star.shape[0]},), got {mask.shape}")
    require(0.0 <= eps <= 1.0, f"eps must be in [0, 1], got {eps}")
    return np.where(mask[:, None], (1.0 - eps) * pi_star + eps * worst, pi_star)


def layer_behaviour(mdp: DiscountedMDP, pi_star: np.ndarray, worst: np.ndarray,
                    from_layer: int, eps: float = 1.0) -> np.ndarray:
    """On a :func:`ring_mdp`: pi* in layers < ``from_layer``, (1 - eps) pi* + eps worst from
    there on. Segments that start at layer 0 and are shorter than ``from_layer`` never show
    the suboptimality; their regret carries it only downstream."""
    require(mdp.name == "ring" and "layer" in mdp.info, "layer_behaviour needs a ring_mdp")
    layer = np.asarray(mdp.info["layer"])
    return local_behaviour(pi_star, worst, layer >= from_layer, eps)


def state_masks(S: int, fraction: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` random state subsets (n, S), each state in each subset with probability
    ``fraction`` and every subset non-empty (one state is forced in when the draw is empty)."""
    require(0.0 < fraction <= 1.0, f"fraction must be in (0, 1], got {fraction}")
    require(n >= 1 and S >= 1, "need n >= 1 subsets of S >= 1 states")
    masks = rng.random((n, S)) < fraction
    for m in masks:
        if not m.any():
            m[rng.integers(S)] = True
    return masks
