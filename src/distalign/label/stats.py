"""Annotation quality: votes, agreement (Cohen's and Fleiss' kappa), gold accuracy, timing.

Answers are stored as the annotator saw them (``left`` / ``right`` on a screen whose layout
was swapped for about half the queries); :func:`vote` maps them back to the pair's order:
``"first"``, ``"second"``, ``"equal"`` or ``None`` (can't tell, which is no preference and
counts in no statistic but the response times).
"""

from __future__ import annotations

from collections import defaultdict
from itertools import combinations

import numpy as np

CATEGORIES = ("first", "second", "equal")
VALUE = {"first": 1.0, "second": 0.0, "equal": 0.5}  # P(first preferred) of one vote


def vote(answer: str, swapped: bool) -> str | None:
    """The answer in the pair's order: ``left`` is the first segment unless swapped."""
    if answer == "equal":
        return "equal"
    if answer in ("left", "right"):
        return "first" if (answer == "left") != bool(swapped) else "second"
    return None


def cohen_kappa(a: list[str], b: list[str]) -> float:
    """Cohen's kappa of two raters on the same items: (p_o - p_e) / (1 - p_e), with p_e from
    the raters' marginals. NaN for fewer than two items or when p_e = 1 (both constant)."""
    if len(a) != len(b) or len(a) < 2:
        return float("nan")
    a_, b_ = np.array(a), np.array(b)
    po = float(np.mean(a_ == b_))
    pe = sum(float(np.mean(a_ == c)) * float(np.mean(b_ == c)) for c in CATEGORIES)
    return float("nan") if pe >= 1.0 else (po - pe) / (1.0 - pe)


def fleiss_kappa(counts: np.ndarray) -> float:
    """Fleiss' kappa for items rated by varying numbers of raters (each row: votes per
    category, at least two votes): P_i = sum_j n_ij (n_ij - 1) / (n_i (n_i - 1)), P-bar their
    mean, p_j = sum_i n_ij / sum_i n_i, P_e = sum_j p_j^2, kappa = (P-bar - P_e) / (1 - P_e).
    NaN without such items or when P_e = 1."""
    n = np.asarray(counts, dtype=np.float64)
    n = n[n.sum(1) >= 2] if n.ndim == 2 else n.reshape(0, len(CATEGORIES))
    if n.shape[0] == 0:
        return float("nan")
    ni = n.sum(1)
    P = ((n * (n - 1)).sum(1) / (ni * (ni - 1))).mean()
    p = n.sum(0) / ni.sum()
    Pe = float((p ** 2).sum())
    return float("nan") if Pe >= 1.0 else float((P - Pe) / (1.0 - Pe))


def _quantiles(x: list[float]) -> dict:
    if not x:
        return {"median": None, "p90": None}
    return {"median": float(np.median(x)), "p90": float(np.quantile(x, 0.9))}


def summary(answers: list[dict], queries: dict) -> dict:
    """Per-annotator counts, gold accuracy and response times; pairwise Cohen's kappa;
    Fleiss' kappa over queries with two or more votes; and, for every label model the
    oracle knows, how often the (non-tied) oracle agrees with the annotators' votes."""
    per: dict[str, dict] = defaultdict(lambda: {"answers": 0, "cant_tell": 0, "gold": 0,
                                                "gold_correct": 0, "times": [],
                                                "played_both": 0})
    votes: dict[str, dict[str, str]] = defaultdict(dict)  # annotator -> query -> vote
    oracle_hits: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    for a in answers:
        q = queries.get(a["query_id"])
        p = per[a["annotator"]]
        p["answers"] += 1
        p["played_both"] += bool(a["played_left"] and a["played_right"])
        if a["response_ms"] is not None:
            p["times"].append(float(a["response_ms"]))
        v = vote(a["answer"], a["swapped"])
        if v is None:
            p["cant_tell"] += 1
            continue
        votes[a["annotator"]][a["query_id"]] = v
        if q is None:
            continue
        if q.gold:
            p["gold"] += 1
            p["gold_correct"] += v == q.gold_answer
        for model, o in q.oracle.items():
            if o["p_first"] != 0.5 and v != "equal":
                oracle_hits[model][0] += (v == "first") == (o["p_first"] == 1.0)
                oracle_hits[model][1] += 1
    annotators = {}
    for name, p in sorted(per.items()):
        annotators[name] = {
            "answers": p["answers"], "cant_tell": p["cant_tell"],
            "played_both": p["played_both"], "gold_answered": p["gold"],
            "gold_accuracy": p["gold_correct"] / p["gold"] if p["gold"] else None,
            "response_ms": _quantiles(p["times"])}
    pairs = {}
    for x, y in combinations(sorted(votes), 2):
        common = sorted(set(votes[x]) & set(votes[y]))
        k = cohen_kappa([votes[x][q] for q in common], [votes[y][q] for q in common])
        pairs[f"{x} / {y}"] = {"items": len(common),
                               "kappa": None if np.isnan(k) else k}
    per_query: dict[str, list[int]] = defaultdict(lambda: [0, 0, 0])
    for vs in votes.values():
        for q, v in vs.items():
            per_query[q][CATEGORIES.index(v)] += 1
    fk = fleiss_kappa(np.array(list(per_query.values())).reshape(-1, 3))
    multi = sum(1 for c in per_query.values() if sum(c) >= 2)
    return {"answers": len(answers), "queries_answered": len(per_query),
            "annotators": annotators, "cohen_kappa": pairs,
            "fleiss_kappa": {"items": multi, "kappa": None if np.isnan(fk) else fk},
            "oracle_agreement": {m: {"votes": n, "agreement": h / n if n else None}
                                 for m, (h, n) in oracle_hits.items()}}
