"""Likelihood mismatch (§5.2.1, Fig. 5.3): its rate, the MDPs and behaviours that raise it,
and the trainer's contrast / soft-label wiring."""

from __future__ import annotations

import numpy as np
import pytest

from distalign.envs.finite import soft_policy_evaluation, soft_value_iteration
from distalign.envs.mismatch import fork_mdp, layer_behaviour, local_behaviour, ring_mdp
from distalign.errors import UserError
from distalign.experiments import ppl_tabular as study
from distalign.preference import losses
from distalign.preference.tabular import StackedData, TabularConfig, mismatch_rate, train_tabular


def _rate(spec: dict, kind, T: int, n: int = 96, model: str = "regret") -> float:
    mdp = study.build_mdp(spec)
    design = study.design_of(kind)
    gt = study.ground_truth(mdp, None if design["family"] == "eps" else design)
    seg = study.sample_segments(mdp, gt, design, n, T, np.random.default_rng(0), model)
    return study.dataset_mismatch(gt, seg)


def test_mismatch_rate_counts_sign_disagreements():
    pi = np.array([[0.7, 0.2, 0.1], [0.1, 0.1, 0.8]])
    obs = np.array([[0, 1], [0, 1], [1, 0]])
    act = np.array([[0, 2], [1, 0], [2, 0]])  # CPL at pi*: seg 0 = seg 2 > seg 1
    first, second = np.array([0, 1, 0, 2]), np.array([1, 0, 2, 1])
    assert mismatch_rate(pi, obs, act, first, second, np.array([1.0, 0.0, 0.5, 1.0])) == 0.0
    assert mismatch_rate(pi, obs, act, first, second, np.array([0.0, 1.0, 0.5, 0.2])) == 1.0
    # a tie in the label is no preference (left out); a tie in the logit is half a mistake
    assert mismatch_rate(pi, obs, act, first[2:3], second[2:3], np.array([1.0])) == 0.5
    assert mismatch_rate(pi, obs, act, first[2:3], second[2:3], np.array([0.5])) == 0.0


def test_advantage_labels_never_contradict_cpl_and_regret_labels_do():
    spec = {"kind": "ring", "layers": 8, "width": 3, "A": 3, "gamma": 0.9}
    hidden = {"family": "downstream", "from_layer": 4, "eps": [0.5, 1.0], "start": "episode"}
    assert _rate(spec, hidden, 4, model="advantage") == 0.0
    assert _rate(spec, hidden, 4) > 0.2


def test_designs_raise_the_mismatch_of_the_eps_mix():
    """(1 - eps) pi* + eps worst shows its suboptimality at every step, so regret labels
    almost never contradict CPL; hiding it downstream of the segments does."""
    rnd = {"kind": "random", "S": 10, "A": 3, "gamma": 0.9}
    ring = {"kind": "ring", "layers": 8, "width": 3, "A": 3, "gamma": 0.9}
    eps = _rate(rnd, "heterogeneous", 4)
    visible = _rate(ring, {"family": "downstream", "from_layer": 0, "eps": [0.5, 1.0],
                           "start": "episode"}, 4)
    hidden = _rate(ring, {"family": "downstream", "from_layer": 4, "eps": [0.5, 1.0],
                          "start": "episode"}, 4)
    assert eps < 0.06 and visible < 0.1 and hidden > visible + 0.15, (eps, visible, hidden)
    # Fig. 5.3: no outcome noise, no mismatch; noise makes the branches look like luck
    quiet = _rate({"kind": "fork", "noise": 0.0, "gamma": 0.9}, {"family": "fork"}, 2)
    noisy = _rate({"kind": "fork", "noise": 0.4, "gamma": 0.9}, {"family": "fork"}, 2)
    assert quiet == 0.0 and noisy > 0.05, (quiet, noisy)


def test_ring_moves_one_layer_per_step_and_starts_in_layer_zero():
    mdp = ring_mdp(5, 3, 2, 0.9, np.random.default_rng(1))
    layer = np.asarray(mdp.info["layer"])
    src, _, dst = np.nonzero(mdp.P)
    assert np.array_equal(layer[dst], (layer[src] + 1) % 5)
    assert set(np.nonzero(mdp.init)[0]) == {0, 1, 2}
    _, _, pi = soft_value_iteration(mdp, 0.1)
    worst = np.eye(2)[np.argmin(pi, -1)]
    late = layer_behaviour(mdp, pi, worst, from_layer=3)
    assert np.array_equal(late[layer < 3], pi[layer < 3])
    assert np.array_equal(late[layer >= 3], worst[layer >= 3])


def test_fork_reverses_the_branch_preference_of_an_imprecise_behaviour():
    """Fig. 5.3: pi* heads for the precise branch (+20 in the figure); a behaviour that is
    imprecise there values the safe branch more (+10), so its own best move at the fork is
    the opposite of pi*'s. At noise 1/2 the move does not matter."""
    for noise in (0.0, 0.2, 0.4):
        mdp = fork_mdp(noise)
        Q, _, pi = soft_value_iteration(mdp, 0.1)
        worst = np.eye(2)[Q.argmin(-1)]
        mask = np.zeros(mdp.S, dtype=bool)
        mask[mdp.info["precise"]] = True
        imprecise = local_behaviour(pi, worst, mask)
        Qb, _ = soft_policy_evaluation(mdp, imprecise, 0.1)
        assert pi[0, 0] > 0.5 and Qb[0, 1] > Qb[0, 0]
        assert np.array_equal(imprecise[~mask], pi[~mask])
    _, _, pi = soft_value_iteration(fork_mdp(0.5), 0.1)
    np.testing.assert_allclose(pi[0], [0.5, 0.5], atol=1e-9)
    with pytest.raises(UserError, match="noise"):
        fork_mdp(0.6)


def test_contrast_changes_training_only_below_lambda_one():
    spec = {"kind": "random", "S": 6, "A": 3, "gamma": 0.9}
    mdp = study.build_mdp(spec)
    data, _ = study.make_data(spec, "heterogeneous", "dense", [0], 6, 48, 0.0, None)
    train = [train_tabular(TabularConfig(method="ppl", steps=8, lam=lam, contrast=c), data,
                           mdp.S, mdp.A, 1) for lam in (0.5, 1.0) for c in ("literal",
                                                                           "symmetric")]
    assert not np.allclose(train[0], train[1], atol=1e-6)
    np.testing.assert_allclose(train[2], train[3], rtol=0, atol=1e-12)
    with pytest.raises(UserError, match="contrast"):
        TabularConfig(contrast="both")


@pytest.mark.parametrize("rule, lam, biased", [("bt-soft", 0.5, True),
                                               ("deterministic", 0.5, False),
                                               ("bt-soft", 1.0, False)])
def test_trainer_uses_the_biased_loss_exactly_for_soft_labels_below_lambda_one(
        monkeypatch, rule, lam, biased):
    spec = {"kind": "random", "S": 6, "A": 3, "gamma": 0.9}
    mdp = study.build_mdp(spec)
    data, _ = study.make_data(spec, "heterogeneous", "dense", [0], 6, 48, 0.0, None, rule)
    if rule == "deterministic":  # no ties: every pair is a hard label, preferred first
        data.scores = data.scores + 1e-9 * np.arange(data.scores.shape[1])
    seen = []
    real = losses.preference_loss

    def spy(logits, labels, scale=1.0, reverse_logits=None):
        seen.append(reverse_logits is not None)
        return real(logits, labels, scale, reverse_logits)

    monkeypatch.setattr(losses, "preference_loss", spy)
    for method in ("cpl", "ppl", "ppl-exact"):
        seen.clear()
        train_tabular(TabularConfig(method=method, steps=3, lam=lam), data, mdp.S, mdp.A, 0)
        assert seen == [biased] * 3, (method, seen)


def test_stacked_data_of_a_design_carry_its_behaviours():
    spec = {"kind": "fork", "noise": 0.3, "gamma": 0.9}
    data, per_seed = study.make_data(spec, {"family": "fork"}, "sparse", [0, 1], 2, 16, 0.0,
                                     None)
    assert isinstance(data, StackedData) and data.behaviours.shape == (2, 3, 2)
    assert per_seed[0]["behaviour_names"] == ["optimal", "imprecise"]
    first, second, y = data.pairs
    assert first.shape == (2, 64) and (y >= 0.5).all()
