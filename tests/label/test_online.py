"""Online PPL with labels from the server: the scripted teacher as an HTTP client gives the
in-process teacher's results, and unanswered queries time out as skipped."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from .conftest import ThreadServer, need_extra

need_extra()

from distalign.label.client import ServerLabels, run_teacher  # noqa: E402
from distalign.label.server import create_app  # noqa: E402
from distalign.label.store import Store  # noqa: E402
from distalign.preference.teacher import TeacherConfig, teacher_answers  # noqa: E402


def _teacher_thread(url, token, teacher, stop):
    t = threading.Thread(target=run_teacher, kwargs=dict(
        url=url, token=token, teacher=teacher, batches=True, stop=stop, idle_timeout=1e9))
    t.start()
    return t


def test_a_batch_through_the_server_equals_teacher_answers(tmp_path):
    """A noisy teacher (Bradley-Terry, mistakes, equal) consumes the loop's random stream:
    the HTTP round trip must leave the stream exactly where the in-process call does."""
    teacher = TeacherConfig(beta=2.0, eps_mistake=0.2, equal=0.05, skip=0.1)
    rng_a, rng_b = np.random.default_rng(11), np.random.default_rng(11)
    terms = np.random.default_rng(0).normal(size=(2, 12, 5))
    local = teacher_answers(teacher, terms[0], terms[1], rng_a, scale=2.0)
    store = Store(tmp_path / "l.sqlite")
    token = store.add_annotator("bot", "teacher")
    stop = threading.Event()
    with ThreadServer(create_app(store, None)) as url:
        th = _teacher_thread(url, token, teacher, stop)
        try:
            remote = ServerLabels(url, timeout=60)(terms[0], terms[1], rng_b, scale=2.0)
        finally:
            stop.set()
            th.join(30)
    np.testing.assert_array_equal(remote.kept, local.kept)
    np.testing.assert_array_equal(remote.label, local.label)
    assert rng_a.random() == rng_b.random()  # the same stream afterwards
    assert store.count_answers() == 12


def test_unanswered_queries_time_out_as_skipped(tmp_path):
    store = Store(tmp_path / "l.sqlite")
    with ThreadServer(create_app(store, None)) as url:
        ans = ServerLabels(url, timeout=0.3)(np.ones((3, 4)), np.zeros((3, 4)),
                                             np.random.default_rng(0))
    assert not ans.kept.any() and np.isnan(ans.label).all()


def test_online_ppl_with_the_http_teacher_equals_the_in_process_run(tmp_path):
    pytest.importorskip("metaworld")
    import torch

    from distalign.preference.online import OnlinePPLConfig, train_online_ppl

    torch.set_num_threads(1)
    cfg = OnlinePPLConfig(hidden=(16, 16), segment=16, lookahead=4, rollout_steps=250,
                          queries=8, epochs=2, batch=8, total_steps=750, eval_every=750,
                          scorer="reward", lr=1e-3)
    teacher = TeacherConfig(beta=1.0, eps_mistake=0.1)
    local = train_online_ppl("button-press", cfg, teacher, 5)
    store = Store(tmp_path / "l.sqlite")
    token = store.add_annotator("bot", "teacher")
    stop = threading.Event()
    with ThreadServer(create_app(store, None)) as url:
        th = _teacher_thread(url, token, teacher, stop)
        try:
            labels = ServerLabels(url, timeout=120)
            remote = train_online_ppl("button-press", cfg, TeacherConfig(), 5, labels=labels)
        finally:
            stop.set()
            th.join(30)
    print(f"\nonline: {len(labels.batches)} batches, {store.count_answers()} HTTP answers, "
          f"held-out accuracy {remote['heldout_accuracy']} (in process "
          f"{local['heldout_accuracy']})")
    assert len(labels.batches) == 3 and store.count_answers() == 24
    np.testing.assert_array_equal(remote["heldout_accuracy"], local["heldout_accuracy"])
    np.testing.assert_array_equal(remote["store"].data["label"], local["store"].data["label"])
    for a, b in zip(remote["policy"].parameters(), local["policy"].parameters(), strict=True):
        assert torch.equal(a, b)
