"""Median cost of one expert plan vs one env step (Scenario.step), on the same scenes, in one run.

The expert drives every scenario closed loop (plan every 2 steps through the Tracker), so plan and
step are timed on exactly the states the expert visits. Wall time (perf_counter) and CPU time of
the thread (thread_time, robust to a shared machine) are both reported; the goal is a plan that
costs <= 10 ms and no more than the 2 simulation steps between replans (ratio <= 2).

Usage (plain key=value overrides):
    python scripts/bench_expert.py [families=all|cruise,dense,...] [seeds=3] [seed0=1000000]
                                   [max_steps=200] [output=bench_expert.json]
The benchmark itself is `caps_rl.bench.expert`.
"""

from __future__ import annotations

import sys

from caps_rl.bench.expert import format_lines, parse_args, run
from caps_rl.bench.report import write_json


def main(argv: list[str]) -> int:
    cfg = parse_args(argv)
    rows = run(cfg)
    print(format_lines(rows))
    if cfg["output"]:
        write_json(cfg["output"], {"config": {**cfg, "families": cfg["families"]}, "results": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
