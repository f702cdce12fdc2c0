"""Atari protocols of Sec. 3.3.3 (Tables A.2/A.3): each setting checked in the emulator itself.

The protocol tests read the ALE's own state (episode frame numbers, its sticky-action
setting) or compare two environments that differ in one setting only, so they show that
the setting reaches the emulator, not just that our dataclass holds it. Step counts are
small: the whole file runs in a few seconds.
"""

from __future__ import annotations

import dataclasses
import importlib.util

import numpy as np
import pytest

from distalign.envs.atari import (
    GAMES_55,
    PRINTED_REFERENCE,
    PROTOCOLS,
    REFERENCE_SCORES,
    REPORTED,
    REPORTED_SOURCE,
    AtariProtocol,
    canonical_game,
    human_normalized,
    make_atari,
    make_atari_vector,
    resolve_protocol,
)
from distalign.envs.make import final_observations
from distalign.errors import UserError

HAVE_ALE = importlib.util.find_spec("ale_py") is not None
HAVE_CV2 = importlib.util.find_spec("cv2") is not None
needs_ale = pytest.mark.skipif(not HAVE_ALE, reason="ale-py not installed")
needs_env = pytest.mark.skipif(
    not (HAVE_ALE and HAVE_CV2),
    reason="Atari envs need ale-py and opencv-python-headless (AtariPreprocessing resizes "
    "with cv2)",
)

# Breakout's minimal action set: NOOP, FIRE, RIGHT, LEFT.
BREAKOUT_RIGHT, BREAKOUT_LEFT = 2, 3


def _ale(env):
    return env.unwrapped.ale


def _run(env, actions):
    """Step through ``actions``; stop at the first step that ends the episode."""
    out = []
    for a in actions:
        out.append(env.step(int(a)))
        if out[-1][2] or out[-1][3]:
            break
    return out


# ---------------------------------------------------------------------------------------------
# protocol definitions
# ---------------------------------------------------------------------------------------------


def test_protocols_are_the_two_frameworks() -> None:
    noops, sticky = PROTOCOLS["noops"], PROTOCOLS["sticky"]
    assert (noops.noop_max, noops.repeat_action_probability) == (30, 0.0)  # DQN-Zoo
    assert (sticky.noop_max, sticky.repeat_action_probability) == (0, 0.25)  # Dopamine
    for p in (noops, sticky):
        assert (p.frame_skip, p.screen_size, p.frame_stack, p.max_frames) == (4, 84, 4, 108_000)
        assert not p.full_action_space and p.clip_rewards
    # DQN-Zoo zeroes the discount on a life lost, Dopamine does not
    assert noops.terminal_on_life_loss and not sticky.terminal_on_life_loss
    with pytest.raises(dataclasses.FrozenInstanceError):
        noops.noop_max = 3  # type: ignore[misc]


def test_protocol_overrides_and_validation() -> None:
    p = resolve_protocol("sticky", max_frames=400)
    assert p.max_frames == 400 and p.repeat_action_probability == 0.25
    assert resolve_protocol(p) is p
    with pytest.raises(UserError, match="unknown Atari protocol option"):
        resolve_protocol("noops", nope=1)
    with pytest.raises(UserError, match="unknown Atari protocol"):
        resolve_protocol("no-ops")
    with pytest.raises(UserError, match="repeat_action_probability"):
        resolve_protocol("sticky", repeat_action_probability=1.5)
    with pytest.raises(UserError, match="noop_max"):
        AtariProtocol(name="x", noop_max=-1, repeat_action_probability=0.0)
    with pytest.raises(UserError, match="max_frames"):
        resolve_protocol("noops", max_frames=0)


# ---------------------------------------------------------------------------------------------
# names
# ---------------------------------------------------------------------------------------------


@needs_ale
def test_game_names_any_spelling() -> None:
    for name in ("SpaceInvaders", "space_invaders", "spaceinvaders", "SPACE_INVADERS"):
        assert canonical_game(name) == "SpaceInvaders"
    assert canonical_game("pong") == "Pong"
    assert canonical_game("up_n_down") == "UpNDown"
    # every game of Table A.2 is an installed single-player ROM, spelled as in the table
    assert [canonical_game(g) for g in GAMES_55] == list(GAMES_55)


@needs_ale
@pytest.mark.parametrize("bad", ["NotAGame", "PongNoFrameskip-v4", "warlords", ""])
def test_unknown_game_is_one_line_user_error(bad: str) -> None:
    with pytest.raises(UserError) as err:
        make_atari(bad, "noops", seed=0)
    assert "\n" not in str(err.value) and "GAMES_55" in str(err.value)


@needs_ale
def test_bad_protocol_mode_seed_backend() -> None:
    with pytest.raises(UserError, match="protocol"):
        make_atari("Pong", "v5", seed=0)
    with pytest.raises(UserError, match="mode"):
        make_atari("Pong", "noops", seed=0, mode="test")
    with pytest.raises(UserError, match="seed"):
        make_atari("Pong", "noops", seed=-1)
    with pytest.raises(UserError, match="backend"):
        make_atari_vector("Pong", "noops", [0], backend="async")
    with pytest.raises(UserError, match="seeds"):
        make_atari_vector("Pong", "noops", [])


# ---------------------------------------------------------------------------------------------
# the protocol reaches the emulator
# ---------------------------------------------------------------------------------------------


@needs_env
def test_observations_and_ale_settings() -> None:
    env = make_atari("Breakout", "noops", seed=0)
    obs, _ = env.reset()
    assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
    assert env.observation_space.shape == (4, 84, 84) and env.observation_space.contains(obs)
    assert env.action_space.n == 4  # minimal action set (full would be 18)
    ale = _ale(env)
    assert ale.getInt("frame_skip") == 1  # the wrapper skips, not the ALE
    assert ale.getInt("max_num_frames_per_episode") == 108_000
    obs, *_ = env.step(0)
    assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8


@needs_env
def test_noop_starts_only_under_noops() -> None:
    frames = []
    for seed in range(4):
        env = make_atari("Pong", "noops", seed=seed)
        env.reset()
        frames.append(_ale(env).getEpisodeFrameNumber())
        for _ in range(2):  # later (unseeded) resets draw new no-op counts
            env.reset()
            frames.append(_ale(env).getEpisodeFrameNumber())
    assert all(1 <= f <= 30 for f in frames) and len(set(frames)) > 3
    env = make_atari("Pong", "sticky", seed=0)
    env.reset()
    assert _ale(env).getEpisodeFrameNumber() == 0


@needs_env
def test_sticky_probability_is_what_the_ale_holds() -> None:
    assert _ale(make_atari("Pong", "sticky", seed=0)).getFloat("repeat_action_probability") == 0.25
    assert _ale(make_atari("Pong", "noops", seed=0)).getFloat("repeat_action_probability") == 0.0


@needs_env
def test_sticky_actions_change_the_trajectory() -> None:
    """Same seed, same actions: sticky actions move the paddle differently; the same sticky env
    twice does not (so the difference is the stickiness, and seeding is reproducible)."""
    actions = [BREAKOUT_LEFT, BREAKOUT_RIGHT] * 20

    def observations(**overrides):
        env = make_atari("Breakout", "sticky", seed=3, **overrides)
        first, _ = env.reset()
        return [first] + [step[0] for step in _run(env, actions)]

    sticky, again = observations(), observations()
    plain = observations(repeat_action_probability=0.0)
    assert all(np.array_equal(a, b) for a, b in zip(sticky, again, strict=True))
    assert any(not np.array_equal(a, b) for a, b in zip(sticky, plain, strict=False))


@needs_env
def test_train_rewards_clipped_eval_rewards_raw() -> None:
    """Space Invaders pays 5-30 per invader; same seed and actions give the same game, so the
    train reward must be the sign of the eval reward at every step."""
    train = make_atari("SpaceInvaders", "noops", seed=0, mode="train")
    evaluation = make_atari("SpaceInvaders", "noops", seed=0, mode="eval")
    train.reset()
    evaluation.reset()
    rng = np.random.default_rng(0)
    raw, clipped = [], []
    for _ in range(400):
        a = int(rng.integers(train.action_space.n))
        clipped.append(train.step(a)[1])
        raw.append(evaluation.step(a)[1])
        if sum(r > 1 for r in raw) >= 2:
            break
    raw, clipped = np.array(raw), np.array(clipped)
    assert (raw > 1).sum() >= 2, "expected a few invader kills within 400 random steps"
    assert set(np.unique(clipped)) <= {-1.0, 0.0, 1.0}
    np.testing.assert_array_equal(clipped, np.sign(raw))
    assert raw.sum() > clipped.sum()


@needs_env
def test_frame_cap_truncates() -> None:
    env = make_atari("Pong", "sticky", seed=0, max_frames=400)
    env.reset()
    steps = _run(env, [0] * 200)
    _, _, terminated, truncated, info = steps[-1]
    assert len(steps) == 100  # 400 emulator frames = 100 agent steps of 4 frames
    assert truncated and not terminated and info["episode_frame_number"] == 400
    # under "noops" the ALE counts the no-op frames too: the cap is still 400 frames
    env = make_atari("Pong", "noops", seed=0, max_frames=400)
    env.reset()
    noops = _ale(env).getEpisodeFrameNumber()
    steps = _run(env, [0] * 200)
    assert len(steps) == -(-(400 - noops) // 4)
    assert steps[-1][3] and not steps[-1][2] and steps[-1][4]["episode_frame_number"] == 400


def test_a_changed_protocol_default_is_part_of_the_run_identity() -> None:
    from distalign.distributional.config import AgentConfig
    from distalign.distributional.trainer import run_identity
    from distalign.envs.make import later_env_defaults
    from distalign.integrity import config_hash

    assert later_env_defaults("atari:Pong:noops") == {"terminal_on_life_loss": True}
    assert later_env_defaults("atari:Pong:noops", [{"terminal_on_life_loss": False}]) == {}
    assert later_env_defaults("atari:Pong:sticky") == later_env_defaults("CartPole-v1") == {}
    cfgs = [AgentConfig()]

    def before(env_id):  # the record checkpoints carried before the default changed
        return config_hash({"configs": [c.identity() for c in cfgs], "env": env_id,
                            "env_kwargs": None, "seeds": [0]})

    # a no-ops checkpoint written under the old default is another run; nothing else moves
    assert run_identity(cfgs, "atari:Pong:noops", [0]) != before("atari:Pong:noops")
    assert run_identity(cfgs, "atari:Pong:sticky", [0]) == before("atari:Pong:sticky")
    assert run_identity(cfgs, "CartPole-v1", [0]) == before("CartPole-v1")


@needs_env
def test_terminal_on_life_loss_keeps_the_game_going() -> None:
    # the no-ops protocol's default (DQN-Zoo); the sticky protocol plays through lives
    default = make_atari("Breakout", "noops", seed=1)
    default.reset()
    rng = np.random.default_rng(0)
    assert any(s[2] for s in _run(default, rng.integers(4, size=300)))
    sticky = make_atari("Breakout", "sticky", seed=1)
    sticky.reset()
    start = _ale(sticky).lives()
    for a in np.random.default_rng(0).integers(4, size=300):
        terminated = sticky.step(int(a))[2]
        assert not terminated or _ale(sticky).lives() == 0  # only a game over ends it
    assert _ale(sticky).lives() < start or terminated
    env = make_atari("Breakout", "noops", seed=1, terminal_on_life_loss=True)
    env.reset()
    ale = _ale(env)
    lives = ale.lives()
    rng = np.random.default_rng(0)
    steps = _run(env, rng.integers(4, size=300))
    obs, _, terminated, truncated, _ = steps[-1]
    assert terminated and not truncated and 0 < ale.lives() < lives
    frame = ale.getEpisodeFrameNumber()
    again, _ = env.reset()  # the autoreset after a life lost: no restart, no no-ops
    assert np.array_equal(again, obs) and ale.getEpisodeFrameNumber() == frame
    env.step(0)
    assert ale.getEpisodeFrameNumber() == frame + 4
    # evaluation ignores it: the same game does not end at that life
    ev = make_atari("Breakout", "noops", seed=1, mode="eval", terminal_on_life_loss=True)
    ev.reset()
    rng = np.random.default_rng(0)
    ev_steps = [ev.step(int(a)) for a in rng.integers(4, size=len(steps))]
    assert _ale(ev).lives() < lives and not any(s[2] for s in ev_steps)
    with pytest.raises(UserError, match="terminal_on_life_loss"):
        make_atari_vector("Breakout", "noops", [0], backend="ale", terminal_on_life_loss=True)


@needs_env
@pytest.mark.parametrize("protocol", ["noops", "sticky"])
def test_training_log_holds_whole_games_in_raw_points(protocol) -> None:
    """Learning sees clipped rewards and, under no-ops, a terminal at each life lost; the
    training log holds one raw score per game, as DQN-Zoo and Dopamine report. Checked by
    replaying the logged actions on an evaluation env (raw rewards, whole games): same seed
    and actions give the same game."""
    from distalign.distributional.config import AgentConfig
    from distalign.distributional.trainer import train

    steps, cap = 900, 2400  # the frame cap (600 agent steps) ends each game if lives do not
    cfg = AgentConfig(n_quantiles=8, hidden=(16,), batch_size=8, start_steps=steps,
                      torso="auto")
    _, log = train([cfg], f"atari:SpaceInvaders:{protocol}", [3], steps,
                   [{"max_frames": cap}], progress=False)
    env = make_atari("SpaceInvaders", protocol, seed=3, mode="eval", max_frames=cap)
    env.reset()
    games, score, clipped, lives_lost = [], 0.0, [0.0], 0
    for t, a in enumerate(log.actions[:, 0], start=1):
        lives = _ale(env).lives()
        _, reward, terminated, truncated, _ = env.step(int(a))
        score += reward
        clipped[-1] += np.sign(reward)
        lives_lost += 0 < _ale(env).lives() < lives
        if terminated or truncated:
            games.append((t, score))
            score = 0.0
            clipped.append(0.0)
            env.reset()
    assert len(games) >= 1 and lives_lost >= 2
    assert log.episodes[0] == games
    assert games[0][1] > clipped[0]  # raw points: invaders pay 5-30 each


@needs_env
def test_both_backends_report_the_same_game_scores() -> None:
    kw = dict(repeat_action_probability=0.0, max_frames=160)
    sync = make_atari_vector("SpaceInvaders", "sticky", [0, 1], **kw)
    ale = make_atari_vector("SpaceInvaders", "sticky", [0, 1], backend="ale", **kw)
    sync.reset()
    ale.reset()
    actions = np.random.default_rng(2).integers(6, size=(40, 2))
    from distalign.envs.make import game_scores

    for t in range(40):
        *_, r_s, te_s, tr_s, i_s = sync.step(actions[t])
        *_, r_a, te_a, tr_a, i_a = ale.step(actions[t])
        assert np.array_equal(r_s, r_a) and set(np.unique(r_a)) <= {-1.0, 0.0, 1.0}
        ended = te_s | tr_s
        assert game_scores(ended, i_s) == game_scores(ended, i_a)
        assert set(game_scores(ended, i_s)) == set(np.flatnonzero(ended))
    assert tr_s.all()  # the cap ended both games at the last step
    sync.close()
    ale.close()


# ---------------------------------------------------------------------------------------------
# vector environments
# ---------------------------------------------------------------------------------------------


@needs_env
def test_vector_same_step_autoreset_gives_final_obs() -> None:
    """Sub-env r follows make_atari(seed=seeds[r]) exactly; the ending step returns the reset
    observation and keeps the true last one in final_obs."""
    seeds = [5, 9]
    cap = 40  # 10 agent steps
    venv = make_atari_vector("Pong", "sticky", seeds, max_frames=cap)
    obs, _ = venv.reset()
    assert obs.shape == (2, 4, 84, 84) and obs.dtype == np.uint8
    actions = np.random.default_rng(0).integers(venv.single_action_space.n, size=(10, 2))
    for t in range(10):
        obs, rew, term, trunc, info = venv.step(actions[t])
    assert trunc.all() and not term.any() and info["_final_obs"].all()
    last = final_observations(obs, np.logical_or(term, trunc), info)
    for r, seed in enumerate(seeds):
        env = make_atari("Pong", "sticky", seed=seed, max_frames=cap)
        env.reset()
        steps = _run(env, actions[:, r])
        assert len(steps) == 10 and steps[-1][3]
        assert np.array_equal(info["final_obs"][r], steps[-1][0])
        assert np.array_equal(last[r], steps[-1][0])
        reset_obs, _ = env.reset()
        assert np.array_equal(obs[r], reset_obs)


@needs_env
def test_ale_backend_matches_sync_bit_for_bit() -> None:
    """With no randomness left (no no-ops, no sticky actions) the C++ vector env produces the
    same observations, rewards, flags and final_obs as the sync backend."""
    kw = dict(repeat_action_probability=0.0, max_frames=60)
    sync = make_atari_vector("Breakout", "sticky", [0, 1], **kw)
    ale = make_atari_vector("Breakout", "sticky", [0, 1], backend="ale", **kw)
    o_s, _ = sync.reset()
    o_a, _ = ale.reset()
    assert np.array_equal(o_s, o_a)
    actions = np.random.default_rng(1).integers(4, size=(15, 2))
    ended = False
    for t in range(15):
        o_s, r_s, te_s, tr_s, i_s = sync.step(actions[t])
        o_a, r_a, te_a, tr_a, i_a = ale.step(actions[t])
        assert np.array_equal(o_s, o_a)
        assert r_a.dtype == np.float64 and np.array_equal(r_s, r_a)
        assert np.array_equal(te_s, te_a) and np.array_equal(tr_s, tr_a)
        if (tr_s | te_s).any():
            ended = True
            assert np.array_equal(i_a["_final_obs"], te_s | tr_s)
            for r in np.flatnonzero(te_s | tr_s):
                assert np.array_equal(i_s["final_obs"][r], i_a["final_obs"][r])
    assert ended
    sync.close()
    ale.close()


# ---------------------------------------------------------------------------------------------
# reference data
# ---------------------------------------------------------------------------------------------


def test_reference_tables() -> None:
    assert len(GAMES_55) == 55 and len(set(GAMES_55)) == 55
    assert "Defender" not in GAMES_55 and "Surround" not in GAMES_55
    assert set(REFERENCE_SCORES) == set(GAMES_55)
    assert REFERENCE_SCORES["Alien"] == (227.8, 7127.7)
    assert REFERENCE_SCORES["Skiing"] == (-17098.1, -4336.9)
    assert REFERENCE_SCORES["Qbert"] == (163.9, 13455.0)  # A.3/A.4 over A.2's 13450.0
    assert set(REPORTED) == set(REPORTED_SOURCE) == {"noops", "sticky"}
    assert set(REPORTED["noops"]) == {"DQN", "QR-DQN", "IQN", "RAINBOW", "PQR"}
    assert set(REPORTED["sticky"]) == {"DQN", "QR-DQN", "IQN*", "RAINBOW", "PQR"}
    for protocol in REPORTED.values():
        assert all(set(col) == set(GAMES_55) for col in protocol.values())
    assert REPORTED["noops"]["PQR"]["Alien"] == 2455.8
    assert REPORTED["noops"]["QR-DQN"]["Zaxxon"] == 9172.1
    assert REPORTED["sticky"]["IQN*"]["Zaxxon"] == 12048.6
    assert REPORTED["sticky"]["PQR"]["Skiing"] == -9021.2


def test_printed_reference_columns_disagree_only_where_documented() -> None:
    a2, a3 = PRINTED_REFERENCE["A.2"], PRINTED_REFERENCE["A.3"]
    diff = {g for g in GAMES_55 if a2[g] != a3[g]}
    assert diff == {"BeamRider", "Phoenix", "Qbert", "Tennis"}
    assert {g for g in GAMES_55 if REFERENCE_SCORES[g] != a2[g]} == {"Qbert"}


def test_human_normalized() -> None:
    spellings = {"Pong": "Pong", "space_invaders": "SpaceInvaders", "Skiing": "Skiing",
                 "video_pinball": "VideoPinball"}
    for game, name in spellings.items():
        random, human = REFERENCE_SCORES[name]
        assert human_normalized(game, random) == 0.0
        assert human_normalized(game, human) == pytest.approx(1.0)
    assert human_normalized("Pong", 21.0) == pytest.approx((21.0 + 20.7) / (14.6 + 20.7))
    with pytest.raises(UserError, match="GAMES_55"):
        human_normalized("Defender", 0.0)  # an Atari-57 game outside Table A.2
    with pytest.raises(UserError, match="finite"):
        human_normalized("Pong", float("nan"))


def test_missing_ale_py_names_the_extra(monkeypatch):
    import sys

    from distalign.envs import atari

    monkeypatch.setattr(atari, "_ROMS", None)  # force the ROM table to be rebuilt
    monkeypatch.setitem(sys.modules, "ale_py", None)  # `import ale_py` now raises
    with pytest.raises(UserError, match=r"Atari needs ale-py: pip install 'distalign\[atari\]'"):
        atari.canonical_game("Pong")
