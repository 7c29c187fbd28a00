"""What the buffers of continual runs hold (issue 12's selective-capture table).

    python scripts/buffer_composition.py runs=RUN_A,RUN_B,RUN_C,RUN_D labeller=RUN_A/models/round_0003/stage1.pt
    python scripts/buffer_composition.py runs=RUN_A output=composition.json

Per run (its newest complete checkpoint): samples against capacity, rare-family share, family mix,
cluster entropy and perplexity. `labeller=` (a stage1.pt) re-labels every buffer with one model, so
the entropies of different runs compare; without it each run's own ids are used. Logic:
caps_rl/experiments/composition.py. A bad run dir or labeller exits with status 2 naming it.
"""

from __future__ import annotations

import json
import sys

from caps_rl.cli import parse_key_values

DEFAULTS = {"runs": "", "labeller": "", "output": ""}
EXIT_BAD_INPUT = 2


def main(argv: list[str]) -> list[dict]:
    from caps_rl.checkpoint import CheckpointError
    from caps_rl.experiments.composition import composition_table, run_composition
    from caps_rl.train.stage2 import load_stage1

    cfg = parse_key_values(argv, DEFAULTS)
    runs = [r for r in cfg["runs"].split(",") if r]
    if not runs:
        raise SystemExit("runs=RUN[,RUN...] is required (continual run directories)")
    try:
        labeller = load_stage1(cfg["labeller"]).eval() if cfg["labeller"] else None
        rows = [run_composition(r, labeller) for r in runs]
    except (CheckpointError, ValueError, OSError) as exc:
        print(f"buffer_composition.py: error: {exc}", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)
    for r in rows:
        r["labeller"] = cfg["labeller"] or "own"
    print(composition_table(rows))
    if cfg["output"]:
        with open(cfg["output"], "w", encoding="utf-8") as f:
            json.dump(rows, f, indent=1)
        print(f"wrote {cfg['output']}")
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
