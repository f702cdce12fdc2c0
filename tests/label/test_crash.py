"""An acknowledged answer is never lost: kill -9 the server at random moments under load."""

from __future__ import annotations

import random
import threading
import time

from .conftest import ServerProcess, need_extra

need_extra()

from distalign.label.client import run_teacher  # noqa: E402
from distalign.label.store import Store  # noqa: E402

ANNOTATORS = 4
KILLS = 3
EACH = 25


def test_sigkill_under_load_loses_no_acknowledged_answer(qdir, tmp_path):
    db = tmp_path / "l.sqlite"
    store = Store(db)
    tokens = {f"t{k}": store.add_annotator(f"t{k}", "teacher") for k in range(ANNOTATORS)}
    store.close()
    server = ServerProcess(qdir, db).start()
    results: dict[str, dict] = {}
    errors: list[BaseException] = []

    def annotate(name: str, token: str) -> None:
        try:
            results[name] = run_teacher(server.url, token, max_answers=EACH, retry_for=60.0)
        except BaseException as e:  # surfaced below
            errors.append(e)

    threads = [threading.Thread(target=annotate, args=kv) for kv in tokens.items()]
    for t in threads:
        t.start()
    rng = random.Random(20)
    seen_at_kill = []
    try:
        for _ in range(KILLS):
            time.sleep(rng.uniform(0.2, 1.0))
            server.kill()
            seen_at_kill.append(sum(len(r["acked"]) for r in results.values()))
            time.sleep(rng.uniform(0.0, 0.3))
            server.start()
        for t in threads:
            t.join(120)
    finally:
        server.stop()
    assert not errors, errors
    acked = {(name, qid, cid) for name, r in results.items() for qid, cid in r["acked"]}
    store = Store(db)
    rows = store.answers()
    stored = {(r["annotator"], r["query_id"], r["client_id"]) for r in rows}
    lost = acked - stored
    retried = sum(r["retried"] for r in results.values())
    print(f"\ncrash test: {KILLS} SIGKILLs, {len(acked)} acknowledged answers, "
          f"{len(lost)} lost, {len(rows)} stored, {retried} found stored on retry")
    assert not lost
    assert stored == acked and len(rows) == len(stored)  # nothing lost, nothing extra
    assert len(acked) == ANNOTATORS * EACH  # every annotator finished after the restarts
    assert len({(r["annotator"], r["query_id"]) for r in rows}) == len(rows)
