"""Bounded load: 20 concurrent annotators on loopback, 500 answers, none lost or doubled.
(The 10,000-answer version is benchmarks/bench_label_load.py.)"""

from __future__ import annotations

import threading
import time

import numpy as np

from .conftest import ServerProcess, need_extra

need_extra()

from distalign.label.client import run_teacher  # noqa: E402
from distalign.label.store import Store  # noqa: E402

ANNOTATORS, EACH = 20, 25


def test_twenty_concurrent_annotators_lose_and_double_nothing(qdir, tmp_path):
    db = tmp_path / "l.sqlite"
    store = Store(db)
    tokens = {f"a{k:02d}": store.add_annotator(f"a{k:02d}", "teacher")
              for k in range(ANNOTATORS)}
    store.close()
    server = ServerProcess(qdir, db).start()
    results: dict[str, dict] = {}
    barrier = threading.Barrier(ANNOTATORS + 1)

    def annotate(name: str, token: str) -> None:
        barrier.wait()
        results[name] = run_teacher(server.url, token, max_answers=EACH)

    threads = [threading.Thread(target=annotate, args=kv) for kv in tokens.items()]
    try:
        for t in threads:
            t.start()
        barrier.wait()
        t0 = time.perf_counter()
        for t in threads:
            t.join(300)
        wall = time.perf_counter() - t0
    finally:
        server.stop()
    lat = np.concatenate([r["latency"] for r in results.values()])
    n = ANNOTATORS * EACH
    print(f"\nload test: {n} answers from {ANNOTATORS} annotators in {wall:.1f} s = "
          f"{n / wall:.0f} answers/s; answer latency p50 {1e3 * np.median(lat):.1f} ms, "
          f"p99 {1e3 * np.quantile(lat, 0.99):.1f} ms")
    acked = {(name, qid, cid) for name, r in results.items() for qid, cid in r["acked"]}
    rows = Store(db).answers()
    assert len(acked) == n and len(lat) == n
    assert {(r["annotator"], r["query_id"], r["client_id"]) for r in rows} == acked
    assert len(rows) == n
    assert len({(r["annotator"], r["query_id"]) for r in rows}) == n  # no query twice
