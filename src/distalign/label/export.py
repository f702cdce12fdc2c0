"""Answers -> a preference dataset in the npz format of :mod:`distalign.preference.data`.

The exported file is an ordinary dataset: the query folder's segments (observations, actions,
per-step policy labels, behaviour ids, oracle scores), restricted to the segments some
exported pair uses and renumbered, plus ``pair_first`` / ``pair_second`` / ``pair_label``
with P(first preferred) from the votes. ``load_dataset`` and every preference method read it
unchanged. Aggregations:

* ``majority`` -- one pair per query: the most frequent vote among first / second / equal
  (label 1, 0 or 1/2); a tie for the top is 1/2;
* ``soft`` -- one pair per query with the vote share as the label, (n_first + n_equal / 2) /
  n: the empirical P(first preferred), the quantity the Bradley-Terry models of §5.1.1 and
  §5.2.2 put a likelihood on;
* ``per-annotator`` -- one pair per vote (a query answered by three annotators gives three
  pairs), so a learner sees each annotator's own labels.

"Can't tell" answers are no preference and are left out. Pairs are stored preferred-first
(label >= 1/2, the convention of :func:`~distalign.preference.data.label_index_pairs`), since
CPL(lambda) and PPL with lambda != 1 read ``first`` as zeta+ (Eq. 5.1). Annotators whose gold
accuracy is below ``min_gold_accuracy`` (or who answered no gold query, when one is set) are
dropped before aggregating.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from distalign.errors import require
from distalign.label.queries import load_queries
from distalign.label.stats import CATEGORIES, VALUE, summary, vote

AGGREGATIONS = ("majority", "soft", "per-annotator")


def majority_label(counts: list[int]) -> float:
    """P(first preferred) of the plurality vote among (first, second, equal); ties: 1/2."""
    top = max(counts)
    winners = [c for c, n in zip(CATEGORIES, counts, strict=True) if n == top]
    return VALUE[winners[0]] if len(winners) == 1 else 0.5


def soft_label(counts: list[int]) -> float:
    """The vote share (n_first + n_equal / 2) / n (§5.1.1's empirical preference)."""
    n = sum(counts)
    return (counts[0] + 0.5 * counts[2]) / n


def export_dataset(db: str, queries: Path | str, out: Path | str,
                   aggregate: str = "majority", min_gold_accuracy: float | None = None,
                   include_gold: bool = True, roles: tuple[str, ...] = ("human", "teacher"),
                   ) -> dict:
    """Write ``out`` (one ``.npz``) from the answers in ``db`` to the folder ``queries``;
    returns a summary (pairs, votes, annotators kept)."""
    from distalign.label.store import Store
    from distalign.preference.data import PreferenceSet, save_dataset

    require(aggregate in AGGREGATIONS, f"--aggregate must be one of "
                                       f"{', '.join(AGGREGATIONS)}, got {aggregate!r}")
    require(min_gold_accuracy is None or 0 <= min_gold_accuracy <= 1,
            f"--min-gold-accuracy must be in [0, 1], got {min_gold_accuracy}")
    qset = load_queries(queries)
    store = Store(db, create=False)
    try:
        bound = store.query_set()
        require(bound == qset.digest,
                f"{db} holds no answers to {queries}" if bound is None else
                f"{db} holds answers to another query folder (query set {bound[:12]}, "
                f"{queries} is {qset.digest[:12]})")
        answers = [a for a in store.answers() if a["role"] in roles]
    finally:
        store.close()
    by_id = qset.by_id
    answers = [a for a in answers if a["query_id"] in by_id]
    stats = summary(answers, by_id)
    kept_annotators = sorted(stats["annotators"])
    if min_gold_accuracy is not None:
        kept_annotators = [n for n, s in stats["annotators"].items()
                           if s["gold_accuracy"] is not None
                           and s["gold_accuracy"] >= min_gold_accuracy]
    keep = set(kept_annotators)
    votes: dict[str, list[tuple[str, str]]] = defaultdict(list)
    cant_tell = 0
    for a in answers:
        if a["annotator"] not in keep:
            continue
        v = vote(a["answer"], a["swapped"])
        if v is None:
            cant_tell += 1
            continue
        if include_gold or not by_id[a["query_id"]].gold:
            votes[a["query_id"]].append((a["annotator"], v))
    first, second, label, counts_out = [], [], [], []
    for q in qset.queries:  # folder order: the export is deterministic
        vs = votes.get(q.id)
        if not vs:
            continue
        counts = [sum(1 for _, v in vs if v == c) for c in CATEGORIES]
        if aggregate == "per-annotator":
            ys = [VALUE[v] for _, v in vs]
        else:
            ys = [majority_label(counts) if aggregate == "majority" else soft_label(counts)]
        for y in ys:
            first.append(q.first)
            second.append(q.second)
            label.append(y)
        counts_out.append([q.id, *counts])
    require(len(label) >= 1, f"no usable answers in {db} (annotators kept: "
                             f"{', '.join(kept_annotators) or 'none'}; can't-tell answers: "
                             f"{cant_tell})")
    first_a, second_a, y = np.array(first), np.array(second), np.array(label, np.float64)
    swap = y < 0.5
    first_a, second_a = np.where(swap, second_a, first_a), np.where(swap, first_a, second_a)
    y = np.where(swap, 1.0 - y, y)
    segs = qset.segments()
    used = np.unique(np.concatenate([first_a, second_a]))
    remap = np.full(len(segs), -1, np.int64)
    remap[used] = np.arange(len(used))
    pairs = PreferenceSet(remap[first_a], remap[second_a], y)
    meta = {"label_export": {
        "aggregate": aggregate, "query_set": qset.digest, "source": qset.source,
        "queries_folder": str(Path(queries)), "annotators": kept_annotators,
        "min_gold_accuracy": min_gold_accuracy, "include_gold": include_gold,
        "answers": len(answers), "cant_tell": cant_tell,
        "votes": int(sum(len(v) for v in votes.values())),
        "segment_index_in_folder": used.tolist(),
        "vote_counts": {"columns": ["query", *CATEGORIES], "rows": counts_out}},
        "queries_meta": qset.meta}
    save_dataset(Path(out), segs.subset(used), pairs, meta=meta)
    return {"pairs": len(pairs), "segments": int(len(used)), "queries": len(counts_out),
            "votes": meta["label_export"]["votes"], "cant_tell": cant_tell,
            "annotators": kept_annotators, "out": str(out)}
