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



def test_lunarlander_v2_points_to_v3():
    with pytest.raises(UserError, match="LunarLander-v3"):
        make_run_envs("LunarLander-v2", [0])


def test_lunarlander_protocol_is_pinned():
    pytest.importorskip("Box2D", reason="LunarLander needs the 'box2d' extra")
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


def test_checkpoint_without_replay_resumes_and_refills(tmp_path, caplog):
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
    payload = torch.load(ck, weights_only=True)["payload"]  # inside the integrity header
    assert "replay" not in payload["agent"] and int(payload["agent"]["t"]) == 100
    agent, log = train([cfg], "CartPole-v1", [0], 300, progress=False, checkpoint=ck,
                       checkpoint_interval=100, eval_interval=50, eval_episodes=1,
                       checkpoint_replay=False)
    err = caplog.text  # a distalign warning, through logging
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


def test_iqn_learns_nchain_distribution():
    """IQN on N-Chain (5, 13) learns the same law QR-DQN does (see test_agent's
    test_qrdqn_learns_nchain): Q*(s2, left) = 8.1 narrow; (s2, right) mean 7.29, wide, and
    ascending in tau (IQN's tau enters through the cosine embedding, so a learner that
    ignored or reversed it would fail the spread checks)."""
    from distalign.envs.nchain import LEFT

    cfg = AgentConfig(algo="iqn", hidden=(64,), lr=1e-3, start_steps=100, eps_decay_steps=500,
                      iqn_n=16, iqn_n_prime=16, iqn_k=16, n_quantiles=16)
    # IQN learns the tau-dependence through its embedding and needs a little longer than
    # QR-DQN: at 3,000 steps the (s2, left) sd was 0.22 / 0.15 (bound 0.3), so 4,000
    agent, _ = train([cfg] * 2, "nchain", [0, 1], 4000, [dict(right_modes=(5.0, 13.0))] * 2,
                     progress=False)
    q2 = agent.quantiles_at(np.array([2, 2]))  # (R, A, N) at the midpoint levels
    q1 = agent.quantiles_at(np.array([1, 1]))
    for r in range(2):
        assert abs(q2[r, LEFT].mean() - 8.1) < 0.3, q2[r].mean(-1)
        assert abs(q1[r, LEFT].mean() - 9.0) < 0.3, q1[r].mean(-1)
        assert q2[r, LEFT].std() < 0.3
        assert q2[r].mean(-1).argmax() == LEFT and q1[r].mean(-1).argmax() == LEFT
        assert q2[r, 1, -1] - q2[r, 1, 0] > 3.0
        assert q2[r, LEFT].std() < q2[r, 1].std() / 2


def test_iqn_loss_matches_pairwise_definition():
    """The agent's IQN loss equals Eq. 3 of Dabney et al. written out: levels drawn from the
    agent's generator in the order pred-target-action (replayed here)."""
    from gymnasium import spaces

    from distalign.distributional.agent import QuantileAgent
    from distalign.distributional.losses import quantile_huber_loss_naive

    cfg = AgentConfig(algo="iqn", hidden=(8,), batch_size=4, start_steps=0, iqn_n=5,
                      iqn_n_prime=3, iqn_k=2, iqn_embedding=4)
    space = spaces.Box(-1, 1, (3,), dtype=np.float32)
    agent = QuantileAgent([cfg], space, 2, [0], capacity=16)
    rng = np.random.default_rng(0)
    for _ in range(8):
        o, o2 = rng.standard_normal((2, 1, 3)).astype(np.float32)
        agent.replay.add(torch.as_tensor(o), torch.as_tensor(rng.integers(0, 2, 1)),
                         torch.as_tensor(rng.standard_normal(1), dtype=torch.float32),
                         torch.as_tensor(o2), torch.as_tensor([0.0]))
    state = agent.gens.get_state()
    obs, act, rew, nxt, term = agent.replay.sample(4, agent.gens)
    loss = agent._iqn_loss(obs, act, rew, nxt, term)
    # replay the draws by hand
    agent.gens.set_state(state)
    agent.replay.sample(4, agent.gens)
    with torch.no_grad():
        tk = torch.rand((1, 4, 2), generator=agent.gens[0])
        a_star = agent.target_net(nxt, tk).mean(-1).argmax(-1)
        tp = torch.rand((1, 4, 3), generator=agent.gens[0])
        z = agent.target_net(nxt, tp)[0, torch.arange(4), a_star[0]]  # (B, N')
        target = rew[0, :, None] + cfg.gamma * z
    taus = torch.rand((1, 4, 5), generator=agent.gens[0])
    pred = agent.net(obs, taus)[0, torch.arange(4), act[0]]  # (B, N)
    u = target[:, None, :] - pred[:, :, None]
    huber = torch.where(u.abs() <= 1, 0.5 * u**2, u.abs() - 0.5)
    by_hand = ((taus[0, :, :, None] - (u < 0).float()).abs() * huber).mean(-1).sum(-1).mean()
    assert torch.allclose(loss, by_hand, atol=1e-6)
    assert torch.allclose(quantile_huber_loss_naive(pred, target, taus[0]), by_hand, atol=1e-6)


def test_atari_frames_use_the_deduplicated_replay():
    """A Nature-CNN learner on uint8 frame stacks stores each frame about once."""
    from gymnasium import spaces

    from distalign.distributional.agent import QuantileAgent
    from distalign.distributional.replay import FrameStackReplay

    space = spaces.Box(0, 255, (4, 84, 84), dtype=np.uint8)
    agent = QuantileAgent([AgentConfig(**{**TINY, "torso": "auto"})], space, 3, [0],
                          capacity=64)
    assert agent.torso == "nature" and isinstance(agent.replay, FrameStackReplay)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (70, 84, 84), dtype=np.uint8)
    for t in range(60):
        obs, nxt = frames[t:t + 4][None], frames[t + 1:t + 5][None]
        agent.observe(obs, np.array([t % 3]), np.array([0.0]), nxt, np.array([False]))
    o, a, _, o2, _ = agent.replay.sample(8, torch.Generator().manual_seed(0))
    for k in range(8):
        t = int(np.flatnonzero((frames[:60, None] == o[0, k, :1].numpy()).all((-1, -2, -3)))[0])
        assert np.array_equal(o2[0, k].numpy(), frames[t + 1:t + 5]) and a[0, k] == t % 3
    assert agent.replay.nbytes() < 4 * 60 * 84 * 84


@pytest.mark.parametrize("env, preset", [("atari:Pong:noops", "atari"),
                                         ("minatar:breakout", "minatar"),
                                         ("LunarLander-v3", "lunarlander"),
                                         ("nchain", "nchain"), ("CartPole-v1", "nchain")])
def test_default_preset_follows_the_environment(env, preset):
    from distalign.envs.make import default_preset

    assert default_preset(env) == preset
