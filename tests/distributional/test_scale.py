"""The deep-RL extensions of the learner: environment names and protocols, checkpoints without
replay, evaluation logs across resumes, uint8 replay."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from distalign.distributional.config import AgentConfig
from distalign.distributional.trainer import train
from distalign.envs.make import LUNAR_PROTOCOL, make_run_envs
from distalign.errors import UserError

TINY = dict(n_quantiles=8, hidden=(16,), batch_size=8, start_steps=20, lr=1e-3,
            eps_decay_steps=100, target_update_interval=10)


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_lunarlander_v2_points_to_v3():
    with pytest.raises(UserError, match="LunarLander-v3"):
        make_run_envs("LunarLander-v2", [0])


def test_lunarlander_protocol_is_pinned():
    env = make_run_envs("lunarlander", [0, 1])
    spec = env.envs[0].spec
    assert spec.id == "LunarLander-v3"
    assert spec.max_episode_steps == LUNAR_PROTOCOL["max_episode_steps"] == 1000
    assert spec.kwargs["continuous"] is False and spec.kwargs["enable_wind"] is False
    assert env.single_action_space.n == 4
    env.close()


@pytest.mark.parametrize("name", ["atari:Pong", "atari:Pong:", "atari:Pong:nope"])
def test_atari_needs_a_known_protocol(name):
    with pytest.raises(UserError):
        make_run_envs(name, [0])


def test_unknown_mode_and_env():
    with pytest.raises(UserError, match="mode"):
        make_run_envs("nchain", [0], mode="test")
    with pytest.raises(UserError, match="unknown environment"):
        make_run_envs("NoSuchEnv-v9", [0])


def test_checkpoint_without_replay_resumes_and_refills(tmp_path, capsys):
    """A checkpoint without replay resumes the networks and counters, says so, and learns
    again only after refilling ``start_steps`` transitions."""
    cfg = AgentConfig(algo="pqr", **TINY)
    ck = tmp_path / "ck.pt"

    class Stop(Exception):
        pass

    def stop(t, _):
        if t == 150:
            raise Stop

    with pytest.raises(Stop):
        train([cfg], "CartPole-v1", [0], 300, progress=False, checkpoint=ck,
              checkpoint_interval=100, eval_interval=50, eval_episodes=1, on_eval=stop,
              checkpoint_replay=False)
    payload = torch.load(ck, weights_only=True)
    assert "replay" not in payload["agent"] and int(payload["agent"]["t"]) == 100
    agent, log = train([cfg], "CartPole-v1", [0], 300, progress=False, checkpoint=ck,
                       checkpoint_interval=100, eval_interval=50, eval_episodes=1,
                       checkpoint_replay=False)
    err = capsys.readouterr().err
    assert "holds no replay buffer" in err and "learning resumes at step 120" in err
    assert agent.learn_from == 120 and agent.t == 300
    # updates: steps 21..100 before the checkpoint, 121..300 after (one per step)
    assert agent.updates == 80 + 180
    # evaluations before the checkpoint survive the resume
    assert [s for s, _ in log.evals] == [50, 100, 150, 200, 250, 300]


def test_uint8_observations_are_stored_as_bytes():
    from gymnasium import spaces

    from distalign.distributional.agent import QuantileAgent

    space = spaces.Box(0, 255, (3, 4), dtype=np.uint8)
    agent = QuantileAgent([AgentConfig(**TINY)], space, 2, [0], capacity=10)
    assert agent.replay.obs.dtype == torch.uint8
    obs = np.full((1, 3, 4), 200, dtype=np.uint8)
    agent.observe(obs, np.array([1]), np.array([1.0]), obs, np.array([False]))
    assert agent.replay.obs[0, 0].max() == 200
