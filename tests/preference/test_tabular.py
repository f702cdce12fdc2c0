"""The tabular preference trainer: every method, seed batching, and the identities of §5.2.3."""

from __future__ import annotations

import numpy as np
import pytest

from distalign.errors import UserError
from distalign.experiments import ppl_tabular as study
from distalign.preference.tabular import METHODS, StackedData, TabularConfig, train_tabular

SPEC = {"kind": "random", "S": 6, "A": 3, "gamma": 0.9}


@pytest.fixture(scope="module")
def setting():
    mdp = study.build_mdp(SPEC)
    data, _ = study.make_data(SPEC, "heterogeneous", "dense", [0, 1], 6, 64, 0.0, None)
    return mdp, study.ground_truth(mdp), data


@pytest.mark.parametrize("method", METHODS)
def test_every_method_trains_to_valid_policies(setting, method):
    mdp, gt, data = setting
    pis = train_tabular(TabularConfig(method=method, steps=30), data, mdp.S, mdp.A, seed=0)
    assert pis.shape == (2, mdp.S, mdp.A) and np.allclose(pis.sum(-1), 1.0)


def test_preference_learning_beats_uniform_and_bc(setting):
    mdp, gt, data = setting
    res = {m: study.evaluate(mdp, gt, train_tabular(TabularConfig(method=m, steps=300), data,
                                                     mdp.S, mdp.A, seed=0))
           for m in ("bc", "ppl", "cpl")}
    for m in ("ppl", "cpl"):
        assert res[m]["normalized_return"].mean() > 0.5
        assert res[m]["normalized_return"].mean() > res["bc"]["normalized_return"].mean() + 0.1


def test_ppl_with_no_lookahead_trains_exactly_like_cpl(setting):
    mdp, _, data = setting
    a = train_tabular(TabularConfig(method="ppl", steps=40, lookahead=0), data, mdp.S, mdp.A, 3)
    b = train_tabular(TabularConfig(method="cpl", steps=40), data, mdp.S, mdp.A, 3)
    assert np.allclose(a, b, atol=1e-12)


def test_ppl_with_one_hot_labels_trains_exactly_like_ppl_deterministic(setting):
    mdp, _, data = setting
    one_hot = StackedData(data.obs, data.actions, np.eye(mdp.A)[data.actions],
                          scores=data.scores)
    a = train_tabular(TabularConfig(method="ppl", steps=40), one_hot, mdp.S, mdp.A, 3)
    b = train_tabular(TabularConfig(method="ppl-det", steps=40), data, mdp.S, mdp.A, 3)
    assert np.allclose(a, b, atol=1e-10)


def test_runs_in_a_batch_do_not_interact(setting):
    """Each run sees only its own data: perturbing run 1's segments leaves run 0 unchanged."""
    mdp, _, data = setting
    other = StackedData(data.obs.copy(), data.actions.copy(), data.label_probs.copy(),
                        scores=data.scores.copy())
    other.scores[1] = -other.scores[1]
    cfg = TabularConfig(method="ppl", steps=40)
    a = train_tabular(cfg, data, mdp.S, mdp.A, 5)
    b = train_tabular(cfg, other, mdp.S, mdp.A, 5)
    assert np.allclose(a[0], b[0], atol=1e-12) and not np.allclose(a[1], b[1])


@pytest.mark.parametrize("kw, match", [(dict(method="ipo"), "unknown method"),
                                       (dict(lam=-1.0), "lam"), (dict(lookahead=-1), "L"),
                                       (dict(lr=0.0), "lr")])
def test_bad_config(kw, match):
    with pytest.raises(UserError, match=match):
        TabularConfig(**kw)


def test_torch_sequential_kl_equals_the_exact_solver():
    import torch

    from distalign.envs.finite import sequential_kl
    from distalign.preference.tabular import sequential_kl_table

    mdp = study.build_mdp(SPEC)
    rng = np.random.default_rng(0)
    beh = rng.dirichlet(np.ones(mdp.A), size=(2, mdp.S))
    learner = rng.dirichlet(np.ones(mdp.A), size=(3, mdp.S))
    inv = np.linalg.inv(np.eye(mdp.S)[None] - mdp.gamma * np.einsum("ksa,sat->kst", beh,
                                                                      mdp.P))
    D = sequential_kl_table(torch.as_tensor(mdp.P), mdp.gamma, torch.as_tensor(beh),
                            torch.as_tensor(inv), torch.log(torch.as_tensor(learner))).numpy()
    for r in range(3):
        for k in range(2):
            assert np.allclose(D[r, k], sequential_kl(mdp, beh[k], learner[r]), atol=1e-10)


def test_correctly_specified_regret_model_recovers_pi_star():
    """Under Bradley-Terry regret labels (§5.2.2) the exact regret model is the true one (Thm
    5.2.4): with lam = 1 it gets closer to pi* than CPL, which assumes optimal behaviour."""
    mdp = study.build_mdp(SPEC)
    gt = study.ground_truth(mdp)
    data, _ = study.make_data(SPEC, "heterogeneous", "dense", [0, 1], 8, 128, 0.0, None,
                              "bt-soft")
    kl = {m: study.evaluate(mdp, gt, train_tabular(
        TabularConfig(method=m, steps=600, lam=1.0), data, mdp.S, mdp.A, 0))["kl_star"].mean()
          for m in ("cpl", "ppl-exact")}
    assert kl["ppl-exact"] < 0.5 * kl["cpl"], kl
