"""Resolve an environment name to R synchronous sub-environments (one per run).

``nchain`` (or ``distalign/NChain-v0``) gives the numpy-vectorised N-Chain with per-run
reward settings; any other registered gymnasium id with a discrete action space gives a
``gymnasium.vector.SyncVectorEnv`` of R copies. Both use same-step autoreset, so a step that
ends an episode returns the reset observation and keeps the true last one in
``info["final_obs"]``.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from distalign.errors import UserError

NCHAIN_NAMES = ("nchain", "distalign/NChain-v0")


def make_run_envs(env_id: str, seeds: Sequence[int],
                  env_kwargs: Sequence[dict] | None = None) -> gym.vector.VectorEnv:
    """R sub-environments, sub-env r configured by ``env_kwargs[r]``."""
    n = len(seeds)
    kwargs = list(env_kwargs) if env_kwargs is not None else [{} for _ in range(n)]
    if len(kwargs) != n:
        raise UserError("need one env_kwargs entry per run")
    if env_id in NCHAIN_NAMES:
        from distalign.envs.nchain import NChainSpec, NChainVectorEnv

        try:
            specs = [NChainSpec(**kw) for kw in kwargs]
        except TypeError as e:
            raise UserError(f"bad N-Chain option: {e}") from None
        return NChainVectorEnv(specs, seed=int(seeds[0]))
    if env_id not in gym.registry:
        raise UserError(f"unknown environment {env_id!r}: not 'nchain' and not a registered "
                        "gymnasium id (see gymnasium.pprint_registry())")

    def factory(kw):
        return lambda: gym.make(env_id, **kw)

    try:
        probe = gym.make(env_id, **kwargs[0])
    except Exception as e:  # noqa: BLE001 - any failure to build the env is a user error here
        raise UserError(f"cannot create environment {env_id!r}: {e}") from None
    if not isinstance(probe.action_space, gym.spaces.Discrete):
        probe.close()
        raise UserError(f"environment {env_id!r} has action space {probe.action_space}; "
                        "the quantile learners need a discrete action space")
    probe.close()
    return gym.vector.SyncVectorEnv([factory(kw) for kw in kwargs],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


def final_observations(obs: np.ndarray, ended: np.ndarray, info: dict) -> np.ndarray:
    """The observation each sub-env actually reached this step (the bootstrap state)."""
    if not ended.any():
        return obs
    out = np.array(obs, copy=True)
    final = info["final_obs"]
    for r in np.flatnonzero(ended):
        out[r] = final[r]
    return out
