"""Speed of online preference learning on MetaWorld (issue: online PPL vs PEBBLE).

Environment steps per second *including learning* for online PPL (Table C.2 settings: actor
[256, 256], segment 32, 1,000-step phases) and PEBBLE (B-Pref's MetaWorld settings: SAC
256 x 3, batch 512, a gradient step per environment step), side by side in one invocation,
on one task and one core. The queries per phase / session follow the button-press budget at
the ``paper`` rate (20 per 1,000 steps). Each method runs ``--steps`` environment steps;
PEBBLE's are split into seed, unsupervised and reward-learning steps in B-Pref's 1 : 9 ratio
scaled to fit, so every phase of its loop is timed.

    .venv/bin/python benchmarks/bench_ppl_online.py [--steps 6000] [--scorer advantage|reward]
                                                    [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import torch

from distalign.io import write_json
from distalign.preference.online import OnlinePPLConfig, train_online_ppl
from distalign.preference.teacher import TeacherConfig

DEFAULT_OUT = Path("benchmarks/results/bench_ppl_online.json")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--task", default="button-press")
    ap.add_argument("--scorer", default="advantage", choices=("advantage", "reward"))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--only", action="append", choices=("ppl", "pebble"))
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    torch.set_num_threads(1)
    report = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
              "torch_threads": 1, "steps": args.steps, "task": args.task,
              "scorer": args.scorer, "device": args.device}
    only = set(args.only or ("ppl", "pebble"))
    teacher = TeacherConfig()
    if "ppl" in only:
        cfg = OnlinePPLConfig(total_steps=args.steps, eval_every=args.steps, queries=20,
                              max_feedback=20 * args.steps // 1000, scorer=args.scorer)
        t0 = time.perf_counter()
        out = train_online_ppl(args.task, cfg, teacher, 0)
        wall = time.perf_counter() - t0
        report["ppl"] = {"env_steps_per_second": args.steps / wall, "wall_seconds": wall,
                         "queries": int(len(out["store"])),
                         "parameters": int(out["n_parameters"])}
        print(f"online PPL  {args.steps / wall:7.1f} env steps/s ({wall:.0f} s, "
              f"{len(out['store'])} queries, {out['n_parameters']:,} parameters)", flush=True)
    if "pebble" in only:
        from distalign.preference.pebble import PebbleConfig, train_pebble

        seed_steps = max(250, args.steps // 10 // 250 * 250)
        unsup = max(250, (args.steps * 4 // 10) // 250 * 250)
        interact = max(250, (args.steps - seed_steps - unsup) // 2 // 250 * 250)
        cfg = PebbleConfig(total_steps=args.steps, eval_every=args.steps,
                           num_seed_steps=seed_steps, num_unsup_steps=unsup,
                           num_interact=interact, reward_batch=100,
                           max_feedback=20 * args.steps // 1000, scorer=args.scorer,
                           device=args.device)
        t0 = time.perf_counter()
        out = train_pebble(args.task, cfg, teacher, 0)
        wall = time.perf_counter() - t0
        report["pebble"] = {"env_steps_per_second": args.steps / wall, "wall_seconds": wall,
                            "parameters": int(out["n_parameters"]),
                            "schedule": {"seed": seed_steps, "unsup": unsup,
                                         "interact": interact}}
        print(f"PEBBLE      {args.steps / wall:7.1f} env steps/s ({wall:.0f} s, "
              f"{out['n_parameters']:,} parameters)", flush=True)
    if "ppl" in report and "pebble" in report:
        r = report["ppl"]["env_steps_per_second"] / report["pebble"]["env_steps_per_second"]
        report["ppl_over_pebble_speed"] = r
        report["ppl_parameter_fraction"] = (report["ppl"]["parameters"]
                                            / report["pebble"]["parameters"])
        print(f"PPL is {r:.1f}x PEBBLE's speed with "
              f"{report['ppl_parameter_fraction']:.1%} of its parameters")
    write_json(args.out, report)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
