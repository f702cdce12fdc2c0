"""The store on PostgreSQL (any SQLAlchemy URL works): run only when
DISTALIGN_TEST_PG_URL names an empty scratch database, e.g.
postgresql+psycopg://postgres@127.0.0.1:5433/labels; its label tables are dropped after."""

from __future__ import annotations

import os

import pytest

from .conftest import answer_as_oracle, need_extra

URL = os.environ.get("DISTALIGN_TEST_PG_URL")
pytestmark = pytest.mark.skipif(not URL, reason="set DISTALIGN_TEST_PG_URL to a scratch "
                                                "PostgreSQL database to run")


def test_migrations_answers_and_export_on_postgresql(qdir, tmp_path):
    need_extra()
    pytest.importorskip("psycopg", reason="the PostgreSQL driver psycopg is not installed")
    from distalign.label.export import export_dataset
    from distalign.label.queries import load_queries
    from distalign.label.store import Conflict, Store
    from distalign.preference.data import load_dataset

    old = Store(URL, upto=1)
    try:
        assert old.version == 1
        old.close()
        store = Store(URL)
        assert store.version == 2
        qset = load_queries(qdir)
        store.bind_queries(qset.digest, qset.queries)
        a = answer_as_oracle(store, qset, "oracle")
        assert store.record_answer(a.id, qset.queries[0].id, "left",
                                   f"oracle-{qset.queries[0].id}")[1] is True
        with pytest.raises(Conflict):
            store.record_answer(a.id, qset.queries[0].id, "left", "another-id")
        r = export_dataset(URL, qdir, tmp_path / "pg.npz")
        assert r["pairs"] == len(load_dataset(tmp_path / "pg.npz")[1]) == 60
    finally:
        s = Store(URL)
        s.t["meta"].metadata.drop_all(s.engine)
        s.close()
