"""Seeds that mean one thing on the pixel environments: MinAtar (a SyncVectorEnv of per-seed
games) and Atari (the ALE's vector env, sub-env r seeded by seeds[r]) with their conv torsos.

Same comparison as ``test_seed_independence.py``: identical actions and episodes, parameters
to 1e-5 (the conv torsos run the R = 1 op per run, the head is a batched matmul).
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch

from distalign.distributional.config import AgentConfig
from distalign.distributional.trainer import train

TINY = dict(n_quantiles=8, batch_size=4, start_steps=30, lr=1e-3, eps_decay_steps=60,
            target_update_interval=20, memory_size=200, eps_eval=0.3)


def _check(env_id: str, steps: int, seeds: list[int], r: int) -> None:
    cfg = AgentConfig(algo="qrdqn", **TINY)
    kw = dict(progress=False, eval_interval=steps, eval_episodes=1)
    batch_agent, batch_log = train([cfg] * len(seeds), env_id, seeds, steps, **kw)
    agent, log = train([cfg], env_id, [seeds[r]], steps, **kw)
    assert not np.array_equal(batch_log.actions[:, 0], batch_log.actions[:, 1])
    np.testing.assert_array_equal(batch_log.actions[:, r], log.actions[:, 0])
    assert batch_log.episodes[r] == log.episodes[0]
    assert [e[1][r] for e in batch_log.evals] == [e[1][0] for e in log.evals]
    for pb, ps in zip(batch_agent.net.parameters(), agent.net.parameters(), strict=True):
        torch.testing.assert_close(pb[r], ps[0], rtol=0, atol=1e-5)


def test_minatar_run_of_a_batch_equals_its_seed_alone():
    pytest.importorskip("minatar")
    _check("minatar:breakout", 120, [5, 1, 8], 1)


@pytest.mark.skipif(not (importlib.util.find_spec("ale_py") and importlib.util.find_spec("cv2")),
                    reason="Atari needs ale-py and opencv-python-headless")
def test_atari_run_of_a_batch_equals_its_seed_alone():
    _check("atari:Breakout:sticky", 80, [5, 1], 1)
