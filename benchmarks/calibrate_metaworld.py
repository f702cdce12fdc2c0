"""Calibration of the MetaWorld behaviour policies (§5.3.1, App. C.4.4): for each of the six
tasks, the scripted expert's success rate and the behaviour parameter (b in metres for the
displaced experts, sigma for the noisy one) that gives about 20 % and 50 % success, with the
rate it achieved. It is what ``distalign data metaworld`` does before generating, for all six
tasks at once.

    .venv/bin/python benchmarks/calibrate_metaworld.py [--behaviour goal-biased]
        [--episodes 40] [--tasks button-press drawer-open ...]

Writes ``benchmarks/results/metaworld_calibration_<behaviour>.{json,md}``. The rates are
measured on ``--episodes`` fresh episodes (binomial error about sqrt(p(1-p)/episodes)).
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

from distalign.envs.metaworld import (
    BEHAVIOURS,
    TASKS,
    calibration_table,
    format_calibration_table,
)
from distalign.io import write_json, write_text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--behaviour", default="goal-biased", choices=BEHAVIOURS)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--tasks", nargs="+", default=sorted(TASKS))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = ap.parse_args()
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    t0 = time.perf_counter()
    rows = calibration_table(args.tasks, episodes=args.episodes, seed=0,
                             behaviour=args.behaviour)
    seconds = time.perf_counter() - t0
    text = (f"behaviour {args.behaviour}, {args.episodes} episodes per rate, seed 0, "
            f"{seconds:.0f} s on {platform.node()}\n\n" + format_calibration_table(rows) + "\n")
    print(text, end="")
    stem = args.out / f"metaworld_calibration_{args.behaviour}"
    write_text(stem.with_suffix(".md"), text)
    write_json(stem.with_suffix(".json"), {
        "behaviour": args.behaviour, "episodes": args.episodes, "seconds": seconds,
        "rows": [r._asdict() for r in rows]})


if __name__ == "__main__":
    main()
