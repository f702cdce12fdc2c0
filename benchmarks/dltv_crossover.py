"""When DLTV's bonus stops outweighing the N-Chain's gap, under each reading of the text.

Evaluates DLTV's criterion (Sec. 3.1.2) and p-DLTV's (Alg. 2) at s2 on the *exact* return
laws (quantiles of Z*(s2, .) at the levels (2i-1)/2N) for every reading of what t counts
(``dltv_clock``), of the bonus scale (``dltv_sigma``) and every c of Table A.1's grid, with
Table A.1's N-Chain learner (N = 200, 500 start steps, batch 64, 2*10^4 steps). No training:
this is what each reading does with perfectly learned distributions
(``distalign.experiments.nchain_design.dltv_preference``). The same table is part of
``distalign reproduce nchain-design``'s table.md, beside the trained runs.

    .venv/bin/python benchmarks/dltv_crossover.py                 # seconds
    .venv/bin/python benchmarks/dltv_crossover.py --setting 1,17
"""

from __future__ import annotations

import argparse
import sys

from distalign.experiments.nchain_design import _crossover_md, crossover_table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--setting", action="append", default=None,
                    help="right-end modes a,b (repeatable; default 8,10 5,13 1,17)")
    ap.add_argument("--steps", type=int, default=20_000)
    args = ap.parse_args(argv)
    settings = [tuple(float(x) for x in s.split(",")) for s in (args.setting or
                                                                ["8,10", "5,13", "1,17"])]
    rows = crossover_table(settings, args.steps, 500, 64, 200)
    for s in settings:
        print(_crossover_md(rows, args.steps, s))
    return 0


if __name__ == "__main__":
    sys.exit(main())
