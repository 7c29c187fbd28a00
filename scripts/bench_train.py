"""Training samples/s, today's code against this tree, in one run: stage II, stage I, relabel.

    python scripts/bench_train.py [data=bench_data/train_mix_24] [models=run,full] [steps=30]
                                  [repeats=3] [threads=1] [device=cpu] [output=bench_train.json]

`data` is a buffer of real scenes, collected once (24 expert episodes of train_mix) when absent.
How old and new are run and compared (interleaved fresh processes per tree): `caps_rl.bench.train`.
"""

from __future__ import annotations

import sys

from caps_rl.bench.report import write_json
from caps_rl.bench.train import format_table, parse_args, run


def main(argv: list[str]) -> int:
    cfg = parse_args(argv)
    result = run(cfg)
    print(format_table(result))
    if cfg["output"]:
        write_json(cfg["output"], result)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
