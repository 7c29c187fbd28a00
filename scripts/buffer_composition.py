"""What the buffers of continual runs hold (issue 12's selective-capture table).

    python scripts/buffer_composition.py runs=RUN_A,RUN_B,RUN_C,RUN_D labeller=RUN_A/models/round_0003/stage1.pt
    python scripts/buffer_composition.py runs=RUN_A output=composition.json
    python scripts/buffer_composition.py runs=RUN_A fit=600x32:vq:64,2400x32:vq:64,600x32:fsq:64

Per run (its newest complete checkpoint): samples against capacity, rare-family share, family mix,
cluster entropy and perplexity. `labeller=` (a stage1.pt) re-labels every buffer with one model, so
the entropies of different runs compare; without it each run's own ids are used. `fit=` instead
fits a fresh stage I per spec (STEPSxBATCH:vq|fsq:CODES, the run's model sizes, uniform draws from
its buffer, `seed=`) and reports whether its clusters separate the rare situations (the rare-family
and critical share of the draws CAPS would make at alpha 0, 0.5, 1). Logic:
caps_rl/experiments/composition.py. A bad run dir, labeller or spec exits with status 2 naming it.
"""

from __future__ import annotations

import json
import sys

from caps_rl.cli import parse_key_values

DEFAULTS = {"runs": "", "labeller": "", "fit": "", "seed": 0, "output": ""}
EXIT_BAD_INPUT = 2


def main(argv: list[str]) -> list[dict]:
    from caps_rl.checkpoint import CheckpointError
    from caps_rl.experiments.composition import (
        alignment_table,
        composition_table,
        fit_alignment,
        parse_fit,
        run_composition,
    )
    from caps_rl.train.stage2 import load_stage1

    cfg = parse_key_values(argv, DEFAULTS)
    runs = [r for r in cfg["runs"].split(",") if r]
    if not runs:
        raise SystemExit("runs=RUN[,RUN...] is required (continual run directories)")
    fits = [f for f in str(cfg["fit"]).split(",") if f]
    try:
        if fits:
            for spec in fits:
                parse_fit(spec)  # every spec checked before the first (minutes-long) fit
            rows = [fit_alignment(r, spec, int(cfg["seed"])) for r in runs for spec in fits]
        else:
            labeller = load_stage1(cfg["labeller"]).eval() if cfg["labeller"] else None
            rows = [run_composition(r, labeller) for r in runs]
            for r in rows:
                r["labeller"] = cfg["labeller"] or "own"
    except (CheckpointError, ValueError, OSError) as exc:
        print(f"buffer_composition.py: error: {exc}", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)
    print(alignment_table(rows) if fits else composition_table(rows))
    if cfg["output"]:
        with open(cfg["output"], "w", encoding="utf-8") as f:
            json.dump(rows, f, indent=1)
        print(f"wrote {cfg['output']}")
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
