"""``distalign.evaluate(model, env, episodes)`` and the episodes behind ``distalign eval``.

A quantile model is evaluated by the engine's own protocol
(:func:`distalign.distributional.trainer.evaluate`: epsilon_eval-greedy episodes, Atari's raw
game score), on evaluation environments seeded ``seed + 10,000`` by default like ``distalign
train``'s final evaluation. A preference model acts with its mean (or most likely) action in
a single environment; MetaWorld tasks (``metaworld:<task>``) also report the success rate.

Videos (``video=DIR``) are gymnasium's ``RecordVideo`` around one evaluation environment that
renders ``rgb_array`` frames (LunarLander, Atari, MetaWorld, classic control); they need
MoviePy, the ``video`` extra.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from distalign.api import envs as E
from distalign.api.model_file import ModelFileError, check_spaces, space_to_dict
from distalign.errors import UserError, require

VIDEO_MISSING = "recording videos needs MoviePy: pip install 'distalign[video]'"


def _require_moviepy() -> None:
    try:
        import moviepy  # noqa: F401
    except ImportError:
        raise UserError(VIDEO_MISSING) from None


def recording(env: Any, folder: str | Path, prefix: str, episodes: int | None = None) -> Any:
    """``env`` wrapped to record its first ``episodes`` episodes (all if None) into ``folder``
    as MP4 (rgb_array frames). Only those: the autoreset after the last one starts an
    episode nobody plays."""
    _require_moviepy()
    from gymnasium.wrappers import RecordVideo

    if getattr(env, "render_mode", None) is None:
        modes = (getattr(env, "metadata", None) or {}).get("render_modes", [])
        require("rgb_array" in modes, f"{E.describe(env)} renders no rgb_array frames, so no "
                                      "video can be recorded from it")
        env.unwrapped.render_mode = "rgb_array"
    require(env.render_mode == "rgb_array", f"videos need rgb_array frames; {E.describe(env)} "
                                            f"renders {env.render_mode!r}")
    return RecordVideo(env, str(folder), name_prefix=prefix, disable_logger=True,
                       episode_trigger=lambda i: episodes is None or i < episodes)


def _one_env(spec: Any, seed: int, env_kwargs: dict | None, mode: str = "eval",
             render: bool = False) -> Any:
    """One evaluation environment (not vectorised) from an id, an object or a factory.
    ``render``: it will render frames; MuJoCo (MetaWorld) then needs an off-screen OpenGL
    backend, EGL unless ``MUJOCO_GL`` says otherwise (read when mujoco is first imported)."""
    import gymnasium as gym

    if isinstance(spec, str):
        if spec.startswith("metaworld:"):
            if render and "mujoco" not in sys.modules:
                os.environ.setdefault("MUJOCO_GL", "egl")
            from distalign.envs.metaworld import make_env

            return make_env(spec.split(":", 1)[1], seed)
        from distalign.envs.make import make_run_envs

        vec = make_run_envs(spec, [seed], [dict(env_kwargs or {})], mode=mode)
        if not isinstance(vec, gym.vector.SyncVectorEnv):
            vec.close()
            raise UserError(f"{spec} is simulated as a batch ({type(vec).__name__}) and renders "
                            "no frames; videos come from gymnasium environments (LunarLander, "
                            "Atari, MetaWorld, classic control)")
        return vec.envs[0]
    if isinstance(spec, gym.Env):
        return spec
    if callable(spec):
        return E._checked(spec(), "the env factory")
    raise UserError(f"env must be {E.ENV_HELP}; got {type(spec).__name__}")


def _default_env(model: Any, env: Any) -> tuple[Any, dict | None]:
    if env is not None:
        return env, None
    require(getattr(model, "env_id", None) or (getattr(model, "info", {}) or {}).get("task"),
            f"this {type(model).__name__} was not trained on a named environment: pass env")
    if getattr(model, "env_id", None):
        return model.env_id, model.env_kwargs or None
    return f"metaworld:{model.info['task']}", None


def evaluation(model: Any, env: Any = None, episodes: int = 10, *, seed: int | None = None,
               env_kwargs: dict | None = None, video: str | Path | None = None
               ) -> dict[str, Any]:
    """``mean_return`` over ``episodes`` evaluation episodes (and ``success_rate`` where the
    environment reports success), with the environment and seed used and the videos
    written."""
    from distalign.api.deep import QuantileModel
    from distalign.api.preference import PreferenceModel
    from distalign.validation import check_seed

    require(isinstance(episodes, int) and episodes >= 1,
            f"episodes must be an integer >= 1, got {episodes!r}")
    given_kwargs = env_kwargs
    env, recorded_kwargs = _default_env(model, env)
    env_kwargs = given_kwargs if given_kwargs is not None else recorded_kwargs
    out: dict[str, Any] = {"env": E.describe(env), "episodes": episodes}
    if isinstance(model, QuantileModel):
        from distalign.distributional.trainer import eval_seed

        model._require_agent()
        seed = eval_seed(model.seed) if seed is None else check_seed(seed)
        out["seed"] = seed
        if video is None:
            out["mean_return"] = _quantile_episodes(model, env, env_kwargs, episodes, seed)
            return out
        one = recording(_one_env(env, seed, env_kwargs), video, model.config.algo, episodes)
        try:
            out["mean_return"] = _quantile_episodes(model, one, None, episodes, seed)
        finally:
            one.close()
        out["videos"] = sorted(str(p) for p in Path(video).glob("*.mp4"))
        return out
    require(isinstance(model, PreferenceModel) or hasattr(model, "predict"),
            f"cannot evaluate a {type(model).__name__}")
    seed = model.seed + 10_000 if seed is None else check_seed(seed)
    out["seed"] = seed
    one = _one_env(env, seed, env_kwargs, render=video is not None)
    owned = one is not env  # made here from an id or a factory; an object stays the caller's
    # MetaWorld environments are seeded when made (make_env); others at their first reset
    first_seed = None if isinstance(env, str) and env.startswith("metaworld:") else seed
    try:
        if hasattr(model, "observation_space") and model.observation_space is not None:
            meta = {"observation_space": space_to_dict(model.observation_space),
                    "action_space": space_to_dict(model.action_space)}
            check_spaces(meta, one.observation_space, one.action_space,
                         f"this {type(model).__name__}")
        if video is not None:
            one = recording(one, video, type(model).__name__.lower(), episodes)
            owned = True
        out.update(_policy_episodes(model, one, episodes, first_seed))
    except Exception as e:
        if video is not None and type(e).__module__.split(".")[0] == "mujoco":
            raise UserError(f"MuJoCo cannot render frames here ({str(e).splitlines()[0][:120]}"
                            "); set MUJOCO_GL=egl or MUJOCO_GL=osmesa") from None
        raise
    finally:
        if owned:
            one.close()
    if video is not None:
        out["videos"] = sorted(str(p) for p in Path(video).glob("*.mp4"))
    return out


def _quantile_episodes(model: Any, env: Any, env_kwargs: dict | None, episodes: int,
                       seed: int) -> float:
    from distalign.distributional.trainer import evaluate

    with E.engine_env(env, 1, env_kwargs) as h:
        obs_space, act_space = E.spaces_of(h, seed)
        meta = {"observation_space": space_to_dict(model.observation_space),
                "action_space": space_to_dict(model.action_space)}
        check_spaces(meta, obs_space, act_space, f"this {type(model).__name__}")
        return float(evaluate(model.agent, h.env_id, [seed], h.env_kwargs, episodes)[0])


def _policy_episodes(model: Any, env: Any, episodes: int, seed: int | None
                     ) -> dict[str, float]:
    """Episodes of ``model.predict`` (deterministic) in one environment: the mean return and,
    where ``info["success"]`` exists (MetaWorld), the fraction of episodes that succeeded at
    some step."""
    returns, successes, reported = [], [], False
    for i in range(episodes):
        obs, _ = env.reset(seed=seed if i == 0 else None)
        total, success, done = 0.0, False, False
        while not done:
            action = model.predict(np.asarray(obs, dtype=np.float32)
                                   if model.kind != "tabular" else obs)
            obs, reward, term, trunc, info = env.step(action)
            total += float(reward)
            if "success" in info:
                reported = True
                success |= bool(info["success"])
            done = bool(term or trunc)
        returns.append(total)
        successes.append(success)
    out = {"mean_return": float(np.mean(returns))}
    if reported:
        out["success_rate"] = float(np.mean(successes))
    return out


def evaluate(model: Any, env: Any = None, episodes: int = 10, *, seed: int | None = None,
             env_kwargs: dict | None = None) -> float:
    """The mean undiscounted return of ``model`` over ``episodes`` evaluation episodes on
    ``env`` (an id, a ``gymnasium.Env`` or a factory; default: the id it was trained on).
    A model made for other observation or action spaces than ``env``'s is refused in one
    line (:class:`~distalign.api.model_file.ModelFileError`)."""
    return evaluation(model, env, episodes, seed=seed, env_kwargs=env_kwargs)["mean_return"]


__all__ = ["VIDEO_MISSING", "ModelFileError", "evaluate", "evaluation", "recording"]
