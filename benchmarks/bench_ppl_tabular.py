"""Speed of the tabular preference-learning testbed (chapter 5).

* ``step``  ms per Adam step of ``train_tabular`` for each method, R = 5 seeds batched
            (quick-preset shapes: T = 16, batch 64, random MDP S = 20, A = 4), and the same
            with R = 1 (how much the seed batching buys).
* ``study`` wall time of ``distalign reproduce ppl-tabular --preset quick`` (floor: 600 s).

    .venv/bin/python benchmarks/bench_ppl_tabular.py [--only step|study] [--out FILE]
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

from distalign.experiments import ppl_tabular as study
from distalign.io import write_json
from distalign.preference.tabular import METHODS, TabularConfig, train_tabular

DEFAULT_OUT = Path("benchmarks/results/bench_ppl_tabular.json")


def step_times(report: dict, steps: int = 200) -> None:
    spec = study.PRESETS["quick"]["mdps"]["random"]
    mdp = study.build_mdp(spec)
    for R in (5, 1):
        data, _ = study.make_data(spec, "heterogeneous", "dense", list(range(R)), 16, 256, 0.0,
                                  None)
        for method in METHODS:
            cfg = TabularConfig(method=method, steps=steps, lookahead=4)
            t0 = time.perf_counter()
            train_tabular(cfg, data, mdp.S, mdp.A, seed=0)
            ms = (time.perf_counter() - t0) / steps * 1e3
            report.setdefault("step", []).append({"method": method, "runs": R, "ms": ms})
            print(f"step  {method:8s} R={R}: {ms:.2f} ms per Adam step "
                  f"({ms / R:.2f} ms per run)", flush=True)


def study_time(report: dict) -> None:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        study.run_ppl_tabular("quick", Path(d), quiet=True)
        s = time.perf_counter() - t0
    report["study_seconds"] = s
    report["study_pass"] = s < 600
    print(f"study quick preset: {s:.0f} s (floor 600 s: {'PASS' if s < 600 else 'FAIL'})",
          flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", action="append", choices=("step", "study"))
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    torch.set_num_threads(1)
    report: dict = {"machine": {"cpus": os.cpu_count(), "torch": torch.__version__,
                                "numpy": np.__version__, "platform": platform.platform()}}
    sections = args.only or ["step", "study"]
    if "step" in sections:
        step_times(report)
    if "study" in sections:
        study_time(report)
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
