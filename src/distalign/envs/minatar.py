"""MinAtar (Young & Tian 2019) as gymnasium environments: the CPU-scale stand-in for Atari.

Built directly on ``minatar.Environment`` (not MinAtar's gym registration) so that every
protocol choice -- sticky actions 0.1, difficulty ramping, full 6-action set, a 100,000-step
cap reported as truncation, channels-first uint8 observations, one seeded ``RandomState`` --
is an argument of :func:`make_minatar` and cannot change with a MinAtar release.
:func:`make_minatar_vector` stacks one environment per seed with same-step autoreset (the
contract of :mod:`distalign.envs.nchain`). The protocol and its reasons:
docs/environments.md#minatar.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from distalign.errors import UserError, require

#: The five MinAtar games (Young & Tian 2019), by MinAtar's module names.
GAMES: tuple[str, ...] = ("asterix", "breakout", "freeway", "seaquest", "space_invaders")

#: Default episode cap (agent steps), reported as truncation; see docs/environments.md#minatar.
DEFAULT_MAX_EPISODE_STEPS = 100_000

#: MinAtar's full action set: no-op, left, up, right, down, fire.
N_FULL_ACTIONS = 6

_SEED_LIMIT = 2**32


def check_game(game: Any) -> str:
    """``game`` unchanged if it is a MinAtar game, else one UserError listing the valid ones
    (needs no MinAtar install, so a sweep can check its grid up front)."""
    if not isinstance(game, str) or game not in GAMES:
        raise UserError(f"unknown MinAtar game {game!r}; valid games: {', '.join(GAMES)}")
    return game


def _check_seed(seed: Any, name: str = "seed") -> int:
    require(
        isinstance(seed, int | np.integer) and not isinstance(seed, bool)
        and 0 <= int(seed) < _SEED_LIMIT,
        f"{name} must be an integer in [0, 2**32), got {seed!r}",
    )
    return int(seed)


def _import_minatar() -> Any:
    """``minatar.Environment``, imported lazily so that MinAtar stays an optional extra."""
    try:
        from minatar import Environment
    except ImportError as e:
        raise UserError(
            f"MinAtar is not installed ({e}); pip install 'distalign[minatar]'"
        ) from None
    return Environment


class MinAtarEnv(gymnasium.Env[np.ndarray, int]):
    """One MinAtar game under the protocol of docs/environments.md#minatar (gymnasium 1.x API).

    Prefer :func:`make_minatar`, which validates the game name first. ``seed=None`` seeds
    MinAtar from fresh OS entropy.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        game: str,
        seed: int | None = None,
        *,
        sticky_action_prob: float = 0.1,
        difficulty_ramping: bool = True,
        max_episode_steps: int | None = DEFAULT_MAX_EPISODE_STEPS,
        minimal_action_set: bool = False,
    ) -> None:
        game = check_game(game)
        require(
            isinstance(sticky_action_prob, int | float | np.integer | np.floating)
            and not isinstance(sticky_action_prob, bool)
            and 0.0 <= float(sticky_action_prob) <= 1.0,
            f"sticky_action_prob must be a number in [0, 1], got {sticky_action_prob!r}",
        )
        require(
            isinstance(difficulty_ramping, bool | np.bool_),
            f"difficulty_ramping must be a bool, got {difficulty_ramping!r}",
        )
        require(
            max_episode_steps is None
            or (isinstance(max_episode_steps, int | np.integer)
                and not isinstance(max_episode_steps, bool) and int(max_episode_steps) >= 1),
            f"max_episode_steps must be an integer >= 1 or None, got {max_episode_steps!r}",
        )
        require(
            isinstance(minimal_action_set, bool | np.bool_),
            f"minimal_action_set must be a bool, got {minimal_action_set!r}",
        )
        if seed is not None:
            seed = _check_seed(seed)
        environment = _import_minatar()

        self.game = game
        self.sticky_action_prob = float(sticky_action_prob)
        self.difficulty_ramping = bool(difficulty_ramping)
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.minimal_action_set = bool(minimal_action_set)
        self.render_mode = None

        self._game = environment(
            game,
            sticky_action_prob=self.sticky_action_prob,
            difficulty_ramping=self.difficulty_ramping,
        )
        if self.minimal_action_set:
            self._action_set = tuple(int(a) for a in self._game.minimal_action_set())
        else:
            self._action_set = tuple(range(N_FULL_ACTIONS))
        rows, cols, channels = self._game.state_shape()
        self.observation_space = spaces.Box(
            low=0, high=1, shape=(channels, rows, cols), dtype=np.uint8
        )
        self.action_space = spaces.Discrete(len(self._action_set))
        # MinAtar's Environment and its game each start with their own unseeded RandomState;
        # Environment.seed makes both share one seeded stream. Seed now, so that a first
        # reset() without a seed is already reproducible.
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0])
        self._game.seed(seed)
        self._steps = 0
        self._done = True  # step() before reset() is a usage error

    @property
    def action_set(self) -> tuple[int, ...]:
        """MinAtar action index of each of this env's actions (identity for the full set)."""
        return self._action_set

    @property
    def executed_action(self) -> int:
        """The MinAtar action index last executed (after stickiness); 0 right after reset."""
        return int(self._game.last_action)

    @property
    def elapsed_steps(self) -> int:
        """Agent steps taken in the current episode."""
        return self._steps

    def _observation(self) -> np.ndarray:
        return np.ascontiguousarray(np.moveaxis(self._game.state(), -1, 0), dtype=np.uint8)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start a new episode; ``seed`` reseeds MinAtar's random stream (see
        docs/environments.md#minatar)."""
        if seed is not None:
            seed = _check_seed(seed)
        super().reset(seed=seed)
        if seed is not None:
            self._game.seed(seed)
        self._game.last_action = 0  # sticky actions: docs/environments.md#minatar
        self._game.reset()
        self._steps = 0
        self._done = False
        return self._observation(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Act once (MinAtar applies stickiness); truncate at ``max_episode_steps``."""
        require(not self._done, "step() called on a finished episode; call reset() first")
        n = len(self._action_set)
        require(
            isinstance(action, int | np.integer) and not isinstance(action, bool)
            and 0 <= int(action) < n,
            f"action must be an integer in [0, {n}), got {action!r}",
        )
        reward, terminal = self._game.act(self._action_set[int(action)])
        self._steps += 1
        terminated = bool(terminal)
        truncated = (
            not terminated
            and self.max_episode_steps is not None
            and self._steps >= self.max_episode_steps
        )
        self._done = terminated or truncated
        return self._observation(), float(reward), terminated, truncated, {}


def make_minatar(
    game: str,
    seed: int,
    sticky_action_prob: float = 0.1,
    difficulty_ramping: bool = True,
    max_episode_steps: int | None = DEFAULT_MAX_EPISODE_STEPS,
    minimal_action_set: bool = False,
) -> MinAtarEnv:
    """One MinAtar ``game`` (one of :data:`GAMES`) seeded with ``seed``.

    The defaults are MinAtar's (sticky p = 0.1, difficulty ramping, full 6-action set; Young
    & Tian 2019) plus a 100_000-step truncation cap; docs/environments.md#minatar states each
    choice. An unknown game or a missing MinAtar install is a :class:`UserError`.
    """
    game = check_game(game)
    return MinAtarEnv(
        game,
        _check_seed(seed),
        sticky_action_prob=sticky_action_prob,
        difficulty_ramping=difficulty_ramping,
        max_episode_steps=max_episode_steps,
        minimal_action_set=minimal_action_set,
    )


def make_minatar_vector(
    game: str, seeds: Sequence[int], **options: Any
) -> gymnasium.vector.VectorEnv:
    """One :func:`make_minatar` sub-env per seed, stepped by a same-step-autoreset
    ``SyncVectorEnv``.

    ``options`` are :func:`make_minatar`'s keyword arguments, shared by all sub-envs. A step
    that ends a sub-env's episode returns its reset observation in ``obs`` and the true last
    observation in ``info["final_obs"][i]`` (an object array, ``None`` where
    ``info["_final_obs"][i]`` is False), as :func:`distalign.envs.make.final_observations`
    expects. ``reset()`` without a seed starts each sub-env from its own seed; gymnasium's
    ``reset(seed=s)`` reseeds sub-env i with ``s + i``.
    """
    game = check_game(game)
    require(
        isinstance(seeds, Sequence | np.ndarray) and not isinstance(seeds, str)
        and len(seeds) >= 1,
        f"seeds must be a non-empty sequence of integers, got {seeds!r}",
    )
    seed_list = [_check_seed(s, "every seed") for s in seeds]
    known = {"sticky_action_prob", "difficulty_ramping", "max_episode_steps",
             "minimal_action_set"}
    unknown = sorted(set(options) - known)
    require(not unknown, f"unknown MinAtar option(s) {unknown}; known: {sorted(known)}")

    def factory(s: int) -> Any:
        return lambda: make_minatar(game, s, **options)

    return gymnasium.vector.SyncVectorEnv(
        [factory(s) for s in seed_list],
        autoreset_mode=gymnasium.vector.AutoresetMode.SAME_STEP,
    )


__all__ = [
    "DEFAULT_MAX_EPISODE_STEPS",
    "GAMES",
    "N_FULL_ACTIONS",
    "MinAtarEnv",
    "make_minatar",
    "make_minatar_vector",
]
