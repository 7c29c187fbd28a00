"""Closed-loop evaluation with a learned planner: one by one against lock-step batches, one run.

    python scripts/bench_eval.py [checkpoint=results/bench/uniform_seed0.planner.pt]
                                 [suite=bench220] [families=all] [per_family=2] [batches=1,8] [repeats=2]
                                 [output=bench_eval.json]

What each figure is and how it is measured: `caps_rl.bench.eval` (the benchmark itself).
"""

from __future__ import annotations

import sys

from caps_rl.bench.eval import format_lines, parse_args, run
from caps_rl.bench.report import write_json


def main(argv: list[str]) -> None:
    cfg = parse_args(argv)
    res = run(cfg)
    print(format_lines(res))
    if cfg["output"]:
        write_json(cfg["output"], res)


if __name__ == "__main__":
    main(sys.argv[1:])
