"""The chapter-3 front door: environments in every form, predict, save/load, learn_many."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from api_helpers import TINY

from distalign import IQN, PQR, QRDQN, AgentConfig, UserError, evaluate, learn_many

OBS = np.random.default_rng(0).normal(size=(32, 4)).astype(np.float32)


def test_every_env_form_is_the_same_run():
    """An id, a gymnasium.Env, a factory and a one-env SyncVectorEnv reach the engine as the
    same environment: the run takes the same action at every step."""
    forms = {"id": "CartPole-v1", "env": gym.make("CartPole-v1"),
             "factory": lambda: gym.make("CartPole-v1"),
             "vector": gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1")])}
    actions = {k: QRDQN(**TINY).learn(env, 120).log.actions for k, env in forms.items()}
    assert actions["id"].std() > 0  # the runs act, not a constant
    for name, a in actions.items():
        np.testing.assert_array_equal(a, actions["id"], err_msg=name)
    forms["env"].reset()  # the user's environment is left open and usable
    assert f"{gym.registry.keys()}".count("distalign-api/") == 0  # temporary ids are removed


@pytest.mark.parametrize("cls", [QRDQN, IQN])
def test_save_load_predict_gives_the_same_actions(cls, tmp_path):
    small = dict(iqn_n=8, iqn_n_prime=8, iqn_k=8, iqn_embedding=8) if cls is IQN else {}
    model = cls(**TINY, **small).learn("CartPole-v1", 120)
    loaded = cls.load(model.save(tmp_path / "m.pt"))
    np.testing.assert_array_equal(model.predict(OBS), loaded.predict(OBS))
    np.testing.assert_allclose(model.quantiles(OBS), loaded.quantiles(OBS), rtol=1e-6)
    assert isinstance(loaded.predict(OBS[0]), int) and loaded.config == model.config
    assert loaded.env_id == "CartPole-v1" and loaded.steps == 120
    # greedy on the mean of the quantiles, by definition
    np.testing.assert_array_equal(model.predict(OBS), model.quantiles(OBS).mean(-1).argmax(-1))


def test_configs_and_refusals():
    cfg = AgentConfig(algo="pqr", n_quantiles=8)
    assert PQR(cfg, delta0=10.0).config == cfg.replace(delta0=10.0)
    assert PQR(algo="pqr-opt").config.algo == "pqr-opt"  # PQR's ablations are PQRs
    assert PQR(preset="lunarlander").config.gamma == 0.99
    for make, fragment in ((lambda: PQR(algo="qrdqn"), "PQR runs"),
                           (lambda: QRDQN(lr=-1.0), "lr must be > 0"),
                           (lambda: QRDQN(learning_rate=1.0), "unknown AgentConfig field"),
                           (lambda: QRDQN(preset="huge"), "unknown preset")):
        with pytest.raises(UserError, match=fragment):
            make()
    model = QRDQN(**TINY)
    with pytest.raises(UserError, match="no network yet"):
        model.predict(OBS[0])
    with pytest.raises(UserError, match="environment object"):
        model.learn(gym.make("CartPole-v1"), 60, eval_interval=30)
    with pytest.raises(UserError, match="must be an environment id"):
        model.learn(42, 60)
    model.learn("CartPole-v1", 60)
    with pytest.raises(UserError, match="learned already"):
        model.learn("CartPole-v1", 60)
    with pytest.raises(UserError, match="shape"):
        model.predict(np.zeros(5))


def test_callback_sees_each_evaluation_round():
    seen = []
    QRDQN(**TINY).learn("CartPole-v1", 120, callback=lambda t, r: seen.append((t, r)),
                        eval_interval=60, eval_episodes=1)
    assert [t for t, _ in seen] == [60, 120]
    assert all(isinstance(r, float) and r >= 1 for _, r in seen)  # CartPole pays 1 per step


def test_learn_many_gives_each_run_its_own_model(cartpole_model):
    models = learn_many(QRDQN(**TINY).config, "CartPole-v1", 120, seeds=[0, 3])
    assert [m.seed for m in models] == [0, 3]
    alone = QRDQN(**TINY, seed=3).learn("CartPole-v1", 120)
    # run 3 of the batch is the run of seed 3 alone (to float rounding of batched kernels)
    np.testing.assert_allclose(models[1].quantiles(OBS), alone.quantiles(OBS), rtol=1e-3,
                               atol=1e-3)
    np.testing.assert_allclose(models[0].quantiles(OBS), cartpole_model[0].quantiles(OBS),
                               rtol=1e-3, atol=1e-3)


def test_evaluate_uses_the_training_env_by_default(cartpole_model):
    model, _ = cartpole_model
    a = evaluate(model, episodes=2)
    assert a == evaluate(model, "CartPole-v1", episodes=2) >= 1
    assert evaluate(model, lambda: gym.make("CartPole-v1"), episodes=2) == a
