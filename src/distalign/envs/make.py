"""Resolve an environment name to R synchronous sub-environments (one per run).

Names and the protocol each one fixes (never a registry default):

- ``nchain`` (or ``distalign/NChain-v0``): the numpy-vectorised N-Chain of Fig. 3.4 with
  per-run reward settings and per-run generators.
- ``LunarLander-v3`` (alias ``lunarlander``): gymnasium 1.x's name for the dissertation's
  LunarLander-v2 (Fig. 3.8; the v2 id was removed when Box2D's rendering was fixed). We pin
  the discrete lander without wind and the 1,000-step time limit, reported as truncation.
  ``LunarLander-v2`` is refused with a pointer to v3.
- ``minatar:<game>`` (``asterix``, ``breakout``, ``freeway``, ``seaquest``,
  ``space_invaders``): MinAtar with its own defaults made explicit (``envs.minatar``).
- ``atari:<Game>:<protocol>`` with protocol ``noops`` (30 random no-op starts, no sticky
  actions: DQN-Zoo) or ``sticky`` (p = 0.25, no no-op starts: Dopamine, Machado et al.): the
  protocol must be named; ``envs.atari`` holds the preprocessing.
- any other registered gymnasium id with a discrete action space: a
  ``gymnasium.vector.SyncVectorEnv`` of R copies with that id's registry settings.

``mode="eval"`` builds evaluation environments: for Atari the rewards are the raw game score
(learning clips them); elsewhere it changes nothing. All vector envs use same-step autoreset:
a step that ends an episode returns the reset observation and keeps the true last one in
``info["final_obs"]``.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from distalign.errors import UserError, require
from distalign.validation import check_kwargs

NCHAIN_NAMES = ("nchain", "distalign/NChain-v0")
LUNAR_NAMES = ("LunarLander-v3", "lunarlander")
LUNAR_PROTOCOL = {"continuous": False, "enable_wind": False, "max_episode_steps": 1000}
MODES = ("train", "eval")


def describe(env_id: str) -> str:
    """One line naming the environment family an id resolves to (for ``distalign list``)."""
    if env_id in NCHAIN_NAMES:
        return "N-Chain (Fig. 3.4)"
    if env_id in LUNAR_NAMES:
        return "LunarLander-v3, discrete, no wind, 1,000-step limit"
    if env_id.startswith("minatar:"):
        return f"MinAtar {env_id.split(':', 1)[1]}"
    if env_id.startswith("atari:"):
        return f"Atari {env_id.split(':', 1)[1]}"
    return f"gymnasium {env_id}"


def later_env_defaults(env_id: str, env_kwargs=None) -> dict:
    """The environment settings of ``env_id`` whose default changed after release and that
    ``env_kwargs`` (one dict per run, or None) leave at the new default, so that a run's
    identity (checkpoint and part hashes) tells it from one made before the change; empty
    where nothing changed, which leaves every other identity as it was. Today: the no-ops
    Atari protocol's life loss (``distalign.envs.atari.LATER_DEFAULTS``)."""
    if not (isinstance(env_id, str) and env_id.startswith("atari:")) or env_id.count(":") != 2:
        return {}
    from distalign.envs.atari import later_defaults

    set_by_user = {k for kw in env_kwargs or [] if isinstance(kw, dict) for k in kw}
    return later_defaults(env_id.rsplit(":", 1)[1], set_by_user)


def default_preset(env_id: str) -> str:
    """The hyperparameter preset (``distributional.config.PRESETS``) an environment calls
    for when the user names none: its Table A.1 column, or ours for MinAtar."""
    if env_id.startswith("atari:"):
        return "atari"
    if env_id.startswith("minatar:"):
        return "minatar"
    if env_id in LUNAR_NAMES:
        return "lunarlander"
    return "nchain"


def check_env_id(env_id: str) -> str:
    """``env_id`` unchanged if it names an environment this module can build, else one
    UserError saying why. Only the name is checked, nothing is built, so a sweep can refuse
    a misspelt game of a 495-trial grid before any trial starts (``distalign sweep
    --dry-run``) instead of in every trial."""
    require(isinstance(env_id, str) and env_id != "",
            f"an environment name must be a non-empty string, got {env_id!r}")
    if env_id in NCHAIN_NAMES or env_id in LUNAR_NAMES:
        return env_id
    if env_id.startswith("minatar:"):
        from distalign.envs.minatar import check_game

        check_game(env_id.split(":", 1)[1])
        return env_id
    if env_id.startswith("atari:"):
        parts = env_id.split(":")
        require(len(parts) == 3 and parts[2] != "",
                f"Atari needs an explicit protocol: atari:<Game>:noops or atari:<Game>:sticky, "
                f"got {env_id!r}")
        from distalign.envs.atari import PROTOCOLS, canonical_game

        canonical_game(parts[1])
        require(parts[2] in PROTOCOLS, f"unknown Atari protocol {parts[2]!r} in {env_id!r}; "
                                       f"known: {', '.join(sorted(PROTOCOLS))}")
        return env_id
    if env_id == "LunarLander-v2":
        raise UserError("LunarLander-v2 is called LunarLander-v3 in gymnasium 1.x (same task); "
                        "use --env LunarLander-v3")
    if env_id not in gym.registry:
        raise UserError(f"unknown environment {env_id!r}: not nchain, LunarLander-v3, "
                        "minatar:<game>, atari:<Game>:<protocol> or a registered gymnasium id "
                        "(see gymnasium.pprint_registry())")
    return env_id


def make_run_envs(env_id: str, seeds: Sequence[int], env_kwargs: Sequence[dict] | None = None,
                  mode: str = "train") -> gym.vector.VectorEnv:
    """R sub-environments, sub-env r configured by ``env_kwargs[r]`` and seeded by ``seeds[r]``
    alone (its random stream never depends on the other sub-envs: ``docs/seeds.md``).
    N-Chain, MinAtar and Atari apply the seeds at creation / first reset; gymnasium's
    ``SyncVectorEnv`` takes them at ``reset(seed=seeds)``, which the trainer passes."""
    require(mode in MODES, f"mode must be one of {MODES}, got {mode!r}")
    check_env_id(env_id)
    n = len(seeds)
    kwargs = list(env_kwargs) if env_kwargs is not None else [{} for _ in range(n)]
    if len(kwargs) != n:
        raise UserError("need one env_kwargs entry per run")
    check_env_kwargs(env_id, kwargs)
    if env_id in NCHAIN_NAMES:
        from distalign.envs.nchain import NChainSpec, NChainVectorEnv

        try:
            specs = [NChainSpec(**kw) for kw in kwargs]
        except TypeError as e:
            raise UserError(f"bad N-Chain option: {e}") from None
        return NChainVectorEnv(specs, seed=[int(s) for s in seeds])  # chain r: seeds[r]
    if env_id.startswith("minatar:"):
        from distalign.envs.minatar import make_minatar_vector

        _same_kwargs(env_id, kwargs)
        return make_minatar_vector(env_id.split(":", 1)[1], list(seeds), **kwargs[0])
    if env_id.startswith("atari:"):
        parts = env_id.split(":")
        from distalign.envs.atari import make_atari_vector

        _same_kwargs(env_id, kwargs)
        return make_atari_vector(parts[1], parts[2], list(seeds), mode=mode, **kwargs[0])
    if env_id in LUNAR_NAMES:
        _require_box2d()
        env_id = "LunarLander-v3"
        kwargs = [{**LUNAR_PROTOCOL, **kw} for kw in kwargs]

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


def check_env_kwargs(env_id: str, kwargs: Sequence[dict]) -> None:
    """Refuse, naming the argument, environment options the environment does not take or of
    the wrong type (by its constructor's annotations) before anything is built: a wrong
    ``--env-arg`` would otherwise be a TypeError deep inside a constructor, or pass silently
    until the first step."""
    import dataclasses

    for kw in kwargs:
        require(isinstance(kw, dict), f"environment options must be a mapping, got {kw!r}")
        if not kw:
            continue
        if env_id in NCHAIN_NAMES:
            from distalign.envs.nchain import NChainSpec

            check_kwargs(NChainSpec, kw, "N-Chain option")
        elif env_id.startswith("minatar:"):
            from distalign.envs.minatar import make_minatar

            check_kwargs(make_minatar, kw, "MinAtar option", fixed=("game", "seed"))
        elif env_id.startswith("atari:"):
            from distalign.envs.atari import AtariProtocol, make_atari_vector

            fields = {f.name: f.type for f in dataclasses.fields(AtariProtocol)
                      if f.name != "name"}
            check_kwargs(make_atari_vector, kw, "Atari option",
                         fixed=("game", "protocol", "seeds", "mode"), extra=fields)
        else:
            _check_gym_kwargs("LunarLander-v3" if env_id in LUNAR_NAMES else env_id, kw)


def _check_gym_kwargs(env_id: str, kw: dict) -> None:
    """gym.make's own options plus the keyword arguments of the id's constructor."""
    try:
        spec = gym.spec(env_id)
        creator = spec.entry_point
        if isinstance(creator, str):
            creator = gym.envs.registration.load_env_creator(creator)
    except Exception:  # noqa: BLE001 - not loadable here: gym.make will say why
        return
    extra = {"max_episode_steps": "int | None", "disable_env_checker": "bool | None"}
    check_kwargs(creator, kw, f"{env_id} option", extra=extra)


def _same_kwargs(env_id: str, kwargs: list[dict]) -> None:
    require(all(kw == kwargs[0] for kw in kwargs),
            f"{env_id}: runs trained together must share their environment options")


def _require_box2d() -> None:
    try:
        import Box2D  # noqa: F401
    except ImportError:
        raise UserError("LunarLander needs Box2D: pip install 'distalign[box2d]'") from None


def reports_game_scores(env_id: str) -> bool:
    """Whether ``env_id``'s training envs report whole-game scores (``game_scores``): Atari,
    whose learning rewards are clipped and whose no-ops episodes end at every life lost. For
    every other name a training episode's summed reward is its score."""
    return env_id.startswith("atari:")


def game_scores(ended: np.ndarray, info: dict) -> dict[int, float]:
    """Sub-env -> raw score of the game that ended this step (Atari training envs): only
    ``ended`` sub-envs whose whole game ended, not those that lost a life."""
    from distalign.envs.atari import GAME_SCORE

    final = info.get("final_info", {})
    if GAME_SCORE not in final:
        return {}
    mask = final[f"_{GAME_SCORE}"]
    return {int(r): float(final[GAME_SCORE][r]) for r in np.flatnonzero(ended) if mask[r]}


def final_observations(obs: np.ndarray, ended: np.ndarray, info: dict) -> np.ndarray:
    """The observation each sub-env actually reached this step (the bootstrap state)."""
    if not ended.any():
        return obs
    out = np.array(obs, copy=True)
    final = info["final_obs"]
    for r in np.flatnonzero(ended):
        out[r] = final[r]
    return out
