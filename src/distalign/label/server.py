"""The labelling server: one page, a small JSON API, FastAPI + uvicorn, loopback by default.

API (every response is JSON except the page, its static files and the clips; every error is
``{"error": "..."}`` with a 4xx/5xx status and never a traceback):

=================================  =========================================================
``GET /``, ``GET /stats``          the labelling page, the statistics page
``GET /api/session``               who you are, the instruction and consent texts, progress,
                                   and the CSRF token (also set as a cookie)
``POST /api/consent``              record consent (the page asks once per annotator)
``GET /api/next``                  the next query (clips, frame layout, progress) or
                                   ``{"done": true}``
``POST /api/answer``               one answer; acknowledged only once committed
``GET /media/<file>``              a clip, only from the query folder's ``media/``
``GET /api/stats``                 :func:`distalign.label.stats.summary`
``POST /api/batches``              a learner posts online queries (admin, or a loopback
                                   server without tokens)
``GET /api/batches/next``          a scripted teacher takes the oldest open batch
``POST /api/batches/<id>/state``   the teacher's random state after answering (simulation)
``GET /api/batches/<id>``          the learner polls a batch's answers
=================================  =========================================================

Safety: a server on a non-loopback address requires per-annotator tokens (``Authorization:
Bearer``; the page takes ``?token=`` once and keeps it in the tab's session storage) and
refuses to start if there are none. Without tokens only loopback Host headers are accepted
(DNS rebinding cannot turn a web page into a local annotator). POSTs without a bearer token
need the double-submit CSRF token (cookie and ``X-CSRF-Token`` header); a cross-site form or
script can send neither. Answers are checked against the closed set (``left``, ``right``,
``equal``, ``cant_tell``), bodies are capped (``max_body`` bytes), clip paths are resolved
and must stay inside ``media/``.
"""


import ipaddress
import json
import logging
import secrets
import sys
import time
from pathlib import Path
from typing import Annotated, Any, Literal

from distalign.errors import UserError
from distalign.label.queries import DEFAULT_CONSENT, QuerySet
from distalign.label.store import ANSWERS, Annotator, Conflict, Store, swapped_for

STATIC = Path(__file__).with_name("static")
CSRF_COOKIE = "distalign_csrf"
MAX_BODY = 64 * 1024  # an answer is ~300 bytes; online batches carry per-step terms
_log = logging.getLogger("distalign.label")


def is_loopback(host: str) -> bool:
    if host in ("localhost", "localhost.localdomain"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class BodyLimit:
    """ASGI middleware: 413 for a body over ``limit`` bytes, by Content-Length up front, or
    for a chunked body by reading it (at most ``limit`` + one chunk) before the app runs and
    replaying it. Bodies here are small, so buffering costs nothing."""

    def __init__(self, app, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        too_big = {"error": f"request body over {self.limit} bytes"}
        length = dict(scope.get("headers") or []).get(b"content-length")
        if length is not None:
            try:
                if int(length) > self.limit:
                    return await _send_json(send, 413, too_big)
            except ValueError:
                return await _send_json(send, 400, {"error": "bad Content-Length"})
            return await self.app(scope, receive, send)
        if scope.get("method") in ("GET", "HEAD", "OPTIONS"):
            return await self.app(scope, receive, send)
        parts, seen = [], 0
        while True:
            msg = await receive()
            if msg["type"] != "http.request":
                return  # the client went away
            parts.append(msg.get("body", b""))
            seen += len(parts[-1])
            if seen > self.limit:
                return await _send_json(send, 413, too_big)
            if not msg.get("more_body", False):
                break
        body, replayed = b"".join(parts), False

        async def replay():
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        await self.app(scope, replay, send)


async def _send_json(send, status: int, obj: dict) -> None:
    body = json.dumps(obj).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


def create_app(store: Store, qset: QuerySet | None, *, require_tokens: bool = False,
               max_body: int = MAX_BODY, answers_per_query: int = 0,
               loopback_only_hosts: bool = True) -> Any:
    """The FastAPI application over ``store`` for the query folder ``qset`` (``None``: online
    batches only).

    ``require_tokens``: every API call needs a bearer token (forced for non-loopback hosts by
    :func:`serve`). ``answers_per_query``: stop serving a query once it has this many answers
    (0: every annotator may answer every query). ``loopback_only_hosts``: without tokens,
    refuse Host headers that are not loopback names."""
    from fastapi import Depends, FastAPI, HTTPException, Request
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import FileResponse, JSONResponse
    from pydantic import BaseModel, ConfigDict, Field
    from starlette.exceptions import HTTPException as StarletteHTTPException

    if qset is not None:
        store.bind_queries(qset.digest, qset.queries)
    queries = qset.by_id if qset is not None else {}
    order = [q.id for q in qset.queries] if qset is not None else []
    gold_ids = {q.id for q in qset.queries if q.gold} if qset is not None else set()
    gold_rate = qset.gold_rate if qset is not None else 0.0
    instruction = qset.instruction if qset is not None else ""
    consent_text = qset.consent if qset is not None else DEFAULT_CONSENT
    fps = qset.fps if qset is not None else 4.0
    app = FastAPI(title="distalign label", docs_url=None, redoc_url=None, openapi_url=None)
    media_root = (qset.root / "media").resolve() if qset is not None else None

    # ------------------------------------------------------------------ errors

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_request, exc):
        return JSONResponse({"error": str(exc.detail)}, status_code=exc.status_code)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_request, exc):
        first = exc.errors()[0] if exc.errors() else {}
        where = ".".join(str(x) for x in first.get("loc", ()) if x != "body")
        msg = first.get("msg", "invalid request")
        return JSONResponse({"error": f"invalid request: {where + ': ' if where else ''}"
                                      f"{msg}"}, status_code=422)

    @app.exception_handler(UserError)
    async def _user_error(_request, exc):
        return JSONResponse({"error": str(exc)}, status_code=409 if isinstance(exc, Conflict)
                            else 400)

    @app.exception_handler(Exception)
    async def _internal(_request, exc):
        _log.error("internal error: %s: %s", type(exc).__name__, exc)
        return JSONResponse({"error": "internal server error"}, status_code=500)

    # ------------------------------------------------------------------ guards

    @app.middleware("http")
    async def _guards(request: Request, call_next):
        host = (request.headers.get("host") or "").rsplit(":", 1)[0]
        if loopback_only_hosts and not require_tokens and not is_loopback(host):
            return JSONResponse({"error": f"host {host!r} refused: a server without tokens "
                                          f"answers loopback names only"}, status_code=403)
        if request.method not in ("GET", "HEAD", "OPTIONS"):
            origin = request.headers.get("origin")
            if origin is not None and origin.split("://", 1)[-1] != request.headers.get(
                    "host"):
                return JSONResponse({"error": "cross-origin request refused"},
                                    status_code=403)
            auth = request.headers.get("authorization", "")
            if not auth.startswith("Bearer "):
                cookie = request.cookies.get(CSRF_COOKIE)
                header = request.headers.get("x-csrf-token")
                if not cookie or not header or not secrets.compare_digest(cookie, header):
                    return JSONResponse({"error": "missing or wrong CSRF token (GET "
                                                  "/api/session first)"}, status_code=403)
        response = await call_next(request)
        response.headers["X-Content-Type-Options"] = "nosniff"
        response.headers["Referrer-Policy"] = "no-referrer"
        response.headers["X-Frame-Options"] = "DENY"
        return response

    def who(request: Request) -> Annotator:
        auth = request.headers.get("authorization", "")
        if auth.startswith("Bearer "):
            a = store.annotator_by_token(auth[len("Bearer "):].strip())
            if a is None:
                raise HTTPException(401, "unknown token")
            return a
        if require_tokens:
            raise HTTPException(401, "this server requires a token (open the link your "
                                     "researcher gave you)")
        return store.local_annotator()

    Who = Annotated[Annotator, Depends(who)]

    def admin(a: Who) -> Annotator:
        if require_tokens and a.role != "admin":
            raise HTTPException(403, "this needs an admin token")
        return a

    def teacher(a: Who) -> Annotator:
        if a.role not in ("teacher", "admin"):
            raise HTTPException(403, "this needs a teacher token")
        return a

    Admin = Annotated[Annotator, Depends(admin)]
    Teacher = Annotated[Annotator, Depends(teacher)]

    # ------------------------------------------------------------------ pages

    def _page(name: str):
        return FileResponse(STATIC / name, headers={"Cache-Control": "no-store"})

    @app.get("/", include_in_schema=False)
    def index():
        return _page("index.html")

    @app.get("/stats", include_in_schema=False)
    def stats_page():
        return _page("stats.html")

    @app.get("/static/{name}", include_in_schema=False)
    def static(name: str):
        if name not in ("app.js", "style.css", "stats.js"):
            raise HTTPException(404, "no such file")
        return _page(name)

    @app.get("/media/{name:path}", include_in_schema=False)
    def media(name: str, _a: Who):
        if "\x00" in name or "\\" in name:
            raise HTTPException(404, "no such clip")
        if media_root is None:
            raise HTTPException(404, "no such clip")
        path = (media_root / name).resolve()
        if not path.is_relative_to(media_root) or path.suffix != ".png" or not path.is_file():
            raise HTTPException(404, "no such clip")
        return FileResponse(path, media_type="image/png",
                            headers={"Cache-Control": "private, max-age=3600"})

    # ------------------------------------------------------------------ annotation

    def progress(a: Annotator, answered: set[str] | None = None) -> dict:
        answered = store.answered_by(a.id) if answered is None else answered
        return {"answered": sum(1 for q in answered if q in queries), "total": len(order)}

    @app.get("/api/session")
    def session(request: Request, a: Who):
        token = request.cookies.get(CSRF_COOKIE) or secrets.token_urlsafe(24)
        resp = JSONResponse({
            "annotator": a.name, "role": a.role, "consent_required": a.consented is None,
            "instruction": instruction, "consent": consent_text, "fps": fps,
            "progress": progress(a), "csrf": token, "answers": list(ANSWERS)})
        resp.set_cookie(CSRF_COOKIE, token, httponly=False, samesite="strict",
                        secure=False, path="/")
        return resp

    @app.post("/api/consent")
    def consent(a: Who):
        store.consent(a.id)
        return {"ok": True}

    def _clip(segment: int) -> dict:
        m = qset.media[segment]
        return {"url": "/" + m["file"], "frames": m["frames"], "width": m["width"],
                "height": m["height"], "columns": m["columns"]}

    def pick(a: Annotator, done: set[str]) -> str | None:
        """The next query: not yet answered by this annotator, under the per-query cap,
        gold while the annotator's gold share is below the rate, in a per-annotator order
        (a fixed shuffle, so annotators do not all see the same query first)."""
        counts = store.answer_counts() if answers_per_query else {}
        free = [q for q in order if q not in done
                and (not answers_per_query or counts.get(q, 0) < answers_per_query)]
        if not free:
            return None
        n_done = sum(1 for q in done if q in queries)
        want_gold = bool(gold_ids) and (sum(1 for q in done if q in gold_ids)
                                        < gold_rate * n_done)
        pool = [q for q in free if (q in gold_ids) == want_gold] or free
        return min(pool, key=lambda q: _rank(a.id, q))

    @app.get("/api/next")
    def next_query(a: Who):
        if a.consented is None and a.role == "human":
            raise HTTPException(403, "consent first (POST /api/consent)")
        done = store.answered_by(a.id)
        qid = pick(a, done)
        if qid is None:
            return {"done": True, "progress": progress(a, done)}
        q = queries[qid]
        swapped = swapped_for(a.id, qid)
        left, right = (q.second, q.first) if swapped else (q.first, q.second)
        out = {"done": False, "query_id": qid, "left": _clip(left), "right": _clip(right),
               "fps": fps, "served_at": time.time(), "progress": progress(a, done)}
        if a.role in ("teacher", "admin"):  # the scripted teacher answers from the oracle
            out.update(swapped=swapped, oracle=q.oracle)
        return out

    class AnswerIn(BaseModel):
        model_config = ConfigDict(extra="forbid")
        query_id: str = Field(min_length=1, max_length=64)
        answer: Literal["left", "right", "equal", "cant_tell"]
        client_id: str = Field(min_length=8, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
        shown_at: float | None = Field(default=None, ge=0, le=1e13)
        response_ms: float | None = Field(default=None, ge=0, le=86_400_000)
        played_left: bool = False
        played_right: bool = False

    @app.post("/api/answer")
    def answer(body: AnswerIn, a: Who):
        if a.consented is None and a.role == "human":
            raise HTTPException(403, "consent first (POST /api/consent)")
        if body.query_id not in queries and not _is_batch_query(body.query_id):
            raise HTTPException(404, f"unknown query {body.query_id!r}")
        answer_id, dup = store.record_answer(
            a.id, body.query_id, body.answer, body.client_id, shown_at=body.shown_at,
            response_ms=body.response_ms, played_left=body.played_left,
            played_right=body.played_right)
        return {"ok": True, "answer_id": answer_id, "duplicate": dup}

    known_batches: dict[str, list[str]] = {}

    def _is_batch_query(qid: str) -> bool:
        bid = qid.split("-", 1)[0]
        if bid not in known_batches:
            b = store.batch(bid)
            if b is None:
                return False
            known_batches[bid] = b["query_ids"]
        return qid in known_batches[bid]

    @app.get("/api/stats")
    def stats(_a: Admin):
        from distalign.label.stats import summary

        return summary(store.answers(), queries)

    # ------------------------------------------------------------------ online batches

    class BatchIn(BaseModel):
        model_config = ConfigDict(extra="forbid")
        queries: list[dict] = Field(min_length=1, max_length=1000)
        teacher: dict | None = None

    class StateIn(BaseModel):
        model_config = ConfigDict(extra="forbid")
        state: dict

    @app.post("/api/batches")
    def post_batch(body: BatchIn, _a: Admin):
        return {"batch_id": store.add_batch(body.queries, body.teacher)}

    @app.get("/api/batches/next")
    def next_batch(a: Teacher):
        for bid in store.open_batches():
            b = store.batch(bid)
            done = store.answered_by(a.id)
            if any(q not in done for q in b["query_ids"]):
                return {"done": False, "batch_id": bid, "teacher": b["teacher"],
                        "queries": [{"query_id": qid, "swapped": swapped_for(a.id, qid),
                                     **payload} for qid, payload in store.batch_payloads(bid)]}
        return {"done": True}

    @app.post("/api/batches/{batch_id}/state")
    def batch_state(batch_id: str, body: StateIn, _a: Teacher):
        if store.batch(batch_id) is None:
            raise HTTPException(404, "no such batch")
        store.set_batch_state(batch_id, body.state)
        return {"ok": True}

    @app.get("/api/batches/{batch_id}")
    def get_batch(batch_id: str, _a: Admin):
        from distalign.label.stats import vote

        b = store.batch(batch_id)
        if b is None:
            raise HTTPException(404, "no such batch")
        votes: dict[str, str | None] = {}
        for r in store.answers(b["query_ids"]):
            votes.setdefault(r["query_id"], vote(r["answer"], r["swapped"]) or "cant_tell")
        return {"batch_id": batch_id, "size": b["size"], "answered": len(votes),
                "complete": len(votes) == b["size"],
                "votes": [votes.get(q) for q in b["query_ids"]], "state": b["state"]}

    app.add_middleware(BodyLimit, limit=max_body)
    return app


def _rank(annotator_id: int, qid: str) -> bytes:
    import hashlib

    return hashlib.sha256(f"order:{annotator_id}:{qid}".encode()).digest()


def serve(queries: Path | str | None, db: str, host: str = "127.0.0.1", port: int = 8000,
          require_tokens: bool = False, answers_per_query: int = 0, log_level: str = "warning",
          ready=None) -> None:
    """Run the server until interrupted. A non-loopback ``host`` forces tokens and refuses to
    start before some exist (``distalign label token``)."""
    import socket

    import uvicorn

    from distalign.label.queries import load_queries

    qset = load_queries(queries) if queries is not None else None
    try:  # a busy port is one line here, not uvicorn's log and exit status 1
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind((host, port))
    except OSError as e:
        raise UserError(f"cannot listen on {host}:{port}: {e.strerror or e}") from None
    store = Store(db)
    if not is_loopback(host):
        require_tokens = True
    if require_tokens and not store.has_tokens():
        raise UserError(f"--host {host} needs annotator tokens and {db} has none: create "
                        f"them with distalign label token --db {db} --name NAME")
    app = create_app(store, qset, require_tokens=require_tokens,
                     answers_per_query=answers_per_query)
    config = uvicorn.Config(app, host=host, port=port, log_level=log_level,
                            access_log=False, timeout_graceful_shutdown=2)
    server = uvicorn.Server(config)
    print(f"distalign label: serving {queries or 'online batches'} on http://{host}:{port}/ "
          f"(answers in {db}; Ctrl-C stops)", file=sys.stderr, flush=True)
    if ready is not None:
        ready(server)
    server.run()
