"""The labelling API: the annotation path, and each safety rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from distalign.errors import UserError

from .conftest import ThreadServer, answer_as_oracle, local_client, need_extra

need_extra()

from distalign.label.client import run_teacher  # noqa: E402
from distalign.label.queries import load_queries  # noqa: E402
from distalign.label.server import create_app, serve  # noqa: E402
from distalign.label.stats import cohen_kappa, fleiss_kappa, vote  # noqa: E402
from distalign.label.store import Store  # noqa: E402


@pytest.fixture
def app_store(tmp_path, qdir):
    store = Store(tmp_path / "l.sqlite")
    return create_app(store, load_queries(qdir)), store


def _session(c):
    s = c.get("/api/session").json()
    return s, {"X-CSRF-Token": s["csrf"]}


def _answer(c, h, qid, answer="left", cid="client-000001", **kw):
    return c.post("/api/answer", json={"query_id": qid, "answer": answer, "client_id": cid,
                                       **kw}, headers=h)


def test_an_annotator_answers_after_consent_and_progress_counts(app_store):
    app, store = app_store
    c = local_client(app)
    s, h = _session(c)
    assert s["consent_required"] and s["progress"] == {"answered": 0, "total": 60}
    assert c.get("/api/next").status_code == 403  # consent first
    assert c.post("/api/consent", json={}, headers=h).json() == {"ok": True}
    q = c.get("/api/next").json()
    assert q["left"]["frames"] == 6 and "oracle" not in q  # a human never sees the oracle
    assert c.get(q["left"]["url"]).headers["content-type"] == "image/png"
    r = _answer(c, h, q["query_id"], "left", shown_at=1.7e12, response_ms=1234.0,
                played_left=True, played_right=False)
    assert r.status_code == 200 and r.json()["duplicate"] is False
    assert _answer(c, h, q["query_id"], "left").json()["duplicate"] is True  # a retry
    assert c.get("/api/next").json()["progress"]["answered"] == 1
    row = store.answers()[0]
    assert (row["response_ms"], row["played_left"], row["played_right"]) == (1234.0, True,
                                                                            False)
    # the left clip is the pair's first segment unless this annotator's layout is swapped
    assert vote("left", row["swapped"]) == ("second" if row["swapped"] else "first")


def test_the_layout_is_swapped_for_about_half_the_queries_and_mapped_back(app_store, qdir):
    app, store = app_store
    qset = load_queries(qdir)
    segs = {f"/{m['file']}": i for i, m in enumerate(qset.media)}
    c = local_client(app)
    _, h = _session(c)
    c.post("/api/consent", json={}, headers=h)
    swaps = 0
    for k in range(20):
        q = c.get("/api/next").json()
        pair = qset.by_id[q["query_id"]]
        left = segs[q["left"]["url"]]
        swapped = left == pair.second
        swaps += swapped
        _answer(c, h, q["query_id"], "left", cid=f"client-{k:06d}")
        row = store.answers([q["query_id"]])[0]
        assert row["swapped"] == swapped
        assert vote(row["answer"], row["swapped"]) == ("second" if swapped else "first")
    assert 3 <= swaps <= 17


def test_posts_need_the_csrf_token_and_a_same_origin(app_store):
    app, _ = app_store
    c = local_client(app)
    _, h = _session(c)
    assert c.post("/api/consent", json={}).status_code == 403
    assert c.post("/api/consent", json={}, headers={"X-CSRF-Token": "wrong"}).status_code == 403
    r = c.post("/api/consent", json={}, headers={**h, "Origin": "http://evil.example"})
    assert r.status_code == 403 and "cross-origin" in r.json()["error"]
    assert c.post("/api/consent", json={}, headers=h).status_code == 200


def test_answers_outside_the_closed_set_and_malformed_bodies_are_refused(app_store):
    app, store = app_store
    c = local_client(app)
    _, h = _session(c)
    c.post("/api/consent", json={}, headers=h)
    qid = c.get("/api/next").json()["query_id"]
    for bad in ({"answer": "maybe"}, {"answer": "LEFT"}, {"client_id": "short"},
                {"client_id": "has spaces in it"}, {"response_ms": -5},
                {"query_id": "q99999"}, {"extra": 1}):
        body = {"query_id": qid, "answer": "left", "client_id": "client-000001", **bad}
        r = c.post("/api/answer", json=body, headers=h)
        assert r.status_code in (404, 422), bad
        assert set(r.json()) == {"error"} and "Traceback" not in r.text
    r = c.post("/api/answer", content=b"{not json", headers={**h, "Content-Type":
                                                              "application/json"})
    assert r.status_code == 422 and "error" in r.json()
    assert store.count_answers() == 0


def test_clip_paths_cannot_leave_the_media_folder(app_store, qdir, tmp_path):
    app, _ = app_store
    c = local_client(app)
    assert c.get("/media/seg_00000.png").status_code == 200
    (qdir / "secret.png").write_bytes(b"\x89PNG secret")
    outside = tmp_path / "outside.png"
    outside.write_bytes(b"\x89PNG outside")
    link = qdir / "media" / "link.png"
    link.symlink_to(outside)
    try:
        for path in ("/media/../secret.png", "/media/%2e%2e/secret.png",
                     "/media/..%2fsecret.png", "/media/%2e%2e%2fqueries.json",
                     "/media//etc/passwd", "/media/link.png", "/media/seg_00000.png%00",
                     "/media/..\\secret.png", "/static/../server.py"):
            r = c.get(path)
            assert r.status_code == 404, path
            assert b"secret" not in r.content and b"outside" not in r.content
    finally:
        link.unlink()
        (qdir / "secret.png").unlink()


def test_request_bodies_are_capped(app_store):
    app, _ = app_store
    c = local_client(app)
    _, h = _session(c)
    big = b'{"x": "' + b"a" * 100_000 + b'"}'
    r = c.post("/api/consent", content=big, headers={**h, "Content-Type": "application/json"})
    assert r.status_code == 413 and "over" in r.json()["error"]

    def chunks():
        for _ in range(100):
            yield b"a" * 1000

    r = c.post("/api/answer", content=chunks(), headers={**h, "Content-Type":
                                                          "application/json"})
    assert r.status_code == 413


def test_errors_are_json_without_tracebacks(app_store, monkeypatch):
    app, store = app_store
    c = local_client(app, raise_server_exceptions=False)
    assert c.get("/api/nothing").json() == {"error": "Not Found"}

    def boom(*a, **k):
        raise RuntimeError("secret internals")

    monkeypatch.setattr(store, "answered_by", boom)
    r = c.get("/api/session")
    assert r.status_code == 500 and r.json() == {"error": "internal server error"}
    assert "secret internals" not in r.text


def test_a_tokenless_server_answers_loopback_host_names_only(app_store):
    from fastapi.testclient import TestClient

    app, _ = app_store
    r = TestClient(app, base_url="http://attacker.example:8000").get("/api/session")
    assert r.status_code == 403 and "loopback" in r.json()["error"]
    assert local_client(app).get("/api/session").status_code == 200


def test_tokens_are_required_when_asked_and_roles_are_enforced(tmp_path, qdir):
    from fastapi.testclient import TestClient

    store = Store(tmp_path / "l.sqlite")
    human = store.add_annotator("ann", "human")
    admin = store.add_annotator("boss", "admin")
    app = create_app(store, load_queries(qdir), require_tokens=True)
    c = TestClient(app, base_url="http://labels.example.org")  # any host: tokens decide
    assert c.get("/api/session").status_code == 401
    assert c.get("/media/seg_00000.png").status_code == 401
    assert c.get("/api/session", headers={"Authorization": "Bearer nope"}).status_code == 401
    auth = {"Authorization": f"Bearer {human}"}
    assert c.get("/api/session", headers=auth).json()["annotator"] == "ann"
    assert c.post("/api/consent", json={}, headers=auth).status_code == 200  # bearer: no CSRF
    assert c.get("/api/stats", headers=auth).status_code == 403
    assert c.get("/api/batches/next", headers=auth).status_code == 403
    assert c.get("/api/stats", headers={"Authorization": f"Bearer {admin}"}).status_code == 200


def test_a_public_address_without_tokens_does_not_start(tmp_path, qdir):
    db = tmp_path / "l.sqlite"
    with pytest.raises(UserError, match="needs annotator tokens"):
        serve(qdir, str(db), host="0.0.0.0", port=0)


def test_gold_queries_come_at_the_set_rate(tmp_path, qdir):
    qset = load_queries(qdir)
    store = Store(tmp_path / "l.sqlite")
    token = store.add_annotator("bot", "teacher")
    with ThreadServer(create_app(store, qset)) as url:
        run_teacher(url, token, max_answers=40)
    served = [r["query_id"] for r in store.answers()]
    gold = np.cumsum([qset.by_id[q].gold for q in served])
    for n, g in enumerate(gold, 1):
        assert abs(g - 0.1 * n) <= 1, (n, g)
    assert gold[-1] == 4


def test_answers_per_query_caps_how_often_a_query_is_served(tmp_path, qdir):
    qset = load_queries(qdir)
    store = Store(tmp_path / "l.sqlite")
    app = create_app(store, qset, answers_per_query=1)
    answer_as_oracle(store, qset, "first", limit=50)
    token = store.add_annotator("second", "teacher")
    with ThreadServer(app) as url:
        r = run_teacher(url, token)
    assert r["answers"] == 10  # only the 10 queries nobody answered yet
    assert set(store.answer_counts().values()) == {1} and store.count_answers() == 60


def test_stats_report_gold_accuracy_and_agreement(tmp_path, qdir):
    qset = load_queries(qdir)
    store = Store(tmp_path / "l.sqlite")
    app = create_app(store, qset)
    answer_as_oracle(store, qset, "oracle")
    answer_as_oracle(store, qset, "noisy", p_wrong=0.5, seed=1)
    answer_as_oracle(store, qset, "reversed", flip=True)
    c = local_client(app)
    s = c.get("/api/stats").json()
    acc = {n: a["gold_accuracy"] for n, a in s["annotators"].items()}
    assert acc["oracle"] == 1.0 and acc["reversed"] == 0.0 and 0 < acc["noisy"] < 1
    ties = sum(q.oracle["regret"]["p_first"] == 0.5 for q in qset.queries)
    kappa = {k: v["kappa"] for k, v in s["cohen_kappa"].items()}
    assert kappa["oracle / reversed"] < -0.5 and abs(kappa["noisy / oracle"]) < 0.5
    assert s["cohen_kappa"]["noisy / oracle"]["items"] == 60
    agree = s["oracle_agreement"]["regret"]
    assert agree["votes"] == 3 * (60 - ties) and 0.3 < agree["agreement"] < 0.7
    assert s["fleiss_kappa"]["items"] == 60
    assert c.get("/stats").status_code == 200


def test_kappas_follow_their_definitions():
    a = ["first", "second", "first", "equal", "second", "first"]
    assert cohen_kappa(a, a) == 1.0
    b = ["first", "first", "second", "equal", "second", "second"]
    po = np.mean(np.array(a) == np.array(b))
    pe = sum(np.mean(np.array(a) == c) * np.mean(np.array(b) == c)
             for c in ("first", "second", "equal"))
    assert cohen_kappa(a, b) == pytest.approx((po - pe) / (1 - pe))
    assert math.isnan(cohen_kappa(["first"] * 4, ["first"] * 4))
    assert fleiss_kappa(np.array([[3, 0, 0], [0, 3, 0], [0, 0, 2]])) == 1.0
    assert fleiss_kappa(np.array([[1, 1, 0], [0, 1, 1], [1, 0, 1]])) < 0
    # with two raters per item Fleiss' kappa is Scott's pi (pooled marginals)
    cats = ("first", "second", "equal")
    counts = np.array([[int(x == k) + int(y == k) for k in cats]
                       for x, y in zip(a, b, strict=True)])
    pooled = np.array([(a + b).count(k) / 12 for k in cats])
    assert fleiss_kappa(counts) == pytest.approx((po - (pooled ** 2).sum())
                                                 / (1 - (pooled ** 2).sum()))


def test_the_page_and_static_files_are_served(app_store):
    app, _ = app_store
    c = local_client(app)
    page = c.get("/")
    assert page.status_code == 200 and "Which is better?" in page.text
    assert c.get("/static/app.js").status_code == 200
    assert c.get("/static/nothere.js").status_code == 404
    assert page.headers["x-frame-options"] == "DENY"
