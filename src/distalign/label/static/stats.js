"use strict";
(async function () {
  const params = new URLSearchParams(location.search);
  if (params.has("token")) {
    sessionStorage.setItem("distalign-token", params.get("token"));
    history.replaceState(null, "", location.pathname);
  }
  const token = sessionStorage.getItem("distalign-token");
  const out = document.getElementById("out");
  const fmt = (x, d) => (x === null || x === undefined) ? "–" : (typeof x === "number" ? x.toFixed(d === undefined ? 3 : d) : String(x));
  const sec = (ms) => (ms === null || ms === undefined) ? "–" : (ms / 1000).toFixed(1);
  function table(head, rows) {
    const t = document.createElement("table");
    const tr = t.insertRow();
    head.forEach((h) => { const th = document.createElement("th"); th.textContent = h; tr.appendChild(th); });
    rows.forEach((r) => { const row = t.insertRow(); r.forEach((c) => { row.insertCell().textContent = c; }); });
    return t;
  }
  function h2(text) { const h = document.createElement("h2"); h.textContent = text; return h; }
  let s;
  try {
    const r = await fetch("/api/stats", { headers: token ? { Authorization: "Bearer " + token } : {} });
    s = await r.json();
    if (!r.ok) throw new Error(s.error || r.statusText);
  } catch (e) { out.textContent = "error: " + e.message; return; }
  out.textContent = "";
  const p = document.createElement("p");
  p.textContent = s.answers + " answers to " + s.queries_answered + " queries. Fleiss' κ = " +
    fmt(s.fleiss_kappa.kappa) + " over " + s.fleiss_kappa.items + " queries with two or more votes.";
  out.appendChild(p);
  out.appendChild(h2("Annotators"));
  out.appendChild(table(["annotator", "answers", "can't tell", "both clips played", "gold answered",
    "gold accuracy", "median response (s)", "p90 response (s)"],
    Object.entries(s.annotators).map(([n, a]) => [n, a.answers, a.cant_tell, a.played_both,
      a.gold_answered, fmt(a.gold_accuracy), sec(a.response_ms.median), sec(a.response_ms.p90)])));
  out.appendChild(h2("Pairwise agreement (Cohen's κ)"));
  out.appendChild(table(["pair", "common queries", "κ"],
    Object.entries(s.cohen_kappa).map(([n, k]) => [n, k.items, fmt(k.kappa)])));
  out.appendChild(h2("Agreement with each label model's oracle"));
  out.appendChild(table(["label model", "votes", "agreement"],
    Object.entries(s.oracle_agreement).map(([m, o]) => [m, o.votes, fmt(o.agreement)])));
})();
