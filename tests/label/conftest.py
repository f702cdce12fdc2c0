"""Shared fixtures of the labelling tests: one small gridworld query folder per session and a
label server in a subprocess (a real uvicorn, so kill -9 means what it says)."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

PAIRS = 60
EXTRA = "the 'label' extra is not installed (pip install 'distalign[label]')"


def need_extra() -> None:
    """Skip, with a visible reason, a test of the server, store or clients without them."""
    for mod in ("fastapi", "uvicorn", "sqlalchemy", "httpx"):
        pytest.importorskip(mod, reason=EXTRA)


@pytest.fixture(scope="session")
def qdir(tmp_path_factory) -> Path:
    """60 gridworld queries of 6-step segments at 20 fps (clips play in 0.3 s)."""
    from distalign.label.queries import build_queries

    out = tmp_path_factory.mktemp("label") / "q"
    build_queries(out, "gridworld", pairs=PAIRS, seed=3, length=6, gold_rate=0.1, fps=20.0)
    return out


@pytest.fixture
def fresh_q(qdir, tmp_path) -> Path:
    """A private copy of the folder, for tests that edit it."""
    dst = tmp_path / "q"
    shutil.copytree(qdir, dst)
    return dst


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


SERVE = ("import sys; from distalign.label.server import serve; "
         "serve(sys.argv[1], sys.argv[2], '127.0.0.1', int(sys.argv[3]))")


class ServerProcess:
    """``serve`` in a child process; ``kill()`` is SIGKILL, ``start()`` waits until the
    server answers."""

    def __init__(self, queries: Path, db: Path, port: int | None = None) -> None:
        self.queries, self.db = queries, db
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 60.0) -> ServerProcess:
        import httpx

        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen([sys.executable, "-c", SERVE, str(self.queries),
                                      str(self.db), str(self.port)], env=env,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.proc.stderr.read().decode()[-2000:]}")
            try:
                if httpx.get(self.url + "/api/session", timeout=1.0).status_code < 500:
                    return self
            except httpx.TransportError:
                time.sleep(0.05)
        raise RuntimeError("server did not start")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()


@pytest.fixture
def server_factory():
    made: list[ServerProcess] = []

    def make(queries: Path, db: Path) -> ServerProcess:
        s = ServerProcess(queries, db)
        made.append(s)
        return s

    yield make
    for s in made:
        s.stop()


def local_client(app, raise_server_exceptions: bool = True):
    """A TestClient on a loopback Host (a tokenless server refuses other Host headers)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient

        return TestClient(app, base_url="http://127.0.0.1:8000",
                          raise_server_exceptions=raise_server_exceptions)


class ThreadServer:
    """A uvicorn server for ``app`` in a thread of this process (cheap to start)."""

    def __init__(self, app) -> None:
        import uvicorn

        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        # log_config=None: uvicorn's default dictConfig would close every existing logging
        # handler, and absl's (imported by rliable in earlier tests) then closes the stream it
        # holds -- pytest's capture of an earlier test -- and the session dies.
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port,
                                                    log_level="error", lifespan="off",
                                                    log_config=None))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> str:
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("in-process server did not start")
            time.sleep(0.01)
        return self.url

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(10)


def ppl_return(dataset: Path, steps: int = 300, flip: bool = False) -> float:
    """Train tabular PPL (App. C.3) on an exported gridworld dataset and return the exact
    normalised return of the learned policy (uniform 0, pi* 1); ``flip`` reverses every
    label first (what a left/right mix-up in the pipeline would do)."""
    import numpy as np
    import torch

    from distalign.experiments.ppl_tabular import build_mdp, evaluate, ground_truth
    from distalign.label.queries import GRIDWORLD
    from distalign.preference.data import load_dataset
    from distalign.preference.tabular import StackedData, TabularConfig, train_tabular

    torch.set_num_threads(1)  # a tiny model: more threads only spin on a shared machine
    segs, pairs, _ = load_dataset(dataset)
    first, second, y = pairs.first, pairs.second, pairs.label
    if flip:
        first, second = second, first
    mdp = build_mdp(GRIDWORLD)
    data = StackedData(np.array(segs.obs)[None], np.array(segs.actions)[None],
                       np.array(segs.label_probs)[None],
                       pairs=(first[None], second[None], np.asarray(y)[None]))
    cfg = TabularConfig(method="ppl", steps=steps, lookahead=min(4, segs.length - 1))
    pis = train_tabular(cfg, data, mdp.S, mdp.A, seed=0)
    return float(evaluate(mdp, ground_truth(mdp), pis)["normalized_return"][0])


def answer_as_oracle(store, qset, name: str, *, flip: bool = False, p_wrong: float = 0.0,
                     seed: int = 0, limit: int | None = None):
    """Store an annotator's answers to every query directly (no HTTP): the regret oracle's
    vote, reversed (``flip``) or wrong with probability ``p_wrong``, on this annotator's
    screen layout. Returns the annotator."""
    import numpy as np

    from distalign.label.store import swapped_for

    a = store.annotator_by_token(store.add_annotator(name, "teacher"))
    rng = np.random.default_rng(seed)
    other = {"first": "second", "second": "first", "equal": "equal"}
    for q in qset.queries[:limit]:
        p = q.oracle["regret"]["p_first"]
        v = "equal" if p == 0.5 else "first" if p == 1.0 else "second"
        if flip or rng.random() < p_wrong:
            v = other[v]
        screen = ("equal" if v == "equal"
                  else "left" if (v == "first") != swapped_for(a.id, q.id) else "right")
        store.record_answer(a.id, q.id, screen, f"{name}-{q.id}")
    return a
