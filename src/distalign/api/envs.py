"""What ``env`` may be in the public API, and how it reaches the seed-batched engine.

The engine (:func:`distalign.distributional.trainer.train` and ``evaluate``) builds its
environments from a *name* through :func:`distalign.envs.make.make_run_envs`, one sub-env per
run, so that every run's environment is made and seeded the same way alone or in a batch. The
API also takes environments the user already has:

* an id string: ``"CartPole-v1"``, ``"nchain"``, ``"LunarLander-v3"``, ``"minatar:breakout"``,
  ``"atari:Pong:noops"`` (what ``distalign train --env`` takes);
* a ``gymnasium.Env`` instance (one run; the model trains and evaluates on that very object
  and never closes it: it stays the caller's);
* a factory, any callable returning a ``gymnasium.Env`` (called once per environment needed:
  training, each evaluation round);
* a ``gymnasium.vector.SyncVectorEnv`` whose sub-environments are the runs (one for
  ``learn``, R for ``learn_many``).

The last three reach the engine under a temporary gymnasium id (``distalign-api/...``)
registered for the duration of one call and removed after it; the engine then builds and
vectorises them exactly as it does any registered id. The environment handed back is a thin
shell around the user's: gymnasium's ``make`` stamps a spec on what it builds, and the shell
takes that stamp instead of the user's environment.
"""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from distalign.errors import UserError, require

_COUNTER = itertools.count()
PREFIX = "distalign-api"

ENV_HELP = ("an environment id (e.g. 'CartPole-v1', 'nchain', 'atari:Pong:noops'), a "
            "gymnasium.Env, a function returning one, or a gymnasium.vector.SyncVectorEnv")


class _Shell(gym.Env):
    """A user's environment as gymnasium's ``make`` sees it. ``owned``: the shell made it (from
    a factory) and closes it; otherwise closing is the user's business."""

    def __init__(self, env: gym.Env, owned: bool) -> None:
        self.inner = env
        self.owned = owned
        self.observation_space = env.observation_space
        self.action_space = env.action_space
        self.metadata = getattr(env, "metadata", {})
        self.render_mode = getattr(env, "render_mode", None)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        return self.inner.reset(seed=seed, options=options)

    def step(self, action):
        return self.inner.step(action)

    def render(self):
        return self.inner.render()

    def close(self) -> None:
        if self.owned:
            self.inner.close()


def _checked(env: Any, where: str) -> gym.Env:
    require(isinstance(env, gym.Env),
            f"{where} returned {type(env).__name__}, not a gymnasium.Env")
    return env


@dataclass
class EngineEnv:
    """How one call passes its environment to the engine: ``env_id`` and ``env_kwargs`` for
    ``make_run_envs``; ``record`` is the id a model file keeps (None for objects, which cannot
    be saved); ``reusable``: the engine may build more than one (an instance can be only one,
    so evaluation rounds during training would interrupt its training episodes)."""

    env_id: str
    env_kwargs: list[dict] | None
    record: str | None
    description: str
    reusable: bool


def describe(env: Any) -> str:
    """A short name for an environment given in any accepted form (for messages and files)."""
    if isinstance(env, str):
        return env
    if isinstance(env, gym.vector.VectorEnv):
        return f"{type(env).__name__} of {env.num_envs}"
    if isinstance(env, gym.Env):
        spec = getattr(env, "spec", None)
        return getattr(spec, "id", None) or type(env.unwrapped).__name__
    return getattr(env, "__name__", type(env).__name__)


@contextlib.contextmanager
def engine_env(env: Any, n_runs: int = 1, env_kwargs: Mapping | Sequence[Mapping] | None = None
               ) -> Iterator[EngineEnv]:
    """The engine's view of ``env`` for ``n_runs`` runs, valid inside the ``with`` block.

    ``env_kwargs`` (options of an id, like ``distalign train --env-arg``) apply to id strings
    only: one mapping for every run, or one per run."""
    require(isinstance(n_runs, int) and n_runs >= 1, f"n_runs must be >= 1, got {n_runs!r}")
    if isinstance(env, str):
        kwargs = None
        if env_kwargs is not None:
            if isinstance(env_kwargs, Mapping):
                kwargs = [dict(env_kwargs) for _ in range(n_runs)]
            else:
                kwargs = [dict(k) for k in env_kwargs]
                require(len(kwargs) == n_runs,
                        f"env_kwargs has {len(kwargs)} entries for {n_runs} runs")
        yield EngineEnv(env, kwargs, env, env, True)
        return
    require(env_kwargs is None, "env_kwargs apply to environment ids only; configure an "
                                "environment object or factory yourself")
    if isinstance(env, gym.vector.VectorEnv):
        if not isinstance(env, gym.vector.SyncVectorEnv):
            raise UserError(f"a {type(env).__name__} cannot be split into runs; pass a "
                            "function returning one environment, or a SyncVectorEnv")
        require(env.num_envs == n_runs, f"the vector env has {env.num_envs} sub-environments "
                                        f"for {n_runs} run(s); give one per run")
        instances = list(env.envs)
        kind, reusable = "instances", False
    elif isinstance(env, gym.Env):
        require(n_runs == 1, f"one environment object cannot serve {n_runs} runs; pass a "
                             "factory or an id")
        instances = [env]
        kind, reusable = "instances", False
    elif callable(env):
        instances, kind, reusable = [], "factory", True
    else:
        raise UserError(f"env must be {ENV_HELP}; got {type(env).__name__}")

    env_id = f"{PREFIX}/Env{next(_COUNTER)}-v0"
    if kind == "factory":
        factory: Callable[[], Any] = env

        def creator() -> gym.Env:
            return _Shell(_checked(factory(), "the env factory"), owned=True)
    else:
        def creator(index: int = 0) -> gym.Env:
            return _Shell(instances[index], owned=False)

    gym.register(env_id, entry_point=creator, order_enforce=False, disable_env_checker=True)
    try:
        kwargs = [{"index": r} for r in range(n_runs)] if kind == "instances" and n_runs > 1 \
            else None
        yield EngineEnv(env_id, kwargs, None, describe(env), reusable)
    finally:
        gym.registry.pop(env_id, None)


def spaces_of(engine: EngineEnv, seed: int = 0) -> tuple[gym.Space, gym.Space]:
    """(observation space, action space) of one run's environment: built once and closed
    (a borrowed instance is only looked at)."""
    from distalign.envs.make import make_run_envs

    env = make_run_envs(engine.env_id, [seed], engine.env_kwargs[:1] if engine.env_kwargs
                        else None)
    try:
        return env.single_observation_space, env.single_action_space
    finally:
        env.close()
