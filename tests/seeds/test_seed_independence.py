"""Seeds that mean one thing (issue 18, section 2): run r of a batch is the run its seed gives
alone.

What is compared, and how exactly:

* the trajectory (behaviour actions, states, episode ends and returns, evaluation scores):
  identical. Every random draw of run r comes from run r's own streams (its seed, never its
  position or its batch-mates), the environment draws rewards per chain from the run's seed,
  and rewards are computed by elementwise IEEE operations, so equal actions give bit-equal
  rewards. Actions are argmaxes of network outputs that agree to float rounding (below); they
  could only differ where two actions' scores lie within ~1e-6 of each other, which these
  short runs never meet.
* the parameters: to 1e-5. Batched kernels (``baddbmm`` over R runs) may round differently
  from the R = 1 call, and for a non-power-of-two R the per-run gradient scale R / (R B) is
  not exactly 1 / B, so bit-equality is not promised (networks.py), only rounding-level
  agreement after a few hundred Adam steps.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from distalign.distributional.config import AgentConfig
from distalign.distributional.trainer import train

SMALL = dict(n_quantiles=8, hidden=(16,), batch_size=16, start_steps=50, lr=1e-3,
             eps_decay_steps=150, target_update_interval=20, update_interval=1, eps_eval=0.3)
STEPS = 300


def _assert_run_equals_alone(batch_agent, batch_log, r: int, agent, log) -> None:
    np.testing.assert_array_equal(batch_log.actions[:, r], log.actions[:, 0])
    if log.states is not None:
        np.testing.assert_array_equal(batch_log.states[:, r], log.states[:, 0])
    assert batch_log.episodes[r] == log.episodes[0]
    assert [e[1][r] for e in batch_log.evals] == [e[1][0] for e in log.evals]
    assert [e[0] for e in batch_log.evals] == [e[0] for e in log.evals]
    for pb, ps in zip(batch_agent.net.parameters(), agent.net.parameters(), strict=True):
        torch.testing.assert_close(pb[r], ps[0], rtol=0, atol=1e-5)


def _nchain_batch(algo: str, n_runs: int):
    """A heterogeneous batch: reward settings, seeds and PQR's Delta_0 / DLTV's c differ."""
    rng = np.random.default_rng(17)
    seeds = [int(s) for s in rng.permutation(1000)[:n_runs]]
    settings = [(5.0, 13.0), (1.0, 17.0), (8.0, 10.0), (3.0, 15.0)]
    kwargs = [{"right_modes": settings[k % 4]} for k in range(n_runs)]
    configs = [AgentConfig(algo=algo, c=10.0 + k, delta0=100.0 + 10 * k, **SMALL)
               for k in range(n_runs)]
    return configs, seeds, kwargs


@pytest.mark.parametrize("algo, n_runs", [("qrdqn", 32), ("pqr", 3), ("pdltv", 5),
                                          ("iqn", 4)])
def test_nchain_run_of_a_batch_equals_its_seed_alone(algo, n_runs):
    """QR-DQN in a batch of 32 (epsilon-greedy and start-step draws), PQR (Dirichlet chunks),
    p-DLTV (one normal per step) and IQN (levels per call, in acting, learning and
    evaluation); evaluations every 100 steps (their epsilon_eval draws must not leak into
    the next evaluation through the slowest batch-mate)."""
    configs, seeds, kwargs = _nchain_batch(algo, n_runs)
    kw = dict(progress=False, eval_interval=100, eval_episodes=2)
    batch_agent, batch_log = train(configs, "nchain", seeds, STEPS, kwargs, **kw)
    assert len(set(map(tuple, batch_log.actions.T.tolist()))) == n_runs  # runs do differ
    for r in sorted({1, n_runs - 1}):
        agent, log = train([configs[r]], "nchain", [seeds[r]], STEPS, [kwargs[r]], **kw)
        assert sum(ret != 0.0 for _, ret in log.episodes[0]) >= 3  # rewards were drawn
        _assert_run_equals_alone(batch_agent, batch_log, r, agent, log)


def test_nchain_run_does_not_depend_on_its_position_or_batch_mates():
    """The same seed and config at another position, among other seeds: the same run."""
    cfg = AgentConfig(algo="pqr", **SMALL)
    a1, l1 = train([cfg] * 3, "nchain", [0, 1, 2], 200, progress=False)
    a2, l2 = train([cfg] * 2, "nchain", [9, 0], 200, progress=False)
    np.testing.assert_array_equal(l1.actions[:, 0], l2.actions[:, 1])
    assert l1.episodes[0] == l2.episodes[1]
    for p1, p2 in zip(a1.net.parameters(), a2.net.parameters(), strict=True):
        torch.testing.assert_close(p1[0], p2[1], rtol=0, atol=1e-5)


def test_cartpole_run_of_a_batch_equals_its_seed_alone():
    """gymnasium's SyncVectorEnv: sub-env r is reset with seeds[r], the learner's draws
    come from run r's streams; Box observations take the per-sample network path."""
    cfg = AgentConfig(algo="qrdqn", **{**SMALL, "start_steps": 40})
    seeds = [7, 3, 11]
    kw = dict(progress=False, eval_interval=125, eval_episodes=1)
    batch_agent, batch_log = train([cfg] * 3, "CartPole-v1", seeds, 250, **kw)
    agent, log = train([cfg], "CartPole-v1", [3], 250, **kw)
    assert len(log.episodes[0]) >= 5
    _assert_run_equals_alone(batch_agent, batch_log, 1, agent, log)
