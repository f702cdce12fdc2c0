"""MinAtar environments (Young & Tian 2019) under distalign's protocol (envs/minatar.py)."""

from __future__ import annotations

import sys

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from distalign.envs.make import final_observations
from distalign.errors import UserError

pytest.importorskip("minatar")

from distalign.envs.minatar import (  # noqa: E402  (after the importorskip)
    GAMES,
    MinAtarEnv,
    make_minatar,
    make_minatar_vector,
)

CHANNELS = {"asterix": 4, "breakout": 4, "freeway": 7, "seaquest": 10, "space_invaders": 6}


def _rollout(env: MinAtarEnv, actions, seed: int | None = None):
    """Observations and rewards of one run of ``actions``, resetting when an episode ends."""
    obs, _ = env.reset(seed=seed)
    frames, rewards = [obs], []
    for a in actions:
        obs, r, term, trunc, _ = env.step(int(a))
        frames.append(obs)
        rewards.append(r)
        if term or trunc:
            obs, _ = env.reset()
            frames.append(obs)
    return np.stack(frames), np.array(rewards)


# ---------------------------------------------------------------------------------------------
# spaces, shapes, conformance
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("game", GAMES)
def test_shapes_dtypes_and_spaces(game: str) -> None:
    env = make_minatar(game, seed=0)
    c = CHANNELS[game]
    assert env.observation_space.shape == (c, 10, 10)
    assert env.observation_space.dtype == np.uint8
    assert env.action_space == gymnasium.spaces.Discrete(6)
    obs, info = env.reset()
    assert info == {}
    assert obs.shape == (c, 10, 10) and obs.dtype == np.uint8 and obs.flags.c_contiguous
    assert set(np.unique(obs)) <= {0, 1}
    assert env.observation_space.contains(obs)
    # channels-first view of MinAtar's own (10, 10, C) bool state
    np.testing.assert_array_equal(obs, np.moveaxis(env._game.state(), -1, 0))
    obs, reward, term, trunc, info = env.step(1)
    assert env.observation_space.contains(obs)
    assert isinstance(reward, float) and isinstance(term, bool) and isinstance(trunc, bool)


def test_gymnasium_env_checker() -> None:
    check_env(make_minatar("breakout", seed=0), skip_render_check=True)


def test_minimal_action_set() -> None:
    env = make_minatar("breakout", seed=0, minimal_action_set=True)
    assert env.action_space == gymnasium.spaces.Discrete(3)
    assert env.action_set == (0, 1, 3)  # no-op, left, right
    env = make_minatar("breakout", seed=0, minimal_action_set=True, sticky_action_prob=0.0)
    env.reset()
    env.step(2)
    assert env.executed_action == 3  # index 2 of the minimal set is MinAtar's "right"
    with pytest.raises(UserError, match="action must be"):
        env.step(3)


# ---------------------------------------------------------------------------------------------
# determinism
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("game", GAMES)
def test_same_seed_same_trajectory(game: str) -> None:
    actions = np.random.default_rng(1).integers(0, 6, size=300)
    a = _rollout(make_minatar(game, seed=7), actions)
    b = _rollout(make_minatar(game, seed=7), actions)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_reset_seed_equals_constructor_seed_and_is_history_free() -> None:
    actions = np.random.default_rng(2).integers(0, 6, size=400)
    fresh = _rollout(make_minatar("seaquest", seed=11), actions)
    env = make_minatar("seaquest", seed=3)
    _rollout(env, actions[::-1])  # some unrelated history, including the sticky memory
    again = _rollout(env, actions, seed=11)
    np.testing.assert_array_equal(fresh[0], again[0])
    np.testing.assert_array_equal(fresh[1], again[1])


def test_different_seeds_differ() -> None:
    actions = np.zeros(200, dtype=int)
    a = _rollout(make_minatar("asterix", seed=0), actions)[0]
    b = _rollout(make_minatar("asterix", seed=1), actions)[0]
    assert a.shape != b.shape or not np.array_equal(a, b)


def test_matches_minatar_own_seeding() -> None:
    """make_minatar(game, s) follows the stream of MinAtar's Environment(game).seed(s)."""
    from minatar import Environment

    ref = Environment("breakout")
    ref.seed(5)
    ref.reset()
    env = make_minatar("breakout", seed=5, max_episode_steps=None)
    obs, _ = env.reset()
    actions = np.random.default_rng(3).integers(0, 6, size=150)
    for a in actions:
        np.testing.assert_array_equal(obs, np.moveaxis(ref.state(), -1, 0))
        r_ref, done_ref = ref.act(int(a))
        obs, r, term, _, _ = env.step(int(a))
        assert r == r_ref and term == done_ref
        if term:
            break


# ---------------------------------------------------------------------------------------------
# sticky actions
# ---------------------------------------------------------------------------------------------


def test_sticky_one_always_repeats_previous_action() -> None:
    """p = 1: the executed action is always the previous one, i.e. the no-op from reset, so
    the agent's actions have no effect at all."""
    env = make_minatar("breakout", seed=4, sticky_action_prob=1.0)
    env.reset()
    for a in np.random.default_rng(0).integers(0, 6, size=100):
        _, _, term, trunc, _ = env.step(int(a))
        assert env.executed_action == 0
        if term or trunc:
            env.reset()
    moving = _rollout(make_minatar("breakout", seed=4, sticky_action_prob=1.0), [1, 3] * 40)
    still = _rollout(make_minatar("breakout", seed=4, sticky_action_prob=1.0), [0] * 80)
    np.testing.assert_array_equal(moving[0], still[0])


def test_sticky_zero_never_repeats() -> None:
    env = make_minatar("breakout", seed=4, sticky_action_prob=0.0)
    env.reset()
    for a in np.random.default_rng(0).integers(0, 6, size=200):
        _, _, term, trunc, _ = env.step(int(a))
        assert env.executed_action == a
        if term or trunc:
            env.reset()
    moving = _rollout(make_minatar("breakout", seed=4, sticky_action_prob=0.0), [1] * 5)
    still = _rollout(make_minatar("breakout", seed=4, sticky_action_prob=0.0), [0] * 5)
    assert not np.array_equal(moving[0], still[0])  # the paddle moved


@pytest.mark.parametrize("p", [0.1, 0.3])
def test_sticky_frequency(p: float) -> None:
    """Always ask for an action other than the last executed one: a step is sticky exactly
    when the executed action does not change, which must happen with frequency p."""
    env = make_minatar("freeway", seed=9, sticky_action_prob=p)
    env.reset()
    sticky, n = 0, 4000
    for _ in range(n):
        before = env.executed_action
        _, _, term, trunc, _ = env.step((before + 1) % 6)
        sticky += env.executed_action == before
        if term or trunc:
            env.reset()
    assert abs(sticky / n - p) < 4 * np.sqrt(p * (1 - p) / n)


def test_sticky_memory_resets_with_episode() -> None:
    env = make_minatar("breakout", seed=0, sticky_action_prob=0.0)
    env.reset()
    env.step(3)
    assert env.executed_action == 3
    env.reset()
    assert env.executed_action == 0


# ---------------------------------------------------------------------------------------------
# episode ends
# ---------------------------------------------------------------------------------------------


def test_truncation_at_cap() -> None:
    env = make_minatar("freeway", seed=0, max_episode_steps=5)  # Freeway cannot end early
    env.reset()
    for t in range(1, 6):
        _, _, term, trunc, _ = env.step(0)
        assert not term
        assert trunc == (t == 5)
        assert env.elapsed_steps == t
    with pytest.raises(UserError, match="reset"):
        env.step(0)
    env.reset()
    assert env.elapsed_steps == 0
    _, _, term, trunc, _ = env.step(0)
    assert not term and not trunc


def test_freeway_timer_is_termination_not_truncation() -> None:
    env = make_minatar("freeway", seed=0, max_episode_steps=None)
    env.reset()
    term, steps = False, 0
    while not term and steps < 5000:
        _, _, term, trunc, _ = env.step(0)
        steps += 1
        assert not trunc
    assert term and steps == 2501  # MinAtar's internal time limit of 2500 steps


def test_termination_wins_over_truncation() -> None:
    env = make_minatar("freeway", seed=0, max_episode_steps=2501)
    env.reset()
    for _ in range(2501):
        _, _, term, trunc, _ = env.step(0)
    assert term and not trunc


def test_step_before_reset_is_an_error() -> None:
    with pytest.raises(UserError, match="reset"):
        make_minatar("asterix", seed=0).step(0)


# ---------------------------------------------------------------------------------------------
# vector env
# ---------------------------------------------------------------------------------------------


def test_vector_same_step_autoreset_matches_single_envs() -> None:
    seeds = [0, 1, 2]
    cap = 7
    venv = make_minatar_vector("breakout", seeds, max_episode_steps=cap)
    assert venv.num_envs == 3
    assert venv.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP
    singles = [make_minatar("breakout", s, max_episode_steps=cap) for s in seeds]
    obs, _ = venv.reset()
    assert obs.shape == (3, 4, 10, 10) and obs.dtype == np.uint8
    np.testing.assert_array_equal(obs, np.stack([e.reset()[0] for e in singles]))
    rng = np.random.default_rng(0)
    ended_somewhere = False
    for _ in range(40):
        actions = rng.integers(0, 6, size=3)
        obs, rew, term, trunc, info = venv.step(actions)
        ended = term | trunc
        for i, env in enumerate(singles):
            o, r, te, tr, _ = env.step(int(actions[i]))
            assert rew[i] == r and term[i] == te and trunc[i] == tr
            if te or tr:
                ended_somewhere = True
                assert info["_final_obs"][i]
                np.testing.assert_array_equal(info["final_obs"][i], o)
                o, _ = env.reset()  # same-step autoreset: obs is already the reset one
            np.testing.assert_array_equal(obs[i], o)
        last = final_observations(obs, ended, info)
        for i in np.flatnonzero(ended):
            np.testing.assert_array_equal(last[i], info["final_obs"][i])
    assert ended_somewhere


def test_vector_options_and_seed_errors() -> None:
    with pytest.raises(UserError, match="unknown MinAtar option"):
        make_minatar_vector("breakout", [0], sticky=0.2)
    with pytest.raises(UserError, match="seeds"):
        make_minatar_vector("breakout", [])
    with pytest.raises(UserError, match="seed"):
        make_minatar_vector("breakout", [0, -1])
    venv = make_minatar_vector("space_invaders", [0, 1], minimal_action_set=True)
    assert venv.single_action_space == gymnasium.spaces.Discrete(4)


# ---------------------------------------------------------------------------------------------
# user errors
# ---------------------------------------------------------------------------------------------


def test_unknown_game_names_valid_games() -> None:
    with pytest.raises(UserError) as exc:
        make_minatar("pong", seed=0)
    msg = str(exc.value)
    assert "pong" in msg and "\n" not in msg
    assert all(g in msg for g in GAMES)
    with pytest.raises(UserError, match="valid games"):
        make_minatar_vector("Breakout", [0])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"sticky_action_prob": 1.5}, "sticky_action_prob"),
        ({"sticky_action_prob": True}, "sticky_action_prob"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
        ({"difficulty_ramping": "yes"}, "difficulty_ramping"),
    ],
)
def test_bad_options(kwargs: dict, match: str) -> None:
    with pytest.raises(UserError, match=match):
        make_minatar("asterix", seed=0, **kwargs)


def test_bad_seeds() -> None:
    for seed in (-1, 2**32, 1.5, None):
        with pytest.raises(UserError, match="seed"):
            make_minatar("asterix", seed=seed)  # type: ignore[arg-type]
    env = make_minatar("asterix", seed=0)
    with pytest.raises(UserError, match="seed"):
        env.reset(seed=-3)


def test_missing_minatar_is_a_user_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "minatar", None)  # makes `import minatar` fail
    with pytest.raises(UserError, match=r"pip install 'distalign\[minatar\]'"):
        make_minatar("breakout", seed=0)
