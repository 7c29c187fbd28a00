"""Collection throughput against raw stepping and raw stepping + the expert's label, one run.

    python scripts/bench_collect.py [episodes=24] [model=run|full] [envs=4] [ray=true]
                                    [repeats=3] [output=bench_collect.json]

What each figure is and how it is measured: `caps_rl.bench.collect` (the benchmark itself).
"""

from __future__ import annotations

import sys

import torch

from caps_rl.bench.collect import format_lines, parse_args, run
from caps_rl.bench.report import write_json
from caps_rl.workers import use_forkserver


def main(argv: list[str]) -> None:
    torch.set_num_threads(1)
    cfg = parse_args(argv)
    res = run(cfg)
    print(format_lines(res))
    if cfg["output"]:
        write_json(cfg["output"], res)


if __name__ == "__main__":
    use_forkserver()  # workers forked from one warm server, not fresh interpreters
    main(sys.argv[1:])
