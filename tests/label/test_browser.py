"""The page in a real browser: Playwright driving Debian's Chromium, keyboard and clicks, then
the database, the export and a few PPL steps on it. Saves screenshots (wide and narrow) to
$DISTALIGN_ARTIFACTS (default: the test's temporary folder)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from .conftest import ServerProcess, need_extra

need_extra()
CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage"]


def test_keyboard_and_clicks_label_queries_that_export_and_train(qdir, tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="playwright (label extra's test dependency) missing")
    if not CHROMIUM.exists():
        pytest.skip("Debian chromium is not installed (scripts/setup.sh installs it: "
                    "apt-get install -y chromium)")
    from distalign.label.export import export_dataset
    from distalign.label.queries import load_queries
    from distalign.label.store import Store
    from distalign.preference.data import load_dataset
    from distalign.preference.tabular import StackedData, TabularConfig, train_tabular

    art = Path(os.environ.get("DISTALIGN_ARTIFACTS", tmp_path))
    art.mkdir(parents=True, exist_ok=True)
    db = tmp_path / "l.sqlite"
    server = ServerProcess(qdir, db).start()
    qset = load_queries(qdir)
    seg_of = {f"/{m['file']}": i for i, m in enumerate(qset.media)}
    shown: dict[str, tuple[int, int]] = {}
    actions = [("key", "ArrowLeft", "left"), ("click", "Right is better", "right"),
               ("key", "e", "equal"), ("key", "c", "cant_tell"), ("key", "1", "left"),
               ("click", "Left is better", "left")]
    try:
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                        args=FLAGS)
            page = browser.new_page(viewport={"width": 900, "height": 720})

            def on_response(resp):
                if resp.url.endswith("/api/next") and resp.ok:
                    q = resp.json()
                    if not q.get("done"):
                        shown[q["query_id"]] = (seg_of[q["left"]["url"]],
                                                seg_of[q["right"]["url"]])

            page.on("response", on_response)
            page.goto(server.url + "/")
            page.wait_for_selector("body[data-state=consent]", timeout=20_000)
            assert "Before you start" in page.inner_text("#consent")
            page.keyboard.press("Enter")
            for k, (how, what, _) in enumerate(actions):
                page.wait_for_selector("body[data-state=ready]", timeout=20_000)
                for side in ("left", "right"):
                    c = page.locator(f"#clip-{side}")
                    assert c.get_attribute("data-loaded") == "1"
                    assert c.get_attribute("data-played") == "1"
                if k == 0:
                    page.screenshot(path=str(art / "label-page.png"))
                    page.keyboard.press("r")  # replay both clips together
                    page.wait_for_selector("body[data-state=ready]", timeout=20_000)
                if how == "key":
                    page.keyboard.press(what)
                else:
                    page.get_by_role("button", name=what).click()
                page.wait_for_function(
                    f"document.getElementById('progress-text').textContent.startsWith("
                    f"'{k + 1} /')", timeout=20_000)
            page.set_viewport_size({"width": 380, "height": 720})
            page.wait_for_selector("body[data-state=ready]", timeout=20_000)
            page.screenshot(path=str(art / "label-page-narrow.png"), full_page=True)
            box_l = page.locator("#clip-left").bounding_box()
            box_r = page.locator("#clip-right").bounding_box()
            assert box_l["x"] + box_l["width"] <= box_r["x"]  # still side by side
            assert box_r["x"] + box_r["width"] <= 380
            browser.close()
    finally:
        server.stop()
    rows = Store(db).answers()
    assert [r["answer"] for r in rows] == [a for _, _, a in actions]
    assert all(r["played_left"] and r["played_right"] for r in rows)
    assert all(r["response_ms"] > 0 and r["shown_at"] > 1e12 for r in rows)
    out = tmp_path / "browser.npz"
    export_dataset(str(db), qdir, out)
    segs, pairs, meta = load_dataset(out)
    idx = np.array(meta["label_export"]["segment_index_in_folder"])
    got = sorted(zip(idx[pairs.first].tolist(), idx[pairs.second].tolist(),
                     pairs.label.tolist(), strict=True))
    want = []
    for r in rows:
        left, right = shown[r["query_id"]]
        if r["answer"] == "left":
            want.append((left, right, 1.0))
        elif r["answer"] == "right":
            want.append((right, left, 1.0))
        elif r["answer"] == "equal":
            q = qset.by_id[r["query_id"]]
            want.append((q.first, q.second, 0.5))
    assert got == sorted(want)  # what was clicked, mapped through the screen layout
    import torch

    torch.set_num_threads(1)
    data = StackedData(np.array(segs.obs)[None], np.array(segs.actions)[None],
                       np.array(segs.label_probs)[None],
                       pairs=(pairs.first[None], pairs.second[None], pairs.label[None]))
    pi = train_tabular(TabularConfig(method="ppl", steps=5, lookahead=3), data, 25, 4, seed=0)
    assert pi.shape == (1, 25, 4) and np.allclose(pi.sum(-1), 1.0)
