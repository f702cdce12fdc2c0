"""Why does a MetaWorld preference dataset defeat the learners? Two diagnostics, one dataset.

* ``--method filtered-bc``: behaviour cloning on the top ``--top`` fraction of segments by
  the oracle score (an upper reference: what a learner that found the preferred behaviour
  could reach);
* ``--method sft|cpl|ppl|ppl-det``: the study's learner, printing at every evaluation the
  success rate, the correlation between each segment's log-likelihood and its oracle score,
  and how many nats per step more likely the top segments are than the rest.

    .venv/bin/python benchmarks/diag_ppl_metaworld.py \\
        --data runs/ppl-metaworld-quick/data/button-press-v3_heterogeneous_dense --method cpl

Learner settings are the ``quick`` preset's (batch 32, lr 1e-4, 2k BC steps, warm-up 500).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    from distalign.experiments.ppl_metaworld import evaluate_success
    from distalign.preference.data import DensePairs, Labeler, SegmentSet, load_dataset
    from distalign.preference.gaussian import GaussianConfig, train_offline

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="a `data metaworld` directory")
    ap.add_argument("--method", default="cpl",
                    choices=["filtered-bc", "sft", "cpl", "ppl", "ppl-det"])
    ap.add_argument("--steps", type=int, default=6000, help="preference steps after BC")
    ap.add_argument("--top", type=float, default=0.25, help="top fraction by oracle score")
    ap.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lr", type=float, default=1e-4, help="learning rate (quick: 1e-4)")
    ap.add_argument("--bc-steps", type=int, default=2000, help="BC steps before preferences")
    args = ap.parse_args()
    torch.set_num_threads(1)
    seg, _, meta = load_dataset(args.data / "dataset.npz")
    task = str(meta["task"]).removesuffix("-v3")
    score = seg.scores["advantage"].sum(-1)
    top = np.argsort(-score)[: max(1, int(args.top * len(score)))]
    if args.method == "filtered-bc":
        seg = SegmentSet(obs=seg.obs[top], actions=seg.actions[top], label_kind="gaussian",
                         label_mean=seg.label_mean[top], label_log_std=seg.label_log_std[top],
                         behaviour_id=seg.behaviour_id[top],
                         behaviour_names=seg.behaviour_names,
                         scores={k: v[top] for k, v in seg.scores.items()})
        cfg = GaussianConfig(method="sft", hidden=(256, 256), lr=args.lr, batch=32,
                             bc_steps=args.steps, steps=0, warmup=0, eval_every=1000)
        score = seg.scores["advantage"].sum(-1)
        top = np.arange(len(score))
    else:
        cfg = GaussianConfig(method=args.method, hidden=(256, 256), lr=args.lr, batch=32,
                             bc_steps=args.bc_steps, steps=args.steps, warmup=500,
                             eval_every=1000)
    obs = torch.from_numpy(np.array(seg.obs))  # a writable copy
    act = torch.from_numpy(np.array(seg.actions))
    rest = np.setdiff1d(np.arange(len(score)), top)
    t0 = time.perf_counter()

    def on_eval(step: int, policy) -> None:
        with torch.no_grad():
            lp = policy.log_prob(obs, act).sum(-1).numpy()  # per segment
        gap = (lp[top].mean() - lp[rest].mean()) / seg.obs.shape[1] if rest.size else 0.0
        corr = float(np.corrcoef(lp, score)[0, 1]) if len(score) > 1 else float("nan")
        succ = evaluate_success(task, policy, args.episodes, 10_000 + args.seed)
        print(f"step {step:6d}  success {succ:.2f}  corr(logp, score) {corr:+.3f}  "
              f"top-vs-rest {gap:+.3f} nats/step  ({time.perf_counter() - t0:.0f} s)",
              flush=True)

    train_offline(seg, DensePairs(seg, Labeler(scorer="optimal-advantage")), cfg, args.seed,
                  on_eval=on_eval)


if __name__ == "__main__":
    main()
