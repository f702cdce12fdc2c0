"""Export: answers -> the npz dataset format, read by the existing loader and learners."""

from __future__ import annotations

import numpy as np
import pytest

from distalign.errors import UserError

from .conftest import answer_as_oracle, need_extra, ppl_return

need_extra()

from distalign.label.export import export_dataset, majority_label, soft_label  # noqa: E402
from distalign.label.queries import load_queries  # noqa: E402
from distalign.label.store import Store, swapped_for  # noqa: E402
from distalign.preference.data import load_dataset, segment_scores  # noqa: E402


@pytest.fixture(scope="module")
def oracle_db(qdir, tmp_path_factory):
    """Every query answered by the regret oracle (the HTTP path is tested in test_server)."""
    db = tmp_path_factory.mktemp("exp") / "l.sqlite"
    store = Store(db)
    qset = load_queries(qdir)
    store.bind_queries(qset.digest, qset.queries)
    answer_as_oracle(store, qset, "oracle")
    store.close()
    return db


def test_majority_export_is_a_dataset_with_the_oracle_preferences(oracle_db, qdir, tmp_path):
    qset = load_queries(qdir)
    out = tmp_path / "bp.npz"
    r = export_dataset(str(oracle_db), qdir, out)
    segs, pairs, meta = load_dataset(out)
    assert r["pairs"] == len(pairs) == 60 and len(segs) == 120
    assert pairs.is_hard and np.all(pairs.label >= 0.5)  # preferred-first
    regret = segment_scores(segs, "regret", -1.0)
    strict = pairs.label == 1.0
    assert np.all(regret[pairs.first[strict]] > regret[pairs.second[strict]])
    # the policy labels are the folder's, segment for segment
    folder = qset.segments()
    idx = np.array(meta["label_export"]["segment_index_in_folder"])
    np.testing.assert_array_equal(segs.label_probs, folder.label_probs[idx])
    np.testing.assert_array_equal(segs.obs, folder.obs[idx])
    assert meta["label_export"]["annotators"] == ["oracle"]


def test_ppl_learns_from_the_export_and_unlearns_from_reversed_labels(oracle_db, qdir,
                                                                     tmp_path):
    out = tmp_path / "bp.npz"
    export_dataset(str(oracle_db), qdir, out)
    right, reversed_ = ppl_return(out, steps=80), ppl_return(out, steps=80, flip=True)
    assert right > 0.3 and right > reversed_ + 0.3, (right, reversed_)


def _vote_for(store, annotator, qid, first_wins: bool | None, cid):
    """Record an annotator's vote in the pair's order, whatever their screen layout."""
    if first_wins is None:
        ans = "equal"
    else:
        ans = "left" if first_wins != swapped_for(annotator.id, qid) else "right"
    store.record_answer(annotator.id, qid, ans, cid)


def test_majority_soft_and_per_annotator_labels(qdir, tmp_path):
    qset = load_queries(qdir)
    store = Store(tmp_path / "l.sqlite")
    store.bind_queries(qset.digest, qset.queries)
    anns = [store.annotator_by_token(store.add_annotator(f"a{k}")) for k in range(3)]
    q1, q2, q3 = qset.queries[0].id, qset.queries[1].id, qset.queries[2].id
    # q1: first, first, second; q2: first, second, equal; q3: second, can't tell
    for a, v in zip(anns, (True, True, False), strict=True):
        _vote_for(store, a, q1, v, f"q1-{a.id}-xxxx")
    for a, v in zip(anns, (True, False, None), strict=True):
        _vote_for(store, a, q2, v, f"q2-{a.id}-xxxx")
    _vote_for(store, anns[0], q3, False, "q3-x-xxxxx")
    store.record_answer(anns[1].id, q3, "cant_tell", "q3-y-yyyyy")
    store.close()
    db = str(tmp_path / "l.sqlite")
    got = {}
    for agg in ("majority", "soft", "per-annotator"):
        out = tmp_path / f"{agg}.npz"
        r = export_dataset(db, qdir, out, aggregate=agg)
        assert r["cant_tell"] == 1
        segs, pairs, meta = load_dataset(out)
        idx = np.array(meta["label_export"]["segment_index_in_folder"])
        got[agg] = sorted(zip(idx[pairs.first].tolist(), idx[pairs.second].tolist(),
                              pairs.label.tolist(), strict=True))
    Q = {q.id: q for q in qset.queries}

    def pair(qid, y):  # (first, second, y) stored preferred-first
        q = Q[qid]
        return (q.first, q.second, y) if y >= 0.5 else (q.second, q.first, 1 - y)

    assert got["majority"] == sorted([pair(q1, 1.0), pair(q2, 0.5), pair(q3, 0.0)])
    assert got["soft"] == sorted([pair(q1, 2 / 3), pair(q2, 0.5), pair(q3, 0.0)])
    assert got["per-annotator"] == sorted(
        [pair(q1, 1.0), pair(q1, 1.0), pair(q1, 0.0), pair(q2, 1.0), pair(q2, 0.0),
         pair(q2, 0.5), pair(q3, 0.0)])
    assert majority_label([1, 1, 1]) == 0.5 and soft_label([0, 0, 4]) == 0.5


def test_annotators_below_the_gold_accuracy_are_dropped(qdir, tmp_path):
    db = tmp_path / "l.sqlite"
    store = Store(db)
    qset = load_queries(qdir)
    store.bind_queries(qset.digest, qset.queries)
    answer_as_oracle(store, qset, "good")
    answer_as_oracle(store, qset, "bad", flip=True)
    store.close()
    r = export_dataset(str(db), qdir, tmp_path / "g.npz", aggregate="per-annotator",
                       min_gold_accuracy=1.0)
    assert r["annotators"] == ["good"] and r["pairs"] == 60
    r = export_dataset(str(db), qdir, tmp_path / "a.npz", aggregate="per-annotator")
    assert r["pairs"] == 120
    r = export_dataset(str(db), qdir, tmp_path / "n.npz", include_gold=False)
    assert r["pairs"] == 60 - 6


def test_export_refuses_another_folders_database(qdir, tmp_path):
    store = Store(tmp_path / "l.sqlite")
    store.bind_queries("f" * 64, [])
    store.close()
    with pytest.raises(UserError, match="another query folder"):
        export_dataset(str(tmp_path / "l.sqlite"), qdir, tmp_path / "x.npz")
    with pytest.raises(UserError, match="does not exist"):
        export_dataset(str(tmp_path / "none.sqlite"), qdir, tmp_path / "x.npz")
    with pytest.raises(UserError, match="aggregate"):
        export_dataset(str(tmp_path / "l.sqlite"), qdir, tmp_path / "x.npz", "mean")
