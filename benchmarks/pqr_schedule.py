"""PQR's perturbation schedule against the agent step: how many quantile levels xi weights.

Prints, for Table A.1's three columns (N-Chain, LunarLander, Atari: Delta_0 and N), the
bound Delta_t = Delta_0 t^-(1+eps) of Alg. 1 and, over random draws x ~ Dir(beta 1^N), the
mean number of levels with xi_i > 0 and the effective number (sum xi)^2 / sum xi^2
(``criteria.pqr_effective_levels``). The table in docs/algorithms/pqr-schedule.md is this
script's output:

    .venv/bin/python benchmarks/pqr_schedule.py            # ~10 s
    .venv/bin/python benchmarks/pqr_schedule.py --draws 200 --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys

from distalign.distributional.criteria import pqr_schedule_table, pqr_unit_step

COLUMNS = {"N-Chain": (5e2, 200), "LunarLander": (5e4, 170), "Atari": (1e6, 200)}
STEPS = (1, 100, 10**3, 10**4, 5 * 10**4, 10**5, 2.5 * 10**5, 5 * 10**5, 10**6, 2 * 10**6,
         5 * 10**6, 10**7, 1.25 * 10**7)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=2000, help="Dirichlet draws per step")
    ap.add_argument("--beta", type=float, default=0.05)
    ap.add_argument("--eps", type=float, default=1e-3)
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    steps = [int(t) for t in STEPS]
    tables = {name: pqr_schedule_table(d0, n, steps, args.beta, args.eps, args.draws)
              for name, (d0, n) in COLUMNS.items()}
    head = "| t | " + " | ".join(f"{k} (Δ₀ = {d0:g}, N = {n})" for k, (d0, n)
                                 in COLUMNS.items()) + " |"
    print("Delta_t / levels with xi > 0 / effective levels (mean over "
          f"{args.draws} draws, beta = {args.beta:g}, eps = {args.eps:g})\n")
    print(head)
    print("|---" * (len(COLUMNS) + 1) + "|")
    for i, t in enumerate(steps):
        cells = []
        for name in COLUMNS:
            r = tables[name][i]
            cells.append(f"{r['delta']:.3g} / {r['nonzero']:.0f} / {r['effective']:.1f}")
        print(f"| {t:,} | " + " | ".join(cells) + " |")
    print("\nDelta_t falls to 1 at t* = Delta_0^(1/(1+eps)): " + ", ".join(
        f"{k} {pqr_unit_step(d0, args.eps):,.0f}" for k, (d0, _) in COLUMNS.items()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(tables, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
