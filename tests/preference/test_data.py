"""Preference data (chapter 5): validation, labelers, pairing and the .npz format."""

from __future__ import annotations

import io
import itertools
import zipfile

import numpy as np
import pytest
from scipy.special import expit

from distalign.errors import UserError
from distalign.preference.data import (
    DensePairs,
    Labeler,
    PreferenceSet,
    SegmentSet,
    cut_segments,
    label_index_pairs,
    label_pairs,
    load_dataset,
    require_min_length,
    require_policy_labels,
    save_dataset,
    segment_scores,
    sparse_pairs,
)

M, T, S, A = 6, 5, 4, 3


def tabular(rng=None, **kw) -> SegmentSet:
    rng = np.random.default_rng(0) if rng is None else rng
    probs = rng.dirichlet(np.ones(A), size=(M, T))
    u = rng.random((M, T, 1))
    actions = (u > np.cumsum(probs, -1)).sum(-1).clip(0, A - 1)
    args = dict(obs=rng.integers(S, size=(M, T)), actions=actions, label_kind="categorical",
                label_probs=probs, behaviour_id=np.arange(M) % 2,
                behaviour_names=("opt", "sub"),
                scores={"regret": rng.random((M, T)), "reward": rng.random((M, T)),
                        "advantage": -rng.random((M, T))})
    args.update(kw)
    return SegmentSet(**args)


def continuous(rng=None, **kw) -> SegmentSet:
    rng = np.random.default_rng(1) if rng is None else rng
    args = dict(obs=rng.normal(size=(M, T, 7)).astype(np.float32),
                actions=rng.uniform(-1, 1, size=(M, T, 2)).astype(np.float32),
                label_kind="gaussian", label_mean=rng.normal(size=(M, T, 2)),
                label_log_std=np.full((M, T, 2), -1.5),
                behaviour_id=np.zeros(M, dtype=int), behaviour_names=("sac-50",),
                scores={"regret": rng.random((M, T))})
    args.update(kw)
    return SegmentSet(**args)


def assert_same(a: SegmentSet, b: SegmentSet) -> None:
    for key in ("obs", "actions", "label_probs", "label_mean", "label_log_std",
                "behaviour_id"):
        x, y = getattr(a, key), getattr(b, key)
        assert (x is None) == (y is None), key
        if x is not None:
            assert x.dtype == y.dtype and np.array_equal(x, y), key
    assert a.label_kind == b.label_kind and a.behaviour_names == b.behaviour_names
    assert a.scores.keys() == b.scores.keys()
    for k in a.scores:
        assert a.scores[k].dtype == np.float64 and np.array_equal(a.scores[k], b.scores[k])


# ------------------------------------------------------------------ construction validation


def test_valid_sets_and_types():
    seg, cont = tabular(), continuous()
    assert len(seg) == M and seg.length == T and seg.n_actions == A and seg.discrete_actions
    assert seg.obs.dtype == np.int64 and seg.label_probs.dtype == np.float64
    assert cont.obs.dtype == np.float32 and cont.label_mean.dtype == np.float32
    assert cont.act_dim == 2 and cont.n_actions is None and not cont.discrete_actions
    with pytest.raises(ValueError):  # validated arrays are read-only copies
        seg.obs[0, 0] = 1


@pytest.mark.parametrize("make, kw, msg", [
    (tabular, dict(actions=np.zeros((M, T + 1), int)), "disagree on"),
    (tabular, dict(obs=np.zeros((M, T))), "integer .M, T. array for tabular"),
    (tabular, dict(obs=-np.ones((M, T), int)), "negative"),
    (tabular, dict(label_probs=np.full((M, T, A), 0.3)), "sum to 1"),
    (tabular, dict(label_probs=np.full((M, T + 1, A), 1 / A)), "label_probs has shape"),
    (tabular, dict(label_kind="gaussian"), "needs exactly"),
    (tabular, dict(label_kind="none"), "needs exactly"),
    (tabular, dict(label_kind="soft"), "unknown label_kind"),
    (tabular, dict(behaviour_id=np.full(M, 2)), "out of range for 2 behaviour_names"),
    (tabular, dict(behaviour_id=np.zeros(M - 1, int)), "behaviour_id has shape"),
    (tabular, dict(behaviour_names=("a", "a")), "distinct"),
    (tabular, dict(scores={"regret": np.zeros((M, T - 1))}), "scores\\['regret'\\] has shape"),
    (tabular, dict(scores={"regret": np.full((M, T), np.nan)}), "NaN"),
    (tabular, dict(scores={"bad key": np.zeros((M, T))}), "score name"),
    (continuous, dict(label_mean=np.zeros((M, T, 3))), "label_mean has shape"),
    (continuous, dict(label_kind="categorical", label_mean=None, label_log_std=None,
                      label_probs=np.full((M, T, A), 1 / A)), "integer .discrete. actions"),
    (continuous, dict(obs=np.full((M, T, 7), np.inf)), "NaN or inf"),
])
def test_bad_segment_sets(make, kw, msg):
    with pytest.raises(UserError, match=msg):
        make(**kw)


def test_taken_action_needs_positive_probability():
    seg = tabular()
    probs = np.array(seg.label_probs)
    a = seg.actions[2, 3]
    probs[2, 3] = 0.0
    probs[2, 3, (a + 1) % A] = 1.0
    with pytest.raises(UserError, match=r"zero probability .*segment 2, step 3"):
        tabular(label_probs=probs)
    probs = np.full((M, T, 2), 0.5)  # A = 2 but some actions are 2
    with pytest.raises(UserError, match="out of range"):
        tabular(label_probs=probs, actions=np.full((M, T), 2))


def test_subset_concat_and_behaviour_names():
    seg = tabular()
    sub = seg.subset([4, 1, 1])
    assert np.array_equal(sub.obs, seg.obs[[4, 1, 1]])
    assert np.array_equal(sub.scores["regret"], seg.scores["regret"][[4, 1, 1]])
    assert len(seg.subset(np.arange(M) < 2)) == 2
    for bad, msg in [([M], "must lie in"), ([-1], "must lie in"), ([], "at least one"),
                     (np.ones(M - 1, bool), "boolean subset mask")]:
        with pytest.raises(UserError, match=msg):
            seg.subset(bad)
    other = tabular(behaviour_names=("sub", "new"))  # "sub" is id 0 here, id 1 in seg
    both = seg.concat(other)
    assert both.behaviour_names == ("opt", "sub", "new")
    names = [both.behaviour_names[i] for i in both.behaviour_id]
    expected = [seg.behaviour_names[i] for i in seg.behaviour_id] + \
        [other.behaviour_names[i] for i in other.behaviour_id]
    assert names == expected and len(both) == 2 * M
    with pytest.raises(UserError, match="label_kind"):
        seg.concat(tabular(label_kind="none", label_probs=None))
    with pytest.raises(UserError, match="T = 5 vs 4"):
        SegmentSet.concatenate([seg, tabular(obs=seg.obs[:, :4], actions=seg.actions[:, :4],
                                             label_probs=seg.label_probs[:, :4], scores={})])
    with pytest.raises(UserError, match="score names"):
        seg.concat(tabular(scores={}))


def test_with_deterministic_labels():
    seg = tabular()
    det = seg.with_deterministic_labels()
    assert det.label_kind == "categorical" and det.label_probs.shape == (M, T, A)
    onehot = np.eye(A)[seg.actions]
    assert np.array_equal(det.label_probs, onehot)
    bare = tabular(label_kind="none", label_probs=None)
    with pytest.raises(UserError, match="needs n_actions"):
        bare.with_deterministic_labels()
    assert bare.with_deterministic_labels(n_actions=5).label_probs.shape == (M, T, 5)
    with pytest.raises(UserError, match="out of range"):
        bare.with_deterministic_labels(n_actions=int(seg.actions.max()))
    cont = continuous().with_deterministic_labels()
    assert cont.label_kind == "deterministic" and cont.label_mean is None
    assert cont.has_policy_labels


def test_requirements():
    bare = continuous(label_kind="none", label_mean=None, label_log_std=None)
    with pytest.raises(UserError, match="PPL needs policy labels.*with_deterministic_labels"):
        require_policy_labels(bare)
    require_policy_labels(bare.with_deterministic_labels())
    require_policy_labels(tabular())
    require_min_length(tabular(), T - 1)  # T = L + 1 is enough
    require_min_length(tabular(), 0)
    with pytest.raises(UserError, match="cannot carry an L = 5 step look-ahead"):
        require_min_length(tabular(), T)
    with pytest.raises(UserError, match="look-ahead L"):
        require_min_length(tabular(), -1)


def test_cut_segments_bounds_and_content():
    rng = np.random.default_rng(3)
    E, T_ep, L = 4, 10, 3
    obs = np.arange(E * T_ep).reshape(E, T_ep)  # state index encodes (episode, step)
    act = np.zeros((E, T_ep), int)
    reg = obs.astype(float) * 0.5
    seg = cut_segments(obs, act, L, 2000, rng, behaviour_id=np.array([0, 0, 1, 1]),
                       behaviour_names=("a", "b"), scores={"regret": reg},
                       label_kind="categorical", label_probs=np.full((E, T_ep, 2), 0.5))
    assert seg.obs.shape == (2000, L)
    ep, start = seg.obs[:, 0] // T_ep, seg.obs[:, 0] % T_ep
    assert np.all(np.diff(seg.obs, axis=1) == 1)  # contiguous windows within one episode
    assert start.min() == 0 and start.max() == T_ep - L  # every start reachable, none beyond
    assert np.array_equal(seg.behaviour_id, (ep >= 2).astype(int))
    assert np.array_equal(seg.scores["regret"], seg.obs * 0.5)
    assert np.all(np.bincount(ep, minlength=E) > 400)
    assert len(cut_segments(obs, act, T_ep, 3, rng)) == 3
    with pytest.raises(UserError, match="exceeds the episode length 10"):
        cut_segments(obs, act, T_ep + 1, 3, rng)
    with pytest.raises(UserError, match="episode actions has shape"):
        cut_segments(obs, act[:, :5], 2, 3, rng)
    with pytest.raises(UserError, match="length must be an integer >= 1"):
        cut_segments(obs, act, 0, 3, rng)
    with pytest.raises(UserError, match="rng"):
        cut_segments(obs, act, 2, 3, 0)


# ------------------------------------------------------------------ labels and pairs


def test_preference_set_validation():
    PreferenceSet([0, 1], [1, 2], [1.0, 0.25])
    for args, msg in [(([0], [0], [1.0]), "with itself"),
                      (([0], [1], [1.5]), r"in \[0, 1\]"),
                      (([0], [1], [np.nan]), "NaN"),
                      (([0, 1], [1], [1.0, 0.0]), "disagree"),
                      (([0.0], [1.0], [1.0]), "integer"),
                      (([], [], []), "at least one")]:
        with pytest.raises(UserError, match=msg):
            PreferenceSet(*args)
    with pytest.raises(UserError, match="out of range for 3 segments"):
        PreferenceSet([0], [3], [1.0]).check_indices(3)


def test_segment_scores_and_conventions():
    seg = tabular()
    assert np.allclose(segment_scores(seg, "regret", -1.0), -seg.scores["regret"].sum(1))
    assert np.allclose(Labeler("regret").segment_scores(seg), -seg.scores["regret"].sum(1))
    assert np.allclose(Labeler("partial-return").segment_scores(seg), seg.scores["reward"].sum(1))
    assert np.allclose(Labeler("optimal-advantage").segment_scores(seg),
                       seg.scores["advantage"].sum(1))
    with pytest.raises(UserError, match="no per-step score 'q'"):
        segment_scores(seg, "q")
    with pytest.raises(UserError, match="unknown scorer"):
        Labeler("return")
    with pytest.raises(UserError, match="temperature"):
        Labeler(kind="bt-soft", temperature=0.0)


def test_deterministic_labels_with_ties():
    y = label_pairs([1.0, 0.0, 2.0, -1.0], [0.0, 1.0, 2.0, -1.0])
    assert np.array_equal(y, [1.0, 0.0, 0.5, 0.5])
    with pytest.raises(UserError, match="unknown label rule"):
        label_pairs([1.0], [0.0], kind="soft")
    with pytest.raises(UserError, match="equal length"):
        label_pairs([1.0], [0.0, 1.0])


def test_bradley_terry_soft_and_sampled():
    s1, s2 = np.array([0.0, 1.0, -2.0, 3.0]), np.array([0.0, 0.0, 1.0, 3.5])
    p = label_pairs(s1, s2, "bt-soft", temperature=0.5)
    assert np.allclose(p, 1 / (1 + np.exp(-(s1 - s2) / 0.5)))
    assert p[0] == 0.5
    with pytest.raises(UserError, match="rng"):
        label_pairs(s1, s2, "bt-sample")
    n = 40_000
    a, b = np.full(n, 0.7), np.zeros(n)
    draws = label_pairs(a, b, "bt-sample", rng=np.random.default_rng(5))
    assert set(np.unique(draws)) <= {0.0, 1.0}
    assert abs(draws.mean() - expit(0.7)) < 4 * np.sqrt(0.25 / n)


def test_preferred_first_ordering():
    scores = np.array([0.0, 3.0, 1.0, 1.0])
    first, second = np.array([0, 1, 2, 0]), np.array([1, 0, 3, 2])
    hard = label_index_pairs(scores, first, second, Labeler(kind="deterministic"))
    assert np.array_equal(hard.first, [1, 1, 2, 2]) and np.array_equal(hard.second, [0, 0, 3, 0])
    assert np.array_equal(hard.label, [1.0, 1.0, 0.5, 1.0])
    assert np.all(scores[hard.first] >= scores[hard.second])
    drawn = label_index_pairs(scores, first, second, Labeler(), order="as-drawn")
    assert np.array_equal(drawn.first, first) and np.array_equal(drawn.label, [0, 1, 0.5, 0])
    soft = label_index_pairs(scores, first, second, Labeler(kind="bt-soft"))
    assert np.all(soft.label >= 0.5)
    assert np.array_equal(soft.label, expit(scores[soft.first] - scores[soft.second]))
    with pytest.raises(UserError, match="unknown order"):
        label_index_pairs(scores, first, second, Labeler(), order="sorted")
    with pytest.raises(UserError, match="out of range for 4"):
        label_index_pairs(scores, [0], [4], Labeler())


def test_dense_pairs_uniform_and_never_self():
    seg = tabular()
    dense = DensePairs(seg, Labeler("regret"), order="as-drawn")
    rng = np.random.default_rng(7)
    n = 60_000
    i, j = dense.draw(rng, n)
    assert np.all(i != j) and i.min() >= 0 and max(i.max(), j.max()) < M
    counts = np.zeros((M, M))
    np.add.at(counts, (i, j), 1)
    off = counts[~np.eye(M, dtype=bool)]
    expected = n / (M * (M - 1))
    assert np.all(np.abs(off - expected) < 5 * np.sqrt(expected))
    batch = dense.sample(rng, 500)
    assert len(batch) == 500 and np.all(batch.first != batch.second)
    score = -seg.scores["regret"].sum(1)
    expect = np.where(score[batch.first] > score[batch.second], 1.0, 0.0)
    assert np.array_equal(batch.label, expect)
    pf = DensePairs(seg).sample(rng, 500)  # preferred-first by default
    assert np.all(pf.label == 1.0) and np.all(score[pf.first] > score[pf.second])
    allp = dense.all_pairs()
    assert len(allp) == dense.n_pairs == M * (M - 1) // 2
    assert set(zip(allp.first.tolist(), allp.second.tolist(), strict=True)) == set(
        itertools.combinations(range(M), 2))
    with pytest.raises(UserError, match="max_pairs"):
        dense.all_pairs(max_pairs=3)
    with pytest.raises(UserError, match="at least 2 segments"):
        DensePairs(seg.subset([0]))
    with pytest.raises(UserError, match="batch must be"):
        dense.sample(rng, 0)


def test_sparse_pairs_perfect_matching():
    rng = np.random.default_rng(11)
    first, second = sparse_pairs(10, rng)
    assert first.shape == second.shape == (5,)
    assert sorted(np.concatenate([first, second]).tolist()) == list(range(10))
    a, _ = sparse_pairs(10, np.random.default_rng(12))
    assert not np.array_equal(a, first)  # random, not a fixed pairing
    with pytest.raises(UserError, match="even number of segments, got M = 7"):
        sparse_pairs(7, rng)
    seg = tabular()
    f, s = sparse_pairs(len(seg), rng)
    prefs = label_index_pairs(Labeler().segment_scores(seg), f, s, Labeler())
    assert sorted(np.concatenate([prefs.first, prefs.second]).tolist()) == list(range(M))


# ------------------------------------------------------------------ file format


@pytest.mark.parametrize("make", [tabular, continuous])
def test_round_trip_exact(tmp_path, make):
    seg = make()
    rng = np.random.default_rng(2)
    pairs = DensePairs(seg, Labeler(kind="bt-soft")).sample(rng, 9)
    meta = {"generator": make.__name__, "seed": 2, "labeler": Labeler().to_meta(),
            "alpha": 0.1, "names": ["x", "y"]}
    path = tmp_path / "d.npz"
    save_dataset(path, seg, pairs, meta)
    seg2, pairs2, meta2 = load_dataset(path)
    assert_same(seg, seg2)
    assert np.array_equal(pairs.first, pairs2.first)
    assert np.array_equal(pairs.second, pairs2.second)
    assert np.array_equal(pairs.label, pairs2.label)
    assert meta2 == meta
    save_dataset(path, seg)  # no pairs, no meta; overwrites atomically
    seg3, none, meta3 = load_dataset(path)
    assert none is None and meta3 == {}
    assert_same(seg, seg3)
    det = continuous().with_deterministic_labels()
    save_dataset(path, det)
    assert load_dataset(path)[0].label_kind == "deterministic"


def _npz(path, **arrays):
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path.write_bytes(buf.getvalue())


def _arrays(seg: SegmentSet, **kw) -> dict:
    d = {"format": np.array("distalign-preference"), "version": np.array(1),
         "obs": seg.obs, "actions": seg.actions, "label_kind": np.array(seg.label_kind),
         "label_probs": seg.label_probs, "behaviour_id": seg.behaviour_id,
         "behaviour_names": np.array(seg.behaviour_names), "meta_json": np.array("{}"),
         "score__regret": seg.scores["regret"]}
    d.update(kw)
    return {k: v for k, v in d.items() if v is not None}


def test_corrupt_files_refused(tmp_path):
    seg = tabular()
    path = tmp_path / "d.npz"
    save_dataset(path, seg)
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(UserError, match="cannot read dataset"):
        load_dataset(path)
    with pytest.raises(UserError, match="cannot read dataset"):
        load_dataset(tmp_path / "missing.npz")
    obj = np.empty(M, dtype=object)
    obj[:] = [{"evil": i} for i in range(M)]
    _npz(path, **_arrays(seg, behaviour_id=obj))
    with pytest.raises(UserError, match="cannot read dataset.*allow_pickle"):
        load_dataset(path)
    np.save(tmp_path / "x.npy", seg.obs)
    with pytest.raises(UserError, match="not an .npz archive"):
        load_dataset(tmp_path / "x.npy")
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("readme.txt", "hi")
    with pytest.raises(UserError, match="missing key 'format'"):
        load_dataset(path)


@pytest.mark.parametrize("kw, msg", [
    (dict(format=np.array("other")), "format is 'other'"),
    (dict(version=np.array(2)), "version"),
    (dict(obs=None), "missing key 'obs'"),
    (dict(extra=np.zeros(3)), "unknown keys \\['extra'\\]"),
    (dict(obs=np.zeros((M, T), np.int32)), "obs has dtype int32"),
    (dict(actions=np.zeros((M, T + 1), np.int64)), "obs and actions disagree"),
    (dict(score__regret=np.zeros((M - 1, T))), "scores\\['regret'\\] has shape"),
    (dict(label_probs=np.full((M, T, A), 0.5)), "sum to 1"),
    (dict(meta_json=np.array("[1, 2]")), "JSON object"),
    (dict(meta_json=np.array("{oops")), "not valid JSON"),
    (dict(pair_first=np.array([0]), pair_second=np.array([1])), "must come together"),
    (dict(pair_first=np.array([0]), pair_second=np.array([M]), pair_label=np.array([1.0])),
     f"out of range for {M} segments"),
    (dict(pair_first=np.array([0]), pair_second=np.array([1]), pair_label=np.array([2.0])),
     r"in \[0, 1\]"),
])
def test_invalid_contents_refused(tmp_path, kw, msg):
    path = tmp_path / "d.npz"
    _npz(path, **_arrays(tabular(), **kw))
    with pytest.raises(UserError, match=f"invalid dataset .*{msg}"):
        load_dataset(path)


def test_save_refuses_bad_inputs(tmp_path):
    seg = tabular()
    with pytest.raises(UserError, match="out of range"):
        save_dataset(tmp_path / "d.npz", seg, PreferenceSet([0], [M], [1.0]))
    with pytest.raises(UserError, match="plain JSON"):
        save_dataset(tmp_path / "d.npz", seg, meta={"x": np.float32(1.0)})
    assert not (tmp_path / "d.npz").exists()
