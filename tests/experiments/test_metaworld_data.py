"""``data metaworld``: a tiny generated dataset, its oracle labels, resume, and a PPL smoke run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("metaworld")

from distalign.cli import main  # noqa: E402
from distalign.envs.metaworld import check_advantage_oracle  # noqa: E402
from distalign.errors import UserError  # noqa: E402
from distalign.experiments.metaworld_data import generate  # noqa: E402
from distalign.preference.data import DensePairs, Labeler, load_dataset  # noqa: E402
from distalign.preference.gaussian import GaussianConfig, GaussianPolicy, train_offline  # noqa

SIGMAS = {"p20": 1.76, "p50": 1.43}  # noise levels of the noisy behaviour


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("mw")
    res = generate("button-press", "heterogeneous", "sparse", 8, out, seed=0, sigmas=SIGMAS,
                   segment_length=16, segments_per_episode=2, episodes_per_part=1, workers=1,
                   quiet=True, behaviour="noisy")
    return out, res


def test_dataset_has_exact_labels_and_consistent_preferences(tiny):
    out, res = tiny
    seg, pairs, meta = load_dataset(out / "dataset.npz")
    assert seg.obs.shape == (8, 16, 39) and seg.label_kind == "gaussian"
    assert set(seg.behaviour_names) == {"p20", "p50"} and len(set(seg.behaviour_id)) == 2
    # the label is the recorded action's density: a standardised residual of unit scale
    z = (seg.actions - seg.label_mean) / np.exp(seg.label_log_std)
    assert 0.5 < z.std() < 1.5
    score = seg.scores["advantage"].sum(1)
    assert np.all(score[pairs.first] >= score[pairs.second])  # preferred first
    assert sorted(np.r_[pairs.first, pairs.second].tolist()) == list(range(8))
    assert meta["sigmas"] == SIGMAS and res["env_steps"] > 8 * 16


def test_rerun_resumes_from_parts(tiny):
    out, _ = tiny
    seg0, pairs0, _ = load_dataset(out / "dataset.npz")
    parts = sorted((out / "parts").glob("*.npz"))
    stamps = [p.stat().st_mtime_ns for p in parts]
    generate("button-press", "heterogeneous", "sparse", 8, out, seed=0, sigmas=SIGMAS,
             segment_length=16, segments_per_episode=2, episodes_per_part=1, workers=1,
             quiet=True, behaviour="noisy")
    assert len(parts) == 4 and [p.stat().st_mtime_ns for p in parts] == stamps  # reused
    seg1, pairs1, _ = load_dataset(out / "dataset.npz")
    assert np.array_equal(seg0.obs, seg1.obs) and np.array_equal(pairs0.label, pairs1.label)


def test_oracle_telescoping_matches_stepwise_advantages():
    r = check_advantage_oracle("drawer-open", seed=1, length=6, start=10)
    assert r["abs_error"] < 1e-8


def test_ppl_smoke_beats_untrained_policy_on_preferred_actions(tiny):
    torch.set_num_threads(1)
    out, _ = tiny
    seg, pairs, _ = load_dataset(out / "dataset.npz")
    dense = DensePairs(seg, Labeler(scorer="optimal-advantage"))
    cfg = GaussianConfig(method="ppl", hidden=(32, 32), bc_steps=0, steps=200, warmup=10,
                         lr=3e-3, batch=8, lookahead=2)
    policy = train_offline(seg, dense, cfg, seed=0)
    untrained = GaussianPolicy(39, 4, (32, 32), cfg.log_std)
    obs = torch.from_numpy(np.array(seg.obs[pairs.first]))
    act = torch.from_numpy(np.array(seg.actions[pairs.first]))
    with torch.no_grad():
        assert policy.log_prob(obs, act).mean() > untrained.log_prob(obs, act).mean()


def test_bad_requests_are_refused(tmp_path, capsys):
    with pytest.raises(UserError, match="even"):
        generate("button-press", "homogeneous", "sparse", 7, tmp_path, sigmas=SIGMAS)
    assert main(["data", "metaworld", "--task", "laundry", "--segments", "4",
                 "--sigma-p20", "1", "--sigma-p50", "1", "--out", str(tmp_path)]) == 2
    capsys.readouterr()
    with pytest.raises(SystemExit) as refused:  # a closed set: argparse refuses the choice
        main(["data", "minari", "--task", "button-press", "--segments", "4",
              "--out", str(tmp_path)])
    assert refused.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'minari'" in err and len(err.splitlines()) == 1


def test_a_rerun_reuses_the_calibration(tmp_path, monkeypatch):
    """Resuming a generation does not calibrate again (it costs ~10 x episodes rollouts)."""
    import distalign.envs.metaworld as mw

    kw = dict(seed=0, calibrate_episodes=1, segment_length=16, segments_per_episode=2,
              episodes_per_part=1, workers=1, quiet=True)
    first = generate("button-press", "homogeneous", "dense", 2, tmp_path, **kw)

    def refuse(*args, **kwargs):
        raise AssertionError("calibrated again")

    monkeypatch.setattr(mw, "calibrate", refuse)
    again = generate("button-press", "homogeneous", "dense", 2, tmp_path, **kw)
    assert again["sigmas"] == first["sigmas"]
    with pytest.raises(AssertionError, match="calibrated again"):  # a new key recalibrates
        generate("button-press", "homogeneous", "dense", 2, tmp_path, **{**kw, "seed": 1})
