"""Speed of the MetaWorld preference pipeline (chapter 5, offline).

* ``train``  gradient steps/s of CPL and PPL (and PPL-det, SFT, P-IQL's IQL phase) at Tables
             C.1/C.3 shapes: observations 39, actions 4, segments of 64 steps, batch 96 pairs,
             MLP [256, 256]; the PPL/CPL cost ratio (floor: under 2x).
* ``data``   environment steps/s of ``distalign data metaworld`` (behaviour rollouts plus the
             oracle's expert rollouts from restored states), one worker.

    .venv/bin/python benchmarks/bench_ppl_metaworld.py [--only train|data] [--steps 50]
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from distalign.io import write_json
from distalign.preference.data import DensePairs, Labeler, SegmentSet
from distalign.preference.gaussian import GaussianConfig, train_offline
from distalign.preference.piql import PIQL, PIQLConfig

DEFAULT_OUT = Path("benchmarks/results/bench_ppl_metaworld.json")


def _synthetic(M: int = 512, T: int = 64) -> SegmentSet:
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(M, T, 4)).astype(np.float32)
    return SegmentSet(obs=rng.normal(size=(M, T, 39)).astype(np.float32),
                      actions=(mean + 0.3 * rng.normal(size=mean.shape)).astype(np.float32),
                      label_kind="gaussian", label_mean=mean,
                      label_log_std=np.full_like(mean, np.log(0.3)),
                      scores={"advantage": rng.normal(size=(M, T))})


def train_speed(report: dict, steps: int) -> None:
    seg = _synthetic()
    pairs = DensePairs(seg, Labeler(scorer="optimal-advantage"))
    per = {}
    for method in ("cpl", "ppl", "ppl-det", "sft"):
        cfg = GaussianConfig(method=method, bc_steps=0, steps=steps, warmup=10)
        train_offline(seg, pairs, cfg, 0)  # warm-up run (allocations, first-call overheads)
        t0 = time.perf_counter()
        train_offline(seg, pairs, cfg, 1)
        per[method] = steps / (time.perf_counter() - t0)
        print(f"train {method:8s} {per[method]:.1f} steps/s", flush=True)
    t0 = time.perf_counter()
    PIQL(39, 4, PIQLConfig(reward_steps=0, steps=steps)).fit(seg, pairs, 0)
    per["p-iql (IQL phase)"] = steps / (time.perf_counter() - t0)
    print(f"train p-iql IQL phase {per['p-iql (IQL phase)']:.1f} steps/s", flush=True)
    ratio = per["cpl"] / per["ppl"]
    report["train_steps_per_second"] = per
    report["ppl_over_cpl_cost"] = ratio
    print(f"PPL / CPL cost ratio {ratio:.2f} (floor < 2: {'PASS' if ratio < 2 else 'FAIL'})")


def data_speed(report: dict) -> None:
    from distalign.experiments.metaworld_data import generate

    with tempfile.TemporaryDirectory() as d:
        res = generate("button-press", "heterogeneous", "dense", 32, Path(d),
                       sigmas={"p20": 1.76, "p50": 1.43}, workers=1, quiet=True,
                       episodes_per_part=8)
    report["data"] = res
    print(f"data  {res['env_steps_per_second_per_worker']:.0f} env steps/s per worker "
          f"({res['env_steps']} steps incl. oracle rollouts, {res['wall_seconds']:.0f} s)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", action="append", choices=("train", "data"))
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    torch.set_num_threads(1)
    report: dict = {"machine": {"cpus": os.cpu_count(), "torch": torch.__version__,
                                "platform": platform.platform()}, "steps": args.steps}
    sections = args.only or ["train", "data"]
    if "train" in sections:
        train_speed(report, args.steps)
    if "data" in sections:
        data_speed(report)
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
