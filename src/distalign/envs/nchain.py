"""The stochastic N-Chain of Fig. 3.4 / Sec. 3.3.1, with its exact ground truth.

Five states s0..s4 in a row; the agent starts in the middle (s2) and has six actions:
0 = LEFT, 1 = RIGHT, 2..5 = no-ops that stay put. Rewards exist only in the two end states:
*acting* in s0 (any action) pays N(10, 0.1^2) and ends the episode, acting in s4 pays the
high-variance mixture 1/2 N(a, 0.1^2) + 1/2 N(b, 0.1^2) (default (a, b) = (5, 13), mean 9)
and ends it. Reaching an end state is therefore not enough: the reward is collected by the
action taken there, which is why the Fig. 3.5 ground truth for (s2, left) is gamma^2 N(10, 0.1^2)
(s2 -> s1 -> s0, reward at step t = 2) and not gamma N(10, 0.1^2).

The module also carries the exact quantities the experiments are checked against, so that no
learner is ever judged by another learner:

* :func:`optimal_q` / :func:`optimal_actions` -- Q* of the exact (infinite-horizon) model;
* :class:`GaussianMixture` and :func:`return_law` -- the law of Z*(s, a) (Fig. 3.5 caption);
* :func:`w2_quantiles_to_law` -- the exact 2-Wasserstein distance of a quantile distribution
  to such a law, the metric of Fig. 3.7.

The step cap ``max_steps`` only exists in the simulator (as a truncation); the ground truth is
that of the uncapped MDP, which is what Q* and Z* mean in chapter 3.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from scipy import special

from distalign.errors import UserError, require
from distalign.validation import check_config

ENV_ID = "distalign/NChain-v0"

N_STATES = 5
N_ACTIONS = 6
START_STATE = 2
LEFT = 0
RIGHT = 1
END_STATES = (0, N_STATES - 1)

#: Right-end reward modes (a, b) of Table 3.1; every setting has mean (a + b) / 2 = 9, so only
#: the intrinsic uncertainty (the distance between the modes) changes across columns.
REWARD_SETTINGS: tuple[tuple[float, float], ...] = (
    (8.0, 10.0),
    (7.0, 11.0),
    (6.0, 12.0),
    (5.0, 13.0),
    (4.0, 14.0),
    (3.0, 15.0),
    (2.0, 16.0),
    (1.0, 17.0),
)


def _next_state_table() -> np.ndarray:
    """s'(s, a) of Fig. 3.4 for interior states; -1 marks "episode over" (end states)."""
    table = np.empty((N_STATES, N_ACTIONS), dtype=np.int64)
    for s in range(N_STATES):
        if s in END_STATES:
            table[s, :] = -1
            continue
        table[s, :] = s  # no-ops (and the default) stay
        table[s, LEFT] = s - 1
        table[s, RIGHT] = s + 1
    table.flags.writeable = False
    return table


#: Deterministic transition table s'(s, a) (Fig. 3.4), read-only; -1 for end states, where
#: every action terminates.
NEXT_STATE: np.ndarray = _next_state_table()


# ---------------------------------------------------------------------------------------------
# specification
# ---------------------------------------------------------------------------------------------


def _finite_float(value: Any, name: str) -> float:
    require(
        isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool),
        f"{name} must be a real number, got {value!r}",
    )
    value = float(value)
    require(math.isfinite(value), f"{name} must be finite, got {value}")
    return value


@dataclass(frozen=True)
class NChainSpec:
    """Parameters of the stochastic N-Chain (Sec. 3.3.1, Table 3.1).

    ``right_modes`` are the means (a, b) of the two equally weighted Gaussians paid in s4,
    ``left_mean`` the mean of the Gaussian paid in s0, ``reward_std`` the common standard
    deviation (0.1 in the text) and ``max_steps`` the simulator's step cap: an episode still
    running after ``max_steps`` agent steps is *truncated* (not terminated), so learners keep
    bootstrapping through it. The text gives no cap; 100 is far above the 3-step optimal episode.
    """

    right_modes: tuple[float, float] = (5.0, 13.0)
    left_mean: float = 10.0
    reward_std: float = 0.1
    max_steps: int = 100

    def __post_init__(self) -> None:
        # Normalise and validate here, so a spec that exists is a valid one (lists from
        # gymnasium.make kwargs or JSON configs become tuples of floats).
        modes = self.right_modes
        require(
            isinstance(modes, Sequence | np.ndarray) and not isinstance(modes, str)
            and len(modes) == 2,
            f"right_modes must be a pair (a, b), got {modes!r}",
        )
        modes = tuple(_finite_float(m, "right_modes entries") for m in modes)
        object.__setattr__(self, "right_modes", modes)
        object.__setattr__(self, "left_mean", _finite_float(self.left_mean, "left_mean"))
        std = _finite_float(self.reward_std, "reward_std")
        require(std > 0, f"reward_std must be > 0, got {std}")
        object.__setattr__(self, "reward_std", std)
        steps = self.max_steps
        require(
            isinstance(steps, int | np.integer) and not isinstance(steps, bool),
            f"max_steps must be an integer, got {steps!r}",
        )
        require(int(steps) >= 1, f"max_steps must be >= 1, got {steps}")
        object.__setattr__(self, "max_steps", int(steps))
        check_config(self)  # last: the inputs above may be lists and numpy scalars

    @property
    def right_mean(self) -> float:
        """Mean (a + b) / 2 of the s4 reward (9 in every Table 3.1 setting)."""
        return 0.5 * (self.right_modes[0] + self.right_modes[1])

    def with_overrides(self, **overrides: Any) -> NChainSpec:
        """Copy with some fields replaced; unknown names are a :class:`UserError`."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - names)
        require(not unknown, f"unknown N-Chain parameter(s) {unknown}; known: {sorted(names)}")
        return dataclasses.replace(self, **overrides)


# ---------------------------------------------------------------------------------------------
# the reward draw, shared by the single and the vector environment
# ---------------------------------------------------------------------------------------------


def _draw_end_rewards(
    rngs: Sequence[np.random.Generator],
    states: np.ndarray,
    left_mean: np.ndarray,
    mode_a: np.ndarray,
    mode_b: np.ndarray,
    std: np.ndarray,
) -> np.ndarray:
    """Rewards for agents acting in an end state (Fig. 3.4): s0 -> N(left, std^2),
    s4 -> 1/2 N(a, std^2) + 1/2 N(b, std^2).

    All arguments are aligned 1-d sequences over the agents that act in an end state, in
    index order; ``rngs[i]`` is agent i's own generator. Exactly one uniform (the mixture
    component, used only in s4) and then one standard normal are drawn from each agent's
    generator, so the single environment (k = 1) and every chain of the vector environment
    consume a generator identically: chain r of a vector env reproduces the single env
    seeded with the same seed draw for draw, whatever the other chains do.
    """
    u = np.array([g.random() for g in rngs])
    z = np.array([g.standard_normal() for g in rngs])
    right = np.where(u < 0.5, mode_a, mode_b)
    mean = np.where(states == 0, left_mean, right)
    return mean + std * z


# ---------------------------------------------------------------------------------------------
# single environment
# ---------------------------------------------------------------------------------------------


class NChainEnv(gymnasium.Env[int, int]):
    """One stochastic N-Chain (Fig. 3.4), gymnasium 1.x API.

    ``NChainEnv(spec, **overrides)``: keyword arguments replace fields of ``spec`` (default
    :class:`NChainSpec`), so ``gymnasium.make("distalign/NChain-v0", right_modes=(8, 10))``
    builds the first Table 3.1 setting. Observations are the state index (Discrete(5)),
    ``info`` is empty.
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(
        self, spec: NChainSpec | None = None, render_mode: str | None = None, **overrides: Any
    ) -> None:
        require(
            spec is None or isinstance(spec, NChainSpec),
            f"spec must be an NChainSpec or None, got {type(spec).__name__}",
        )
        require(
            render_mode is None or render_mode in self.metadata["render_modes"],
            f"render_mode must be None or one of {self.metadata['render_modes']}, "
            f"got {render_mode!r}",
        )
        self.chain_spec = (spec or NChainSpec()).with_overrides(**overrides)
        self.render_mode = render_mode
        self.observation_space = spaces.Discrete(N_STATES)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self._state = START_STATE
        self._steps = 0
        self._done = True  # step() before reset() is a usage error

    @property
    def state(self) -> int:
        """Current state index."""
        return self._state

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[int, dict[str, Any]]:
        """Start in s2 (Sec. 3.3.1). The start is deterministic, so reset draws nothing."""
        super().reset(seed=seed)
        self._state = START_STATE
        self._steps = 0
        self._done = False
        return self._state, {}

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        """One transition of Fig. 3.4.

        In an end state every action pays the end reward and terminates (the observation
        stays the end state). Elsewhere LEFT/RIGHT move, no-ops stay, reward 0. After
        ``max_steps`` steps without termination the episode is truncated; termination wins
        when both happen on the same step.
        """
        require(not self._done, "step() called on a finished episode; call reset() first")
        require(
            isinstance(action, int | np.integer) and not isinstance(action, bool)
            and 0 <= int(action) < N_ACTIONS,
            f"action must be an integer in [0, {N_ACTIONS}), got {action!r}",
        )
        s = self._state
        self._steps += 1
        if s in END_STATES:
            spec = self.chain_spec
            reward = float(
                _draw_end_rewards(
                    [self.np_random],
                    np.array([s]),
                    np.array([spec.left_mean]),
                    np.array([spec.right_modes[0]]),
                    np.array([spec.right_modes[1]]),
                    np.array([spec.reward_std]),
                )[0]
            )
            terminated = True
        else:
            reward = 0.0
            self._state = int(NEXT_STATE[s, int(action)])
            terminated = False
        truncated = (not terminated) and self._steps >= self.chain_spec.max_steps
        self._done = terminated or truncated
        return self._state, reward, terminated, truncated, {}

    def render(self) -> str | None:
        """``ansi``: the chain as text, the agent marked ``x`` (e.g. ``[. . x . .]``)."""
        if self.render_mode != "ansi":
            return None
        cells = ["x" if i == self._state else "." for i in range(N_STATES)]
        return "[" + " ".join(cells) + "]"


def register_envs() -> None:
    """Register :class:`NChainEnv` as ``distalign/NChain-v0``; calling it again is a no-op.

    Idempotent because ``distalign.envs`` calls it at import and gymnasium warns (and, for
    some versions, errors) on re-registration.
    """
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="distalign.envs.nchain:NChainEnv")


# ---------------------------------------------------------------------------------------------
# vector environment
# ---------------------------------------------------------------------------------------------


class NChainVectorEnv(VectorEnv):
    """R independent N-Chains stepped together in numpy, with same-step autoreset.

    Each chain has its own :class:`NChainSpec` (so one batch can sweep Table 3.1) and its own
    ``np.random.Generator``: chain r is seeded with ``seed[r]`` (a sequence, one seed per
    chain) or ``seed + r`` (an int, gymnasium's vector convention), exactly as
    :meth:`NChainEnv.reset` seeds its generator, and rewards are drawn as :class:`NChainEnv`
    draws them (same helper, same order of draws). So chain r's rewards depend on its own seed
    and actions only: it reproduces ``NChainEnv`` reset with ``seed[r]`` draw for draw,
    whichever chains share its batch.

    Autoreset follows gymnasium 1.x's ``AutoresetMode.SAME_STEP``: when a chain terminates or
    truncates, the returned ``obs`` is already its reset observation (s2), the reward and flags
    are those of the step that ended the episode, and ``infos["final_obs"]`` holds the
    observation at which it ended, with the boolean mask ``infos["_final_obs"]``. Gymnasium's
    own vectorisers store ``final_obs`` as an object array with ``None`` for chains that did
    not end; here it is an int array of shape (R,) that holds the current observation for
    those, which is easier to use in numpy and agrees wherever the mask is True.
    ``infos["final_info"]`` is an empty dict (sub-environments have no info), masked by
    ``infos["_final_info"]``, as ``SyncVectorEnv`` would report.
    """

    def __init__(self, specs: Sequence[NChainSpec],
                 seed: int | Sequence[int] | None = None) -> None:
        require(
            isinstance(specs, Sequence) and len(specs) >= 1,
            "specs must be a non-empty sequence of NChainSpec",
        )
        require(
            all(isinstance(s, NChainSpec) for s in specs),
            "every entry of specs must be an NChainSpec",
        )
        self.specs: tuple[NChainSpec, ...] = tuple(specs)
        self.num_envs = len(self.specs)
        seeds = self._chain_seeds(seed)
        self.metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}
        self.single_observation_space = spaces.Discrete(N_STATES)
        self.single_action_space = spaces.Discrete(N_ACTIONS)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._left = np.array([s.left_mean for s in self.specs], dtype=np.float64)
        self._mode_a = np.array([s.right_modes[0] for s in self.specs], dtype=np.float64)
        self._mode_b = np.array([s.right_modes[1] for s in self.specs], dtype=np.float64)
        self._std = np.array([s.reward_std for s in self.specs], dtype=np.float64)
        self._max_steps = np.array([s.max_steps for s in self.specs], dtype=np.int64)
        self._rngs = [seeding.np_random(s)[0] for s in seeds]
        self.states = np.full(self.num_envs, START_STATE, dtype=np.int64)
        self.steps = np.zeros(self.num_envs, dtype=np.int64)

    @classmethod
    def from_spec(
        cls, spec: NChainSpec, num_envs: int, seed: int | None = None
    ) -> NChainVectorEnv:
        """``num_envs`` copies of one spec."""
        require(
            isinstance(num_envs, int) and num_envs >= 1, f"num_envs must be >= 1, got {num_envs}"
        )
        return cls([spec] * num_envs, seed=seed)

    def _chain_seeds(self, seed: int | Sequence[int] | None) -> list[int | None]:
        """One seed per chain: ``seed + r`` for an int, the entries of a sequence, or None
        (fresh OS entropy) for every chain."""
        def is_int(x: Any) -> bool:
            return isinstance(x, int | np.integer) and not isinstance(x, bool)

        if seed is None:
            return [None] * self.num_envs
        if is_int(seed):
            return [int(seed) + r for r in range(self.num_envs)]
        require(
            isinstance(seed, Sequence | np.ndarray) and not isinstance(seed, str)
            and len(seed) == self.num_envs and all(is_int(x) for x in seed),
            f"seed must be an integer, {self.num_envs} integers (one per chain) or None, "
            f"got {seed!r}",
        )
        return [int(x) for x in seed]

    def reset(
        self, *, seed: int | Sequence[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """All chains to s2; ``seed`` re-seeds every chain's generator (chain r with
        ``seed[r]``, or ``seed + r`` for an int), None keeps their streams going."""
        if seed is not None:
            self._rngs = [seeding.np_random(s)[0] for s in self._chain_seeds(seed)]
        self.states[:] = START_STATE
        self.steps[:] = 0
        return self.states.copy(), {}

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every chain (Fig. 3.4 dynamics, vectorised), then autoreset the ended ones."""
        actions = np.asarray(actions)
        require(
            actions.shape == (self.num_envs,) and np.issubdtype(actions.dtype, np.integer),
            f"actions must be an integer array of shape ({self.num_envs},), "
            f"got dtype {actions.dtype} shape {actions.shape}",
        )
        require(
            bool(np.all((actions >= 0) & (actions < N_ACTIONS))),
            f"actions must lie in [0, {N_ACTIONS})",
        )
        s = self.states
        self.steps += 1
        terminated = (s == END_STATES[0]) | (s == END_STATES[1])
        rewards = np.zeros(self.num_envs, dtype=np.float64)
        idx = np.flatnonzero(terminated)
        if idx.size:
            rewards[idx] = _draw_end_rewards(
                [self._rngs[i] for i in idx], s[idx], self._left[idx], self._mode_a[idx],
                self._mode_b[idx], self._std[idx],
            )
        moved = NEXT_STATE[s, actions]
        next_states = np.where(terminated, s, moved)
        truncated = ~terminated & (self.steps >= self._max_steps)
        ended = terminated | truncated
        final_obs = next_states.copy()
        next_states[ended] = START_STATE
        self.steps[ended] = 0
        self.states = next_states
        infos: dict[str, Any] = {}
        if ended.any():
            infos = {
                "final_obs": final_obs,
                "_final_obs": ended.copy(),
                "final_info": {},
                "_final_info": ended.copy(),
            }
        return self.states.copy(), rewards, terminated, truncated, infos

    def get_state(self) -> dict[str, Any]:
        """Everything the next step depends on: each chain's state and step within its
        episode, and each chain's generator state (PCG64: 128-bit ints), under ``rng`` as
        ``{"bit_generator": "PCG64", "chains": [one state per chain]}``.

        With :meth:`set_state` this lets a checkpointed run continue its episodes in progress
        and draw the same rewards as a run that was never interrupted. Plain Python values
        (lists, dicts, ints, str), so a checkpoint stores them without pickling any class."""
        return {"states": [int(x) for x in self.states], "steps": [int(x) for x in self.steps],
                "rng": {"bit_generator": type(self._rngs[0].bit_generator).__name__,
                        "chains": [_plain(g.bit_generator.state) for g in self._rngs]}}

    def set_state(self, state: Any) -> None:
        """Restore what :meth:`get_state` returned; anything that could not have come from
        these chains (another number of runs, a state or step counter out of range, a
        generator state of another kind) is a :class:`UserError` saying which part."""
        require(isinstance(state, dict) and {"states", "steps", "rng"} <= set(state),
                "an N-Chain state must be a dict with states, steps and rng")
        states = np.asarray(state["states"])
        steps = np.asarray(state["steps"])
        for name, a in (("states", states), ("steps", steps)):
            require(a.shape == (self.num_envs,) and np.issubdtype(a.dtype, np.integer),
                    f"N-Chain {name} must be {self.num_envs} integers, got {a.tolist()!r}")
        require(bool(np.all((states >= 0) & (states < N_STATES))),
                f"N-Chain states must lie in [0, {N_STATES}), got {states.tolist()}")
        require(bool(np.all((steps >= 0) & (steps < self._max_steps))),
                f"N-Chain step counters must lie in [0, max_steps), got {steps.tolist()}")
        rng = state["rng"]
        kind = type(self._rngs[0].bit_generator).__name__
        require(isinstance(rng, dict) and rng.get("bit_generator") == kind,
                f"the N-Chain generator state must be a {kind} state")
        extra = sorted(set(rng) - {"bit_generator", "chains"})
        require(not extra, f"bad N-Chain generator state: unexpected entries {extra}")
        chains = rng.get("chains")
        require(isinstance(chains, list) and len(chains) == self.num_envs,
                f"bad N-Chain generator state: it needs one state per chain "
                f"({self.num_envs}), got {type(chains).__name__}")
        fresh = [np.random.Generator(type(g.bit_generator)()) for g in self._rngs]
        for g, st in zip(fresh, chains, strict=True):
            try:  # into fresh generators: a refused state leaves this env unchanged
                require(isinstance(st, dict) and st.get("bit_generator") == kind,
                        f"every chain's state must be a {kind} state")
                g.bit_generator.state = st
            except (TypeError, ValueError, KeyError, OverflowError) as e:
                raise UserError(f"bad N-Chain generator state: {e}") from None
        self._rngs = fresh
        self.states = states.astype(np.int64)
        self.steps = steps.astype(np.int64)


def _plain(x: Any) -> Any:
    """A generator state as builtins only (numpy may hand back numpy integers)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, np.integer):
        return int(x)
    return x


# ---------------------------------------------------------------------------------------------
# exact ground truth
# ---------------------------------------------------------------------------------------------


def _check_gamma(gamma: float) -> float:
    gamma = _finite_float(gamma, "gamma")
    require(0.0 < gamma < 1.0, f"gamma must lie in (0, 1), got {gamma}")
    return gamma


def _mean_rewards(spec: NChainSpec) -> np.ndarray:
    """E[R(s, a)] (5, 6): the end means in s0 / s4, zero elsewhere (Fig. 3.4)."""
    r = np.zeros((N_STATES, N_ACTIONS))
    r[0, :] = spec.left_mean
    r[N_STATES - 1, :] = spec.right_mean
    return r


def _q_from_v(r: np.ndarray, v: np.ndarray, gamma: float) -> np.ndarray:
    """Q(s, a) = E R(s, a) + gamma V(s'(s, a)), with V(terminal) = 0 (Bellman equation)."""
    nxt = NEXT_STATE
    cont = np.where(nxt >= 0, v[np.clip(nxt, 0, None)], 0.0)
    return r + gamma * cont


def optimal_q(spec: NChainSpec, gamma: float) -> np.ndarray:
    """Q* (5, 6) of the exact N-Chain model (Fig. 3.4; the means of the Fig. 3.5 laws).

    Policy iteration, which terminates with the exact fixed point (up to one 5x5 linear solve)
    instead of value iteration's geometric tail. In an end state every action pays the end
    mean and terminates. The step cap is ignored: Q* is that of the uncapped MDP. With
    gamma = 0.9 and the defaults, V* = (10, 9, 8.1, 8.1, 9): RIGHT is optimal in s3
    (gamma * 9 = 8.1 > gamma * 8.1) and LEFT in s1, s2.
    """
    gamma = _check_gamma(gamma)
    r = _mean_rewards(spec)
    policy = np.full(N_STATES, LEFT, dtype=np.int64)
    rows = np.arange(N_STATES)
    for _ in range(100):
        # Policy evaluation: V = r_pi + gamma P_pi V, P_pi deterministic (end states absorb
        # into the terminal state, which has value 0).
        p = np.zeros((N_STATES, N_STATES))
        nxt = NEXT_STATE[rows, policy]
        live = nxt >= 0
        p[rows[live], nxt[live]] = 1.0
        v = np.linalg.solve(np.eye(N_STATES) - gamma * p, r[rows, policy])
        q = _q_from_v(r, v, gamma)
        best = q.max(axis=1)
        # Keep the current action unless another is better by more than rounding: this is
        # what makes policy iteration stop instead of cycling between tied actions.
        improve = q[rows, policy] < best - 1e-12 * np.maximum(1.0, np.abs(best))
        if not improve.any():
            return q
        policy = np.where(improve, q.argmax(axis=1), policy)
    raise AssertionError("policy iteration did not converge")  # pragma: no cover


def optimal_actions(spec: NChainSpec, gamma: float) -> np.ndarray:
    """Boolean mask (5, 6) of the actions attaining max_a Q*(s, a) (Fig. 3.4's blue arrows).

    Ties within 1e-9 * max(1, |max Q|) count as optimal (e.g. every action in an end state).
    """
    q = optimal_q(spec, gamma)
    best = q.max(axis=1, keepdims=True)
    return q >= best - 1e-9 * np.maximum(1.0, np.abs(best))


def optimal_policy(spec: NChainSpec, gamma: float) -> np.ndarray:
    """One optimal action per state: the lowest-index argmax of Q* (ties as torch.argmax)."""
    return np.argmax(optimal_actions(spec, gamma), axis=1)


def _as_tuple(values: Any, name: str) -> tuple[float, ...]:
    arr = np.atleast_1d(np.asarray(values, dtype=np.float64))
    require(arr.ndim == 1 and arr.size >= 1, f"{name} must be a non-empty 1-d sequence")
    require(bool(np.all(np.isfinite(arr))), f"{name} must be finite")
    return tuple(float(v) for v in arr)


def _scalar_or_array(x: np.ndarray) -> float | np.ndarray:
    return float(x) if x.ndim == 0 else x


@dataclass(frozen=True)
class GaussianMixture:
    """Law sum_k w_k N(mu_k, sigma_k^2): the end rewards and every Z*(s, a) of the N-Chain.

    Small and exact on purpose: the ground truth of Fig. 3.5 / 3.7 needs only the cdf, its
    inverse and the scaling c X (a discounted delayed reward), all of which stay in closed
    form or one bisection for this family.
    """

    weights: tuple[float, ...]
    means: tuple[float, ...]
    stds: tuple[float, ...]

    def __post_init__(self) -> None:
        w = _as_tuple(self.weights, "weights")
        m = _as_tuple(self.means, "means")
        s = _as_tuple(self.stds, "stds")
        require(len(w) == len(m) == len(s), "weights, means and stds must have the same length")
        require(all(x >= 0 for x in w), "mixture weights must be >= 0")
        require(abs(sum(w) - 1.0) <= 1e-9, f"mixture weights must sum to 1, got {sum(w)}")
        require(all(x > 0 for x in s), "mixture stds must be > 0")
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "means", m)
        object.__setattr__(self, "stds", s)

    @classmethod
    def normal(cls, mean: float, std: float) -> GaussianMixture:
        """The one-component law N(mean, std^2)."""
        return cls((1.0,), (mean,), (std,))

    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array(self.weights), np.array(self.means), np.array(self.stds)

    def mean(self) -> float:
        """E X = sum_k w_k mu_k."""
        w, m, _ = self._arrays()
        return float(w @ m)

    def var(self) -> float:
        """Var X = sum_k w_k (sigma_k^2 + mu_k^2) - (E X)^2, computed about E X for accuracy."""
        w, m, s = self._arrays()
        mu = w @ m
        return float(w @ (s**2 + (m - mu) ** 2))

    def std(self) -> float:
        """sqrt(Var X)."""
        return math.sqrt(self.var())

    def pdf(self, x: Any) -> float | np.ndarray:
        """Density sum_k w_k phi((x - mu_k) / sigma_k) / sigma_k."""
        x = np.asarray(x, dtype=np.float64)
        w, m, s = self._arrays()
        z = (x[..., None] - m) / s
        return _scalar_or_array((w * np.exp(-0.5 * z**2) / (s * math.sqrt(2 * math.pi))).sum(-1))

    def cdf(self, x: Any) -> float | np.ndarray:
        """F(x) = sum_k w_k Phi((x - mu_k) / sigma_k)."""
        x = np.asarray(x, dtype=np.float64)
        w, m, s = self._arrays()
        return _scalar_or_array((w * special.ndtr((x[..., None] - m) / s)).sum(-1))

    def ppf(self, u: Any) -> float | np.ndarray:
        """Quantile function F^-1(u), u in [0, 1] (F^-1(0) = -inf, F^-1(1) = +inf).

        One component: mu + sigma Phi^-1(u). A mixture's quantile lies between the smallest
        and the largest component quantile at the same level (F is a weighted average of the
        component cdfs), which brackets a vectorised bisection run to float resolution. Where
        |F(x) - u| < 1e-12 (so that rounding might get its sign wrong) the bisection decides
        the sign with :func:`_cdf_minus_level_negative` instead of comparing a rounded F(x)
        with u: between far-apart modes F is flat to within 1e-300 of a weight sum, and a
        plain comparison would return any point of the gap (e.g. 4.7 instead of 9 for the
        median of 1/2 N(5, 0.1^2) + 1/2 N(13, 0.1^2)).
        """
        u0 = np.asarray(u, dtype=np.float64)
        require(bool(np.all((u0 >= 0) & (u0 <= 1))), "quantile levels must lie in [0, 1]")
        w, m, s = self._arrays()
        comp = m + s * special.ndtri(u0[..., None])
        if len(w) == 1:
            return _scalar_or_array(comp[..., 0])
        u = u0.reshape(-1)
        comp = comp.reshape(-1, len(w))
        lo = comp.min(-1)
        hi = comp.max(-1)
        out = lo.copy()
        inner = (u > 0) & (u < 1) & (hi > lo)
        lo_i, hi_i, u_i = lo[inner], hi[inner], u[inner]
        for _ in range(2100):  # enough halvings to reach adjacent floats from any bracket
            mid = 0.5 * (lo_i + hi_i)
            if not np.any((mid > lo_i) & (mid < hi_i)):
                break  # every bracket is down to adjacent floats: float resolution
            diff = (w * special.ndtr((mid[..., None] - m) / s)).sum(-1) - u_i
            below = diff < 0
            close = np.abs(diff) < 1e-12  # rounding could decide these: settle them exactly
            if close.any():
                below[close] = _cdf_minus_level_negative(mid[close], u_i[close], w, m, s)
            lo_i = np.where(below, mid, lo_i)
            hi_i = np.where(below, hi_i, mid)
        out[inner] = 0.5 * (lo_i + hi_i)
        return _scalar_or_array(out.reshape(u0.shape))

    def scaled(self, c: float) -> GaussianMixture:
        """Law of c X: means times c, stds times |c| (c != 0, else it is a point mass)."""
        c = _finite_float(c, "scale")
        require(c != 0.0, "scale must be non-zero (c X would be a point mass)")
        return GaussianMixture(
            self.weights, tuple(c * m for m in self.means), tuple(abs(c) * s for s in self.stds)
        )


def _cdf_minus_level_negative(
    x: np.ndarray, u: np.ndarray, w: np.ndarray, m: np.ndarray, s: np.ndarray
) -> np.ndarray:
    """F(x) < u for the mixture (w, m, s), decided without cancellation.

    With z_k = (x - mu_k) / sigma_k, F(x) - u = c + sum_{z_k <= 0} w_k Phi(z_k)
    - sum_{z_k > 0} w_k Phi(-z_k), where c = sum_{z_k > 0} w_k - u is a difference of
    O(1) numbers and every other term is a lower tail probability, which log_ndtr gives with
    full relative accuracy (no underflow even 40 standard deviations out). Comparing the
    positive and the negative parts in log space then settles the sign even where F(x)
    rounds to u.
    """
    z = (x[..., None] - m) / s
    pos = z > 0
    c = (w * pos).sum(-1) - u
    with np.errstate(divide="ignore"):
        log_tail = np.log(w) + special.log_ndtr(np.where(pos, -z, z))
        log_plus = np.logaddexp(
            np.log(np.maximum(c, 0.0)), np.logaddexp.reduce(np.where(pos, -np.inf, log_tail), -1)
        )
        log_minus = np.logaddexp(
            np.log(np.maximum(-c, 0.0)), np.logaddexp.reduce(np.where(pos, log_tail, -np.inf), -1)
        )
    return log_plus < log_minus


def end_reward_law(spec: NChainSpec, state: int) -> GaussianMixture:
    """Law of the reward paid in an end state (Sec. 3.3.1): s0 -> N(left_mean, std^2),
    s4 -> 1/2 N(a, std^2) + 1/2 N(b, std^2)."""
    require(state in END_STATES, f"state must be an end state {END_STATES}, got {state!r}")
    if state == 0:
        return GaussianMixture.normal(spec.left_mean, spec.reward_std)
    a, b = spec.right_modes
    return GaussianMixture((0.5, 0.5), (a, b), (spec.reward_std, spec.reward_std))


def return_law(spec: NChainSpec, gamma: float, state: int, action: int) -> GaussianMixture:
    """Exact law of Z*(s, a): take ``action`` in ``state``, then follow the optimal policy.

    Transitions are deterministic and only the end reward is random, so Z*(s, a) is
    gamma^t R_end where t is the number of steps until the end state is acted in; e.g.
    Z*(s2, left) = gamma^2 N(10, 0.1^2) and Z*(s2, right) = gamma^2 [1/2 N(5, 0.1^2) +
    1/2 N(13, 0.1^2)] (Fig. 3.5 caption; RIGHT is optimal in s3). Where several actions are
    optimal, the lowest index is followed (as greedy_with_ties does). If the optimal policy
    never reaches an end state (possible only when both end means are <= 0) Z* is the point
    mass at 0, which this family cannot hold: that is a :class:`UserError`.
    """
    require(isinstance(state, int | np.integer) and 0 <= state < N_STATES, f"bad state {state!r}")
    require(
        isinstance(action, int | np.integer) and 0 <= action < N_ACTIONS, f"bad action {action!r}"
    )
    gamma = _check_gamma(gamma)
    policy = optimal_policy(spec, gamma)
    s, a, t = int(state), int(action), 0
    while s not in END_STATES:
        s = int(NEXT_STATE[s, a])
        a = int(policy[s])
        t += 1
        if t > N_STATES:
            raise UserError(
                f"Z*({state}, {action}) is a point mass at 0: the optimal policy never collects "
                "an end reward (both end means <= 0)"
            )
    return end_reward_law(spec, s).scaled(gamma**t)


def _partial_moments(
    law: GaussianMixture, lo: np.ndarray, hi: np.ndarray, center: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """int_lo^hi (x - c)^k f(x) dx for k = 0, 1, 2, per cell, in closed form.

    For one component, with y = (x - mu)/sigma, alpha/beta the standardised bounds and
    d = mu - c: P = Phi(beta) - Phi(alpha), M1 = d P + sigma (phi(alpha) - phi(beta)),
    M2 = (d^2 + sigma^2) P + 2 d sigma (phi(alpha) - phi(beta))
         + sigma^2 (alpha phi(alpha) - beta phi(beta)),
    using d/dy phi = -y phi and d/dy (y phi) = (1 - y^2) phi; y phi(y) -> 0 at +-inf.
    """
    w, m, s = law._arrays()
    a = (lo[:, None] - m) / s
    b = (hi[:, None] - m) / s
    pa, pb = special.ndtr(a), special.ndtr(b)
    # phi and y phi(y) vanish at y = +-inf; evaluate them on finite stand-ins to avoid inf * 0.
    fa, fb = np.isinf(a), np.isinf(b)
    a_f, b_f = np.where(fa, 0.0, a), np.where(fb, 0.0, b)
    phia = np.where(fa, 0.0, np.exp(-0.5 * a_f**2) / math.sqrt(2 * math.pi))
    phib = np.where(fb, 0.0, np.exp(-0.5 * b_f**2) / math.sqrt(2 * math.pi))
    aphia = a_f * phia
    bphib = b_f * phib
    d = m - center[:, None]
    p = pb - pa
    m1 = d * p + s * (phia - phib)
    m2 = (d**2 + s**2) * p + 2 * d * s * (phia - phib) + s**2 * (aphia - bphib)
    return (w * p).sum(-1), (w * m1).sum(-1), (w * m2).sum(-1)


def w2_quantiles_to_law(theta: np.ndarray, law: GaussianMixture) -> float:
    """Exact W2 between (1/N) sum_i delta_{theta_i} and ``law`` (the metric of Fig. 3.7).

    In one dimension W2^2 = int_0^1 (F_theta^-1(u) - F^-1(u))^2 du; the quantile function of
    the Dirac mixture is the sorted theta_(i) on ((i-1)/N, i/N], so
    W2^2 = sum_i int_{(i-1)/N}^{i/N} (theta_(i) - F^-1(u))^2 du.
    Substituting u = F(x) turns cell i into int_{x_{i-1}}^{x_i} (theta_(i) - x)^2 f(x) dx with
    x_i = F^-1(i/N), a partial second moment that is closed form for every Gaussian component
    (:func:`_partial_moments`). For one Gaussian this is exactly the u-space closed form
    int_a^b Phi^-1 = phi(Phi^-1(a)) - phi(Phi^-1(b)),
    int_a^b (Phi^-1)^2 = (b - a) + Phi^-1(a) phi(Phi^-1(a)) - Phi^-1(b) phi(Phi^-1(b));
    for a mixture the only numerical step is the N - 1 breakpoints x_i (bisection to float
    resolution), so no quadrature error enters. Each cell is expanded about theta_(i) to
    avoid cancelling large terms.
    """
    theta = np.sort(np.asarray(theta, dtype=np.float64).ravel())
    require(theta.size >= 1, "theta must hold at least one location")
    require(bool(np.all(np.isfinite(theta))), "theta must be finite")
    require(isinstance(law, GaussianMixture), "law must be a GaussianMixture")
    n = theta.size
    levels = np.arange(1, n) / n
    inner = np.atleast_1d(np.asarray(law.ppf(levels), dtype=np.float64))
    edges = np.concatenate([[-np.inf], inner, [np.inf]])
    _, _, m2 = _partial_moments(law, edges[:-1], edges[1:], theta)
    return math.sqrt(max(float(m2.sum()), 0.0))


__all__ = [
    "END_STATES",
    "ENV_ID",
    "LEFT",
    "NEXT_STATE",
    "N_ACTIONS",
    "N_STATES",
    "REWARD_SETTINGS",
    "RIGHT",
    "START_STATE",
    "GaussianMixture",
    "NChainEnv",
    "NChainSpec",
    "NChainVectorEnv",
    "end_reward_law",
    "optimal_actions",
    "optimal_policy",
    "optimal_q",
    "register_envs",
    "return_law",
    "w2_quantiles_to_law",
]
