"""Atari 2600 (ALE) environments with the evaluation protocol fixed explicitly.

:func:`make_atari` builds ``ale_py.env.AtariEnv`` with frame skip 1 and sets every protocol
choice of an :class:`AtariProtocol` itself (``"noops"``: DQN-Zoo's, Table A.2; ``"sticky"``:
Dopamine's / Machado et al. 2018's, Table A.3), so nothing is left to registry defaults.
:data:`GAMES_55`, :data:`REFERENCE_SCORES` and :data:`REPORTED` are transcribed from
appendix A.3, where the tables disagree in four RANDOM/HUMAN cells (which value is kept and
why) and Table A.2's Skiing score is a likely typo kept as printed.
The protocol, the reference data and those choices: docs/environments.md#atari.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from distalign.errors import UserError, require
from distalign.validation import check_config

MODES = ("train", "eval")
BACKENDS = ("sync", "ale")

# ---------------------------------------------------------------------------------------------
# protocol
# ---------------------------------------------------------------------------------------------


def _is_int(value: Any) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


@dataclass(frozen=True)
class AtariProtocol:
    """One Atari evaluation protocol, every setting explicit (Sec. 3.3.3, Machado et al. 2018).

    ``noop_max``: at each reset a uniform number in 1..noop_max of no-op frames is played
    (0: none). ``repeat_action_probability``: the ALE's sticky-action probability, applied at
    every emulator frame. ``frame_skip``: emulator frames per agent step, the action repeated
    and the rewards summed; the observation is the maximum of the last two frames.
    ``screen_size`` x ``screen_size`` grayscale screens, ``frame_stack`` of them per
    observation (zero-padded after a reset, as Dopamine's agent and ale-py's C++ vector env
    do). ``full_action_space=False`` is the minimal action set of both frameworks.
    ``max_frames``: the ALE's per-episode emulator-frame cap (108,000 frames = 30 minutes);
    the step that reaches it is *truncated*, not terminated, so learners keep bootstrapping.
    ``clip_rewards``: rewards become their sign (-1, 0, 1) for learning (DQN, QR-DQN, and both
    frameworks); evaluation environments always report the raw game score.

    ``terminal_on_life_loss``: each protocol follows its framework. DQN-Zoo, whose agents
    give Table A.2's columns, trains with ``zero_discount_on_life_loss=True`` (a life lost
    cuts the bootstrap, the game goes on; ``processors.atari`` in deepmind/dqn_zoo), so
    ``noops`` defaults to True. Dopamine trains with ``terminal_on_life_loss=False``, as
    Machado et al. 2018 recommend (the life counter is game-specific knowledge that a general
    agent should not get), so ``sticky`` defaults to False. Table A.1 says nothing about it;
    ``terminal_on_life_loss=False`` gives the other reading under no-ops. (Before this was the
    no-ops default, it was False there too: :data:`LATER_DEFAULTS` keeps run identities
    apart.) When True, a step that loses a life (with lives left) reports ``terminated=True``
    but the game and the frame stack go on: the next ``reset()`` without a seed neither restarts the
    emulator nor plays no-ops, which is DQN-Zoo's zero discount. (Gymnasium's own
    ``AtariPreprocessing(terminal_on_life_loss=True)`` is not used: under autoreset it would
    restart the whole game at every life lost, which neither framework does.) Evaluation
    environments ignore it, so that scores are whole-game scores.
    """

    name: str
    noop_max: int
    repeat_action_probability: float
    frame_skip: int = 4
    screen_size: int = 84
    frame_stack: int = 4
    full_action_space: bool = False
    max_frames: int = 108_000
    terminal_on_life_loss: bool = False
    clip_rewards: bool = True

    def __post_init__(self) -> None:
        require(isinstance(self.name, str) and self.name != "", "protocol name must be a string")
        for field, low in (("noop_max", 0), ("frame_skip", 1), ("screen_size", 1),
                           ("frame_stack", 1), ("max_frames", 1)):
            value = getattr(self, field)
            require(_is_int(value) and int(value) >= low,
                    f"{field} must be an integer >= {low}, got {value!r}")
            object.__setattr__(self, field, int(value))
        p = self.repeat_action_probability
        require(isinstance(p, int | float | np.integer | np.floating) and not isinstance(p, bool)
                and 0.0 <= float(p) <= 1.0,
                f"repeat_action_probability must lie in [0, 1], got {p!r}")
        object.__setattr__(self, "repeat_action_probability", float(p))
        for field in ("full_action_space", "terminal_on_life_loss", "clip_rewards"):
            value = getattr(self, field)
            require(isinstance(value, bool | np.bool_), f"{field} must be a bool, got {value!r}")
            object.__setattr__(self, field, bool(value))
        check_config(self)  # last: the inputs above may be numpy scalars

    def with_overrides(self, **overrides: Any) -> AtariProtocol:
        """Copy with some fields replaced; unknown names are a :class:`UserError`."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - names)
        require(not unknown, f"unknown Atari protocol option(s) {unknown}; known: {sorted(names)}")
        return dataclasses.replace(self, **overrides)


#: The two protocols of Sec. 3.3.3: DQN-Zoo's 30 no-op starts (Table A.2) and Dopamine's
#: sticky actions with p = 0.25 (Table A.3, Machado et al. 2018).
PROTOCOLS: dict[str, AtariProtocol] = {
    "noops": AtariProtocol(name="noops", noop_max=30, repeat_action_probability=0.0,
                           terminal_on_life_loss=True),
    "sticky": AtariProtocol(name="sticky", noop_max=0, repeat_action_probability=0.25),
}

#: Protocol defaults changed after release: protocol -> {field: the value it had before}.
#: A run that takes the new default is another run than one made before the change, so
#: :func:`later_defaults` puts it into run identities (checkpoint and part hashes).
LATER_DEFAULTS: dict[str, dict[str, Any]] = {"noops": {"terminal_on_life_loss": False}}


def later_defaults(protocol: str, set_by_user: Collection[str] = ()) -> dict[str, Any]:
    """The fields of ``protocol`` whose default changed after release and that the user does
    not set (``set_by_user``), with their current value (empty for every other protocol)."""
    before = LATER_DEFAULTS.get(protocol, {})
    return {k: getattr(PROTOCOLS[protocol], k) for k, old in before.items()
            if k not in set_by_user and getattr(PROTOCOLS[protocol], k) != old}


def resolve_protocol(protocol: str | AtariProtocol, **overrides: Any) -> AtariProtocol:
    """The :class:`AtariProtocol` named by ``protocol`` (or given), with ``overrides`` applied."""
    if isinstance(protocol, AtariProtocol):
        base = protocol
    else:
        require(isinstance(protocol, str) and protocol in PROTOCOLS,
                f"unknown Atari protocol {protocol!r}; known: {sorted(PROTOCOLS)}")
        base = PROTOCOLS[protocol]
    return base.with_overrides(**overrides) if overrides else base


# ---------------------------------------------------------------------------------------------
# game names
# ---------------------------------------------------------------------------------------------

# ROMs that ale-py ships without a single-player mode (its v5 registration skips them too).
_MULTIPLAYER_ONLY = frozenset({"combat", "joust", "maze_craze", "warlords"})


def _key(name: str) -> str:
    """Spelling-insensitive key: "SpaceInvaders", "space_invaders", "spaceinvaders" agree."""
    return re.sub(r"[^a-z0-9]", "", name.lower())


def _rom_table() -> dict[str, str]:
    try:
        from ale_py import roms
    except ImportError:
        raise UserError("Atari needs ale-py: pip install 'distalign[atari]'") from None

    table = {}
    for rom in roms.get_all_rom_ids():
        if rom not in _MULTIPLAYER_ONLY:
            table[_key(rom)] = rom
    return table


_ROMS: dict[str, str] | None = None


def _rom_id(game: str) -> str:
    """ale-py's snake_case ROM id of ``game`` (any spelling); UserError if there is none."""
    global _ROMS
    if _ROMS is None:
        _ROMS = _rom_table()
    rom = _ROMS.get(_key(game)) if isinstance(game, str) else None
    if rom is None:
        raise UserError(f"unknown Atari game {game!r}: use a name such as 'Pong' or "
                        "'space_invaders' (see distalign.envs.atari.GAMES_55, or "
                        "ale_py.roms.get_all_rom_ids() for every ROM)")
    return rom


def canonical_game(game: str) -> str:
    """CamelCase name of ``game`` as Table A.2 spells it ("space_invaders" -> "SpaceInvaders")."""
    rom = _rom_id(game)
    return _CAMEL_BY_KEY.get(_key(rom), rom.title().replace("_", ""))


# ---------------------------------------------------------------------------------------------
# single environment
# ---------------------------------------------------------------------------------------------


def _sign_reward(reward: SupportsFloat) -> float:
    """Reward clipping of DQN (Mnih et al. 2015) and both frameworks: the sign of the reward."""
    return float(np.sign(float(reward)))


class _SeedOnFirstReset(gym.Wrapper):
    """Apply ``seed`` at the first ``reset()`` that is given none.

    So that an environment built for run r is reproducible by construction, whether the caller
    seeds its first reset (gymnasium's convention) or not; an explicit seed always wins.
    """

    def __init__(self, env: gym.Env, seed: int) -> None:
        super().__init__(env)
        self._first_seed: int | None = seed

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is None:
            seed = self._first_seed
        self._first_seed = None
        return self.env.reset(seed=seed, options=options)


#: ``info`` key of a training step that ends a whole game: the game's raw score (unclipped,
#: every life). Training returns are reported as DQN-Zoo and Dopamine report them -- per
#: game, in game points -- while learning sees clipped rewards and, under ``noops``, a
#: terminal at every life lost. With same-step autoreset the key sits in
#: ``info["final_info"]`` (mask ``info["final_info"]["_game_score"]``).
GAME_SCORE = "game_score"


class _GameScore(gym.Wrapper):
    """Sum the raw reward over a whole game; put it in ``info[GAME_SCORE]`` at its last step.

    Sits below the life-loss and clipping wrappers, so a life lost (which does not reset the
    emulator) continues the sum, and the frame cap's truncation ends the game as it ends the
    episode."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._score = 0.0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._score = 0.0
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._score += float(reward)
        if terminated or truncated:
            info = {**info, GAME_SCORE: self._score}
        return obs, reward, terminated, truncated, info


class _LifeLossTerminal(gym.Wrapper):
    """``terminated=True`` when a life is lost, the game going on (DQN-Zoo's zero discount).

    The following ``reset()`` (the vector env's autoreset) returns the current observation
    without touching the emulator, unless the game is really over or a seed is given.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._lives = 0
        self._resume: tuple[Any, dict[str, Any]] | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        resume, self._resume = self._resume, None
        if resume is not None and seed is None:
            return resume
        obs, info = self.env.reset(seed=seed, options=options)
        self._lives = self.env.unwrapped.ale.lives()
        return obs, info

    def step(self, action: Any):
        self._resume = None
        obs, reward, terminated, truncated, info = self.env.step(action)
        lives = self.env.unwrapped.ale.lives()
        if not (terminated or truncated) and 0 < lives < self._lives:
            terminated = True
            self._resume = (obs, dict(info))
        self._lives = lives
        return obs, reward, terminated, truncated, info


def _check_seed(seed: Any) -> int:
    require(_is_int(seed) and int(seed) >= 0, f"seed must be an integer >= 0, got {seed!r}")
    return int(seed)


def _check_mode(mode: Any) -> str:
    require(mode in MODES, f"mode must be one of {MODES}, got {mode!r}")
    return mode


def _require_opencv() -> None:
    try:
        import cv2  # noqa: F401
    except ImportError:
        raise UserError("Atari preprocessing needs OpenCV: pip install 'distalign[atari]' "
                        "(or opencv-python-headless)") from None


def _build(rom: str, proto: AtariProtocol, mode: str) -> gym.Env:
    """AtariEnv -> AtariPreprocessing -> FrameStackObservation [-> game score -> life loss
    -> sign] (the bracket in ``mode="train"`` only)."""
    from ale_py.env import AtariEnv
    from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation, TransformReward

    # Frame skip 1 in the ALE: AtariPreprocessing repeats the action and max-pools the last
    # two frames. Grayscale inner observations: the wrapper reads the screen from the ALE
    # itself, and this spares an RGB copy per emulator frame.
    env: gym.Env = AtariEnv(
        game=rom, obs_type="grayscale", frameskip=1,
        repeat_action_probability=proto.repeat_action_probability,
        full_action_space=proto.full_action_space,
        max_num_frames_per_episode=proto.max_frames,
    )
    env = AtariPreprocessing(
        env, noop_max=proto.noop_max, frame_skip=proto.frame_skip,
        screen_size=proto.screen_size, terminal_on_life_loss=False,
        grayscale_obs=True, grayscale_newaxis=False, scale_obs=False,
    )
    env = FrameStackObservation(env, proto.frame_stack, padding_type="zero")
    if mode == "train":
        env = _GameScore(env)
    if mode == "train" and proto.terminal_on_life_loss:
        env = _LifeLossTerminal(env)
    if mode == "train" and proto.clip_rewards:
        env = TransformReward(env, _sign_reward)
    return env


def make_atari(game: str, protocol: str | AtariProtocol, seed: int, mode: str = "train",
               **overrides: Any) -> gym.Env:
    """One preprocessed Atari environment; observations are uint8 (frame_stack, 84, 84).

    ``protocol`` is ``"noops"``, ``"sticky"`` or an :class:`AtariProtocol`; ``overrides``
    replace its fields (e.g. ``max_frames=400``). ``seed`` is applied at the first reset that
    is not given one (it seeds both the no-op draws and the ALE's sticky-action generator).
    ``mode="train"`` clips rewards to their sign (if the protocol says so) and applies
    ``terminal_on_life_loss``; ``mode="eval"`` reports raw scores over whole games.
    """
    rom = _rom_id(game)
    proto = resolve_protocol(protocol, **overrides)
    seed = _check_seed(seed)
    mode = _check_mode(mode)
    _require_opencv()
    return _SeedOnFirstReset(_build(rom, proto, mode), seed)


# ---------------------------------------------------------------------------------------------
# vector environment
# ---------------------------------------------------------------------------------------------


class _AleVectorAdapter(gym.vector.VectorWrapper):
    """ale-py's C++ ``AtariVectorEnv`` under the contract of the ``sync`` backend.

    Seeds sub-env r with ``seeds[r]`` at the first reset given no seed, accepts a list of
    seeds, casts actions to int64 and rewards to float64 (the C++ side returns int32), and
    adds the ``info["_final_obs"]`` mask next to the dense ``info["final_obs"]`` array.
    With ``train=True`` it reports each finished game's raw score as the sync backend does
    (``info["final_info"][GAME_SCORE]``), so it clips rewards itself (``clip``) where the
    C++ side would have dropped the raw ones.
    """

    def __init__(self, env: gym.vector.VectorEnv, seeds: Sequence[int], train: bool = False,
                 clip: bool = False) -> None:
        super().__init__(env)
        self._first_seeds: np.ndarray | None = np.asarray(seeds, dtype=np.int64)
        self._train, self._clip = train, clip
        self._scores = np.zeros(len(seeds))

    def reset(self, *, seed: int | Sequence[int] | None = None,
              options: dict[str, Any] | None = None):
        if seed is None:
            seed = self._first_seeds
        elif not _is_int(seed):
            seed = np.asarray(seed, dtype=np.int64)
        else:
            seed = int(seed)
        self._first_seeds = None
        self._scores[:] = 0.0
        return self.env.reset(seed=seed, options=options)

    def step(self, actions: Any):
        obs, rewards, terminated, truncated, info = self.env.step(
            np.asarray(actions, dtype=np.int64))
        rewards = np.asarray(rewards, dtype=np.float64)
        ended = np.logical_or(terminated, truncated)
        if "final_obs" in info:
            info["_final_obs"] = ended
        if self._train:
            self._scores += rewards
            if ended.any():
                info["final_info"] = {GAME_SCORE: np.where(ended, self._scores, 0.0),
                                      f"_{GAME_SCORE}": ended.copy()}
                info["_final_info"] = ended.copy()
                self._scores[ended] = 0.0
            if self._clip:
                rewards = np.sign(rewards)
        return obs, rewards, terminated, truncated, info


def _ale_vector(rom: str, proto: AtariProtocol, seeds: list[int], mode: str
                ) -> gym.vector.VectorEnv:
    from ale_py.vector_env import AtariVectorEnv

    require(not (mode == "train" and proto.terminal_on_life_loss),
            "backend='ale' cannot do terminal_on_life_loss (the noops protocol's default, as "
            "DQN-Zoo): ale-py's life_loss_info does not fill info['final_obs'] on a life lost; "
            "use backend='sync' or terminal_on_life_loss=false")
    env = AtariVectorEnv(
        rom, len(seeds),
        num_threads=min(len(seeds), os.cpu_count() or 1),
        max_num_frames_per_episode=proto.max_frames,
        repeat_action_probability=proto.repeat_action_probability,
        full_action_space=proto.full_action_space,
        autoreset_mode=AutoresetMode.SAME_STEP,
        img_height=proto.screen_size, img_width=proto.screen_size, grayscale=True,
        stack_num=proto.frame_stack, frameskip=proto.frame_skip, maxpool=True,
        noop_max=proto.noop_max, episodic_life=False, life_loss_info=False,
        reward_clipping=False, use_fire_reset=False,
    )
    train = mode == "train"
    return _AleVectorAdapter(env, seeds, train=train, clip=train and proto.clip_rewards)


def make_atari_vector(game: str, protocol: str | AtariProtocol, seeds: Sequence[int],
                      mode: str = "train", backend: str = "sync", **overrides: Any
                      ) -> gym.vector.VectorEnv:
    """``len(seeds)`` Atari sub-environments with same-step autoreset, sub-env r seeded by
    ``seeds[r]`` at its first reset (an explicit ``reset(seed=...)`` wins).

    A step that ends an episode returns the reset observation and keeps the true last one in
    ``info["final_obs"]`` (mask ``info["_final_obs"]``), as ``make.final_observations``
    expects. In ``mode="train"`` a step that ends a whole game also reports its raw score in
    ``info["final_info"][GAME_SCORE]`` (``make.game_scores``); a life lost does not.

    ``backend="sync"`` (default): ``gymnasium.vector.SyncVectorEnv`` of :func:`make_atari`
    environments. ``backend="ale"``: ale-py's threaded C++ ``AtariVectorEnv`` with the same
    protocol. Given the same emulator state and actions its observations, rewards, flags and
    ``final_obs`` are bit-identical to the sync backend's (tests/envs/test_atari.py checks
    it), and it has same-step autoreset with ``final_obs``; what differs:

    * random streams: the same seed gives other no-op counts and sticky-action draws, so runs
      are reproducible within a backend but not across backends;
    * no-op starts: 0..noop_max-1 frames (observed) instead of gymnasium's 1..noop_max;
    * the frame cap counts frames after the no-op start (like DQN-Zoo) where the ALE setting
      of the sync backend also counts the <= 30 no-op frames;
    * ``final_obs`` is a dense array, filled only where ``_final_obs`` is True; ``info`` has
      ale-py's per-env arrays (``lives``, ``episode_frame_number``, ...), and its
      ``final_info`` holds only the game score;
    * ``terminal_on_life_loss`` is refused: with ``life_loss_info`` ale-py leaves
      ``final_obs`` stale on the step a life is lost.

    Under the ``"sticky"`` protocol (no no-ops) only the random streams differ.
    """
    rom = _rom_id(game)
    proto = resolve_protocol(protocol, **overrides)
    mode = _check_mode(mode)
    require(backend in BACKENDS, f"backend must be one of {BACKENDS}, got {backend!r}")
    require(isinstance(seeds, Sequence | np.ndarray) and not isinstance(seeds, str)
            and len(seeds) >= 1, "seeds must be a non-empty sequence of integers")
    seeds = [_check_seed(s) for s in seeds]
    if backend == "ale":
        return _ale_vector(rom, proto, seeds, mode)
    _require_opencv()

    def factory(seed: int):
        return lambda: _SeedOnFirstReset(_build(rom, proto, mode), seed)

    return gym.vector.SyncVectorEnv([factory(s) for s in seeds],
                                    autoreset_mode=AutoresetMode.SAME_STEP)


# ---------------------------------------------------------------------------------------------
# reference data (appendix A.3 of the dissertation)
# ---------------------------------------------------------------------------------------------

# Table A.2 (protocol "noops"; DQN-Zoo reference values), as printed, markers stripped.
# Columns: GAMES RANDOM HUMAN DQN(50M) QR-DQN(50M) IQN(50M) RAINBOW(50M) PQR(50M)
_TABLE_A2 = """
Alien                  227.8     7127.7     1541.5     1645.7     1769.2     4356.9     2455.8
Amidar                   5.8     1719.5      324.2      683.4      799.2     2549.2      938.4
Assault                222.4      742.0     2387.8    11684.2    15152.4     9737.0    10759.2
Asterix                210.0     8503.3     5249.5    18373.4    32598.2    33378.6    10490.5
Asteroids              719.1    47388.7     1106.3     1503.9     1972.6     1825.4     1662.0
Atlantis             12850.0    29028.1   283392.2   937275.0   865360.0   941740.0   897640.0
BankHeist               14.2      753.1      389.0     1223.9     1266.8     1081.7     1038.8
BattleZone            2360.0    37187.5    19092.4    26325.0    30253.9    35467.1    28470.5
BeamRider              363.9    16926.5     7133.1    12912.0    19251.4    15421.9    10224.9
Berzerk                123.7     2630.4      577.4      826.5      918.9     2061.6   137873.1
Bowling                 23.1      160.7       34.4       45.4       41.5       54.7       86.9
Boxing                   0.1       12.1       87.2       99.6       99.2       99.8       97.1
Breakout                 1.7       30.5      316.8      426.5      468.0      335.3      380.3
Centipede             2090.9    12017.0     4935.7     7124.0     7008.3     5691.4     7291.2
ChopperCommand         811.0     7387.8      974.2     1187.8     1549.0     5525.1     1300.0
CrazyClimber         10780.5    35829.4    96939.0    93499.1   127156.5   160757.7    84390.9
DemonAttack            152.1     1971.0     8325.6   106401.8   110773.1    85776.5    73794.0
DoubleDunk             -18.6      -16.4      -15.7      -10.5      -12.1       -0.3       -7.5
Enduro                   0.0      860.5      750.6     2105.7     2280.6     2318.3     2341.2
FishingDerby           -91.7      -38.7        8.2       25.7       23.4       35.5       31.7
Freeway                  0.0       29.6       24.4       33.3       33.7       34.0       34.0
Frostbite               65.2     4334.7      408.2     3859.2     5650.8     9672.6     4148.2
Gopher                 257.6     2412.5     3439.4     6561.9    26768.9    32081.3    47054.5
Gravitar               173.0     3351.4      180.9      548.1      470.2     2236.8      635.8
Hero                  1027.0    30826.4     9948.3     9909.8    12491.1    38017.9    12579.2
IceHockey              -11.2        0.9      -11.4       -2.1       -4.2        1.9       -1.4
Jamesbond               29.0      302.8      486.4     1163.8     1058.0    14415.5     2121.8
Kangaroo                52.0     3035.0     6720.7    14558.2    14256.0    14383.6    14617.1
Krull                 1598.0     2665.5     7130.5     9612.5     9616.7     8328.5     9746.1
KungFuMaster           258.5    22736.3    21330.9    27764.3    39450.1    30506.9    43258.6
MontezumaRevenge         0.0     4753.3        0.3        0.0        0.2       80.0        0.0
MsPacman               307.3     6951.6     2362.9     2877.5     2737.4     3703.4     2928.9
NameThisGame          2292.3     8049.0     6328.0    11843.3    11582.2    11341.5    10298.2
Phoenix                761.4     7242.6    10153.6    35128.6    29138.9    49138.8    20453.8
Pitfall               -229.4     6463.7       -9.5        0.0        0.0        0.0        0.0
Pong                   -20.7       14.6       18.7       20.9       20.9       21.0       21.0
PrivateEye              24.9    69571.3      266.6      100.0      100.0      160.0      372.4
Qbert                  163.9    13450.0     5567.9    12808.4    15101.8    24484.9    15267.4
Riverraid             1338.5    17118.0     6782.8     9721.9    13555.9    17522.9    11175.3
RoadRunner              11.5     7845.0    29137.5    54276.3    53850.9    52222.6    50854.7
Robotank                 2.2       11.9       31.4       54.5       53.8       64.5       60.3
Seaquest                68.4    42054.7     2525.8     7608.2    17085.6     3048.9    19652.5
Skiing              -17098.1    -4336.9   -13930.8   -14589.7   -19191.1   -15232.3     9299.3
Solaris               1236.3    12326.7     2031.5     1857.3     1301.5     2522.6     2640.0
SpaceInvaders          148.0     1668.7     1179.1     1753.2     2906.7     2715.3     1749.4
StarGunner             664.0    10250.0    24532.5    63717.3    78503.4   107177.8    62920.6
Tennis                 -23.8       -8.3       -0.9        0.0        0.0        0.0       -1.0
TimePilot             3568.0     5229.2     2091.8     6266.8     6379.1    12082.1     6506.4
Tutankham               11.4      167.6      138.7      210.2      204.4      194.3      231.3
UpNDown                533.4    11693.2     6724.5    27311.3    35797.6    65174.2    36008.1
Venture                  0.0     1187.5       53.3       12.5       17.4        1.1      993.3
VideoPinball         16256.9    17667.9   140528.4   104405.8   341767.5   465636.5   465578.3
WizardOfWor            563.5     4756.5     3459.9    14370.2    10612.1    12056.1     6132.8
YarsRevenge           3092.9    54576.9    16433.7    21641.4    21645.0    67893.3    27674.4
Zaxxon                  32.5     9173.3     3244.9     9172.1     8205.2    22045.8    10806.6
"""

# Table A.3 (protocol "sticky"; Dopamine reference values), as printed, markers stripped.
# Columns: GAMES RANDOM HUMAN DQN(50M) QR-DQN(50M) IQN*(50M) RAINBOW(50M) PQR(50M)
_TABLE_A3 = """
Alien                  227.8     7127.7     1688.1     2754.2     4016.3     2076.2     3173.9
Amidar                   5.8     1719.5      888.2      841.6     1642.8     1669.6     2814.7
Assault                222.4      742.0     1615.9     2233.1     4305.6     2535.9     8456.5
Asterix                210.0     8503.3     3326.1     3540.1     7038.4     5862.3    19004.6
Asteroids              719.1    47388.7      828.2     1333.4     1336.3     1345.1      851.8
Atlantis             12850.0    29028.1   388466.7   879022.0   897558.0   870896.0   880303.7
BankHeist               14.2      753.1      720.2      964.1     1082.8     1104.9     1050.1
BattleZone            2360.0    37187.5    15110.3    25845.6    29959.7    32862.1    61494.4
BeamRider              343.9    16926.5     4771.3     7143.0     7113.7     6331.9    12217.6
Berzerk                123.7     2630.4      529.2      603.2      627.3      697.8     2707.2
Bowling                 23.1      160.7       38.5       55.3       33.6       55.0      174.1
Boxing                   0.1       12.1       80.0       96.6       97.8       96.3       96.7
Breakout                 1.7       30.5      113.5       40.7      164.4       69.8       48.5
Centipede             2090.9    12017.0     3403.7     3562.5     3746.1     5087.6    31079.8
ChopperCommand         811.0     7387.8     1615.3     1600.3     6654.1     5982.0     4653.9
CrazyClimber         10780.5    35829.4   111493.8   108493.9   131645.8   135786.1   105526.0
DemonAttack            152.1     1971.0     4396.7     3182.6     7715.5     6346.4    19530.2
DoubleDunk             -18.6      -16.4      -16.7        7.4       20.2       17.4       15.0
Enduro                   0.0      860.5     2268.1     2062.5      766.5     2255.6     1765.5
FishingDerby           -91.7      -38.7       12.3       48.4       41.9       37.6       46.8
Freeway                  0.0       29.6       25.8       33.5       33.5       33.2       33.0
Frostbite               65.2     4334.7      760.2     8022.8     7824.9     5697.2     8401.5
Gopher                 257.6     2412.5     3495.8     3917.1    11192.6     7102.1    12252.9
Gravitar               173.0     3351.4      250.7      821.3     1083.5      926.2      703.5
Hero                  1027.0    30826.4    12316.4    14980.0    18754.0    31254.8    15655.8
IceHockey              -11.2        0.9       -6.7       -4.5        0.0        2.3        0.0
Jamesbond               29.0      302.8      500.0      802.3     1118.8      656.7     1454.9
Kangaroo                52.0     3035.0     6768.2     4727.3    11385.4    13133.1    13894.0
Krull                   1598     2665.5     6181.1     8073.9     8661.7     6292.5    31927.4
KungFuMaster           258.5    22736.3    20418.8    20988.3    33099.9    26707.0    22040.4
MontezumaRevenge         0.0     4753.3        2.6      300.5        0.7      501.2        0.0
MsPacman               307.3     6951.6     2727.2     3313.9     4714.4     3406.4     5426.5
NameThisGame          2292.3     8049.0     5697.3     7307.9     9432.8     9389.5     9891.3
Phoenix                761.4     7245.6     5833.7     4641.1     5147.2     8272.9       5260
Pitfall               -229.4     6463.7      -16.8       -3.4       -0.4        0.0        0.0
Pong                   -20.7       14.6       13.2       19.2       19.9       19.4       19.7
PrivateEye              24.9    69571.3     1884.6      680.7     1287.3     4298.8    12806.1
Qbert                  163.9    13455.0     8216.2    17228.0    15045.5    17121.4    15806.9
Riverraid             1338.5    17118.0     9077.8    13389.4    14868.6    15748.9    14101.3
RoadRunner              11.5     7845.0    39703.1    44619.2    50534.1    51442.4    48339.7
Robotank                 2.2       11.9       25.8       53.6       65.9       63.6       48.7
Seaquest                68.4    42054.7     1585.9     4667.9    20081.3     3916.2     5038.1
Skiing              -17098.1    -4336.9   -17038.2   -14401.6   -13755.6   -17960.1    -9021.2
Solaris               1236.3    12326.7     2029.5     2361.7     2234.5     2922.2     7145.3
SpaceInvaders          148.0     1668.7     1361.1      940.2     3115.0     1908.0     1602.4
StarGunner             664.0    10250.0     1676.5    23593.3    60090.0    39456.3    59404.6
Tennis                 -23.8       -9.3       -0.1       19.2        3.5        0.0       15.4
TimePilot             3568.0     5229.2     3200.9     6622.8     9820.6     9324.4     5597.0
Tutankham               11.4      167.6      138.8      209.9      250.4      252.2      147.3
UpNDown                533.4    11693.2    10405.6    29890.1    44327.6    18790.7    32155.5
Venture                  0.0     1187.5       50.8     1099.6     1134.5     1488.9     1000.0
VideoPinball         16256.9    17667.9   216042.7   250650.0   486111.5   536364.4   460860.9
WizardOfWor            563.5     4756.5     2664.9     2841.8     6791.4     7562.7     5738.2
YarsRevenge           3092.9    54576.9    20375.7    66055.9    57960.3    31864.4    67545.8
Zaxxon                  32.5     9173.3     1928.6     8177.2    12048.6    14117.5     9531.8
"""

_COLUMNS = {"noops": ("DQN", "QR-DQN", "IQN", "RAINBOW", "PQR"),
            "sticky": ("DQN", "QR-DQN", "IQN*", "RAINBOW", "PQR")}


def _parse(table: str) -> dict[str, tuple[float, ...]]:
    rows = {}
    for line in table.strip().splitlines():
        name, *cells = line.split()
        rows[name] = tuple(float(c) for c in cells)
    return rows


_ROWS_A2 = _parse(_TABLE_A2)
_ROWS_A3 = _parse(_TABLE_A3)

#: The 55 games of Tables A.2/A.3, CamelCase as the tables spell them (Defender and Surround
#: of the Atari-57 are excluded, Sec. 3.3.3).
GAMES_55: tuple[str, ...] = tuple(_ROWS_A2)

_CAMEL_BY_KEY = {_key(g): g for g in GAMES_55}

#: RANDOM and HUMAN columns as printed in each table (see docs/environments.md#atari for where
#: they disagree).
PRINTED_REFERENCE: dict[str, dict[str, tuple[float, float]]] = {
    "A.2": {g: (r[0], r[1]) for g, r in _ROWS_A2.items()},
    "A.3": {g: (r[0], r[1]) for g, r in _ROWS_A3.items()},
}

#: (random, human) per game: Table A.2, with Qbert's human score 13455.0 from Tables A.3/A.4
#: (Table A.2's 13450.0 is the one disagreeing value; docs/environments.md#atari).
REFERENCE_SCORES: dict[str, tuple[float, float]] = {
    **PRINTED_REFERENCE["A.2"], "Qbert": (163.9, 13455.0)}

#: Published scores *as reported by the dissertation*: REPORTED[protocol][algorithm][game],
#: best score within 50M frames averaged over 5 seeds. "noops" is Table A.2 (DQN-Zoo
#: values), "sticky" Table A.3 (Dopamine values; IQN* and Rainbow there use 3-step updates).
REPORTED: dict[str, dict[str, dict[str, float]]] = {
    protocol: {alg: {g: r[2 + i] for g, r in rows.items()} for i, alg in enumerate(cols)}
    for protocol, rows, cols in (("noops", _ROWS_A2, _COLUMNS["noops"]),
                                 ("sticky", _ROWS_A3, _COLUMNS["sticky"]))
}

#: Where each REPORTED protocol comes from, for printing beside measured scores.
REPORTED_SOURCE: dict[str, str] = {
    "noops": "Table A.2 of the dissertation (30 no-op starts; reference values from DQN-Zoo)",
    "sticky": "Table A.3 of the dissertation (sticky actions; reference values from Dopamine)",
}


def human_normalized(game: str, score: float) -> float:
    """Human-normalised score (score - random) / (human - random) (Mnih et al. 2015; the
    definition DQN-Zoo and Dopamine use): 0 is the random agent, 1 the human tester.

    ``game`` is one of :data:`GAMES_55` in any spelling; others are a :class:`UserError`.
    """
    name = _CAMEL_BY_KEY.get(_key(game)) if isinstance(game, str) else None
    require(name is not None, f"no random/human reference score for {game!r}: known games are "
            "distalign.envs.atari.GAMES_55 (Table A.2)")
    require(isinstance(score, int | float | np.integer | np.floating)
            and math.isfinite(float(score)), f"score must be a finite number, got {score!r}")
    random, human = REFERENCE_SCORES[name]
    return (float(score) - random) / (human - random)


__all__ = [
    "BACKENDS",
    "GAMES_55",
    "MODES",
    "LATER_DEFAULTS",
    "PRINTED_REFERENCE",
    "PROTOCOLS",
    "REFERENCE_SCORES",
    "REPORTED",
    "REPORTED_SOURCE",
    "AtariProtocol",
    "canonical_game",
    "human_normalized",
    "later_defaults",
    "make_atari",
    "make_atari_vector",
    "resolve_protocol",
]
