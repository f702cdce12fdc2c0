"""Speed of the chapter-4 learners (SF-LSVI and its baselines) on exact episodic MDPs.

Sections (``--only`` picks some, repeatable; default all):

* ``floor``   5,000 episodes of SF-LSVI (N = 4) on RiverSwim (S = 6, H = 20): wall seconds
              (floor: under 60 s), and the same for LSVI-UCB, UCBVI-H/B at their study bonus.
* ``growth-k`` seconds per 1,000 episodes in consecutive blocks of a long run: SF-LSVI's cost
              per episode must not grow with k (sufficient statistics and Sherman-Morrison);
              the textbook LSVI-UCB recomputes every target and grows linearly.
* ``growth-d`` episodes/s of SF-LSVI on random linear MDPs with d = 4..64 (own features).
* ``growth-n`` episodes/s of SF-LSVI with N = 1..8 moments on RiverSwim, with and without the
              feasibility projection.

Every figure goes to stdout and to a JSON file (``--out``). The machine is a shared 2-core box:
run it when nothing else is running, and read medians.

    .venv/bin/python benchmarks/bench_sflsvi.py                 # everything, ~3 minutes
    .venv/bin/python benchmarks/bench_sflsvi.py --only floor
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

from distalign.envs.finite import random_linear_mdp, river_swim
from distalign.io import write_json
from distalign.lsvi import LSVIConfig, run_learner
from distalign.lsvi.runner import make_learner

SECTIONS = ("floor", "growth-k", "growth-d", "growth-n")
DEFAULT_OUT = Path("benchmarks/results/bench_sflsvi.json")


def _machine() -> dict:
    return {"cpus": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "platform": platform.platform()}


def _run(mdp, cfg: LSVIConfig, K: int, seed: int = 0) -> float:
    return run_learner(mdp, cfg, K, seed)["seconds"]


def floor(report: dict, K: int) -> None:
    mdp = river_swim(S=6, H=20)
    for algo, bonus in (("sf-lsvi", 3.0), ("lsvi-ucb", 3.0), ("ucbvi-hoeffding", 0.01),
                        ("ucbvi-bernstein", 0.01)):
        cfg = LSVIConfig(algo=algo, bonus=bonus, n_moments=4)
        r = run_learner(mdp, cfg, K, 0)
        line = {"algo": algo, "episodes": K, "seconds": r["seconds"],
                "episodes_per_second": K / r["seconds"]}
        if algo == "sf-lsvi":
            line["floor_seconds"] = 60.0 * K / 5000
            line["pass"] = r["seconds"] < line["floor_seconds"]
            line["projected_fraction"] = (r["moment_vectors_projected"]
                                          / max(r["moment_vectors_checked"], 1))
        report.setdefault("floor", []).append(line)
        print(f"floor    {algo:16s} {K} episodes RiverSwim H=20: {r['seconds']:.1f} s "
              f"({K / r['seconds']:.0f} episodes/s)"
              + (f"  floor {line['floor_seconds']:.0f} s: "
                 f"{'PASS' if line['pass'] else 'FAIL'}" if algo == "sf-lsvi" else ""),
              flush=True)


def growth_k(report: dict, K: int, block: int = 1000) -> None:
    mdp = river_swim(S=6, H=20)
    for algo in ("sf-lsvi", "lsvi-ucb"):
        cfg = LSVIConfig(algo=algo, bonus=3.0, n_moments=4)
        learner = make_learner(mdp, cfg, K)
        rng_env, rng_agent = np.random.default_rng([0, 0]), np.random.default_rng([0, 1])
        sampler = mdp.sampler()
        blocks = []
        t0 = time.perf_counter()
        for k in range(1, K + 1):
            pi = learner.plan(rng_agent)
            learner.observe(*sampler.episode(pi, rng_env))
            if k % block == 0:
                t1 = time.perf_counter()
                blocks.append(t1 - t0)
                t0 = t1
        report.setdefault("growth_k", []).append(
            {"algo": algo, "block": block, "seconds_per_block": blocks,
             "last_over_first": blocks[-1] / blocks[0]})
        print(f"growth-k {algo:16s} s per {block} episodes: "
              + " ".join(f"{b:.2f}" for b in blocks)
              + f"  (last/first {blocks[-1] / blocks[0]:.2f})", flush=True)


def growth_d(report: dict, K: int) -> None:
    for d in (4, 8, 16, 32, 64):
        mdp = random_linear_mdp(S=40, A=4, H=10, d=d, rng=np.random.default_rng(0))
        s = _run(mdp, LSVIConfig(bonus=1.0, n_moments=4), K)
        report.setdefault("growth_d", []).append({"d": d, "episodes": K, "seconds": s,
                                                  "episodes_per_second": K / s})
        print(f"growth-d d={d:3d} (S=40, A=4, H=10, N=4): {K / s:.0f} episodes/s", flush=True)


def growth_n(report: dict, K: int) -> None:
    mdp = river_swim(S=6, H=20)
    for project in (True, False):
        for N in (1, 2, 4, 8):
            s = _run(mdp, LSVIConfig(bonus=3.0, n_moments=N, project=project), K)
            report.setdefault("growth_n", []).append(
                {"N": N, "project": project, "episodes": K, "seconds": s,
                 "episodes_per_second": K / s})
            print(f"growth-n N={N} project={project!s:5s} (RiverSwim H=20): {K / s:.0f} "
                  "episodes/s", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", action="append", choices=SECTIONS)
    ap.add_argument("--quick", action="store_true", help="short runs (a smoke check)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    sections = args.only or list(SECTIONS)
    q = args.quick
    report: dict = {"machine": _machine(), "quick": q}
    if "floor" in sections:
        floor(report, 500 if q else 5000)
    if "growth-k" in sections:
        growth_k(report, 1000 if q else 5000, block=250 if q else 1000)
    if "growth-d" in sections:
        growth_d(report, 100 if q else 500)
    if "growth-n" in sections:
        growth_n(report, 100 if q else 1000)
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
