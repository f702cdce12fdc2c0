"""Seeds that mean one thing on the finite MDPs: chapter 4's regret runner and chapter 5's
batched tabular preference learners give a seed the same run whatever else is trained with it.

Chapter 4 runs seeds one after another, each from its own streams (seed, 0) / (seed, 1), so
its runs are bit-equal. Chapter 5 trains R tabular policies in one Adam step; each run's
minibatches come from its own seed (``train_tabular(seed=[...])``), and its parameters equal
the run trained alone to float64 rounding (the batch loss sums R means, so run r's gradient
is R / (R B) instead of 1 / B per sample, exact only for powers of two).
"""

from __future__ import annotations

import numpy as np
import pytest

from distalign.experiments import ppl_tabular as ch5
from distalign.experiments import sflsvi_regret as ch4
from distalign.lsvi.config import LSVIConfig
from distalign.lsvi.runner import run_learner
from distalign.preference.tabular import TabularConfig, train_tabular

CH4_MDP = {"name": "random", "H": 4, "kwargs": {"S": 4, "A": 2}}
CH5_MDP = {"kind": "random", "S": 6, "A": 3, "gamma": 0.9}


@pytest.mark.parametrize("algo", ["sf-lsvi", "ucbvi-bernstein"])
def test_chapter4_seed_in_a_cell_equals_the_seed_alone(algo):
    cfg = {"algo": algo}
    cell = ch4.regret_job(CH4_MDP, cfg, 60, [4, 2, 9])
    alone = run_learner(ch4.build_mdp(CH4_MDP), LSVIConfig(**cfg), 60, 2)
    np.testing.assert_array_equal(cell["regret"][1], alone["regret"])
    assert not np.array_equal(cell["regret"][0], cell["regret"][1])  # seeds do differ


@pytest.mark.parametrize("method, pairing, flip", [("ppl", "dense", 0.2), ("cpl", "sparse", 0.0),
                                                   ("bc", "dense", 0.0)])
def test_chapter5_run_of_a_batch_equals_its_seed_alone(method, pairing, flip):
    """Run r's data and minibatches come from seed r alone: the batch [0, 1, 2] trained with
    minibatch seeds [10, 11, 12] holds, in row 1, the policy of seed 1 trained alone."""
    mdp = ch5.build_mdp(CH5_MDP)
    data, _ = ch5.make_data(CH5_MDP, "heterogeneous", pairing, [0, 1, 2], 6, 48, flip, None)
    one, _ = ch5.make_data(CH5_MDP, "heterogeneous", pairing, [1], 6, 48, flip, None)
    np.testing.assert_array_equal(data.obs[1], one.obs[0])
    cfg = TabularConfig(method=method, steps=60)
    batch = train_tabular(cfg, data, mdp.S, mdp.A, seed=[10, 11, 12])
    alone = train_tabular(cfg, one, mdp.S, mdp.A, seed=[11])
    np.testing.assert_allclose(batch[1], alone[0], rtol=0, atol=1e-10)
    other = train_tabular(cfg, one, mdp.S, mdp.A, seed=[12])  # the minibatch seed matters
    assert np.abs(other[0] - alone[0]).max() > 1e-6
