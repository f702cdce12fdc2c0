"""P-IQL on the synthetic continuous task of test_gaussian: the reward model learns the
preferences and the actor moves towards the expert."""

from __future__ import annotations

import numpy as np
import torch

from distalign.preference.data import DensePairs, Labeler
from distalign.preference.gaussian import GaussianPolicy
from distalign.preference.piql import PIQL, PIQLConfig, expectile_loss

from .test_gaussian import _dataset, _expert_loglik


def test_expectile_loss_weights():
    d = torch.tensor([-1.0, 2.0])
    assert torch.isclose(expectile_loss(d, 0.7), torch.tensor((0.3 * 1 + 0.7 * 4) / 2))


def test_piql_learns_the_preferences_and_improves_the_policy():
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    seg = _dataset(rng)
    pairs = DensePairs(seg, Labeler(scorer="regret"))
    cfg = PIQLConfig(hidden=(32, 32), lr=3e-3, batch=32, transition_batch=128,
                     reward_steps=300, steps=300)
    model = PIQL(2, 2, cfg).fit(seg, pairs, seed=0)
    held = pairs.all_pairs()
    obs = torch.from_numpy(np.array(seg.obs))
    act = torch.from_numpy(np.array(seg.actions))
    with torch.no_grad():
        ret = model.r(obs, act).sum(-1).numpy()
    pred = ret[held.first] > ret[held.second]
    hard = held.label != 0.5
    acc = np.mean(pred[hard] == (held.label[hard] > 0.5))
    assert acc > 0.8, acc
    assert _expert_loglik(model.policy, rng) > _expert_loglik(
        GaussianPolicy(2, 2, (32, 32), -1.5), rng) + 1.0
    assert model.n_parameters() > 4 * sum(p.numel() for p in model.policy.parameters()) * 0.9
