"""The chapter-5 front door: fit on arrays or a dataset file, predict, save, load."""

from __future__ import annotations

import numpy as np
import pytest
from api_helpers import S, continuous_data, good_action, tabular_data

from distalign import BC, CPL, DPO, PIQL, PPL, SFT, UserError
from distalign.preference.data import SegmentSet, save_dataset

STATES = np.arange(S)


@pytest.mark.parametrize("cls, kw", [(PPL, {}), (CPL, {}), (SFT, {}), (DPO, {}),
                                     (PPL, {"method": "ppl-det"})])
def test_tabular_learners_prefer_the_preferred_behaviour(cls, kw, tmp_path):
    """Preferred segments take the good action more often, so every preference learner's
    greedy policy takes it in every state; the saved model acts the same."""
    model = cls(steps=200, batch=16, **kw).fit(tabular_data())
    assert model.kind == "tabular" and model.probs.shape == (S, 3)
    np.testing.assert_array_equal(model.predict(STATES), good_action(STATES))
    loaded = cls.load(model.save(tmp_path / "m.pt"))
    np.testing.assert_array_equal(loaded.probs, model.probs)
    assert loaded.method == model.method and isinstance(loaded.predict(2), int)


def test_a_dataset_file_and_dense_pairs(tmp_path):
    """A file without pairs: dense pairs labelled by the data's regret scores."""
    d = tabular_data()
    regret = (d["actions"] != good_action(d["obs"])).astype(np.float64)  # bad action: regret 1
    seg = SegmentSet(obs=d["obs"], actions=d["actions"], label_kind="categorical",
                     label_probs=d["label_probs"], scores={"regret": regret})
    save_dataset(tmp_path / "d.npz", seg, None, meta={"S": S})
    model = CPL(steps=200, batch=16).fit(tmp_path / "d.npz")
    assert model.info["pairs"] is None and model.info["labeler"]["scorer"] == "regret"
    np.testing.assert_array_equal(model.predict(STATES), good_action(STATES))


def test_continuous_learners_fit_save_load(tmp_path):
    data = continuous_data()
    bc = BC(bc_steps=400, batch=32, hidden=(16,), lr=3e-3).fit(data)
    obs = data["obs"].reshape(-1, 3)
    err = np.mean((bc.predict(obs) - 0.5 * obs[:, :2]) ** 2)
    assert err < 0.5 * np.var(0.5 * obs[:, :2])  # it learned the behaviour's mean
    for model in (bc, PPL(bc_steps=20, steps=20, batch=8, hidden=(16,)).fit(data),
                  PIQL(reward_steps=10, steps=10, batch=8, hidden=(16,)).fit(data)):
        loaded = type(model).load(model.save(tmp_path / f"{type(model).__name__}.pt"))
        np.testing.assert_allclose(loaded.predict(obs[:5]), model.predict(obs[:5]), rtol=1e-6)
        assert loaded.kind == model.kind


def test_preference_refusals():
    with pytest.raises(UserError, match="continuous"):
        DPO().fit(continuous_data())  # DPO is tabular only
    with pytest.raises(UserError, match="continuous"):
        PIQL().fit(tabular_data())
    with pytest.raises(UserError, match="unknown PPL setting 'stepz'"):
        PPL(stepz=3)
    with pytest.raises(UserError, match="is not a setting of the tabular learner"):
        PPL(bc_steps=3).fit(tabular_data())
    unlabelled = {k: v for k, v in tabular_data().items()
                  if k not in ("label_kind", "label_probs")}
    with pytest.raises(UserError, match="policy labels"):
        PPL(steps=5).fit(unlabelled)
    with pytest.raises(UserError, match="no policy yet"):
        PPL().predict(0)
