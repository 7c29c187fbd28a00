"""What buffers hold, and what clusters each stage I design would give them.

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

Scoring stage I designs offline, before any closed-loop run (`cluster_diagnostics`: sizes, what
CAPS's draws would hold at alpha 0 / 0.5 / 1, alignment with the family, critical flag and oracle):

    python scripts/buffer_composition.py data=data/train_mix_6144_s0 episodes=96 buffers=3 \
        variants=caps,caps_oracle,caps_restart summary=results/clusters/summary.json chosen=caps

`buffers` disjoint buffers of `episodes` episodes each (episodes [b x episodes, (b+1) x episodes)
of the dataset; buffer b is fitted with seed b); each variant (configs/grid.yaml `variants` or a
sampler name) fits the stage I its grid cell would train at `preset` (default bench: its whole
run's stage I steps, unless `fit=STEPSxBATCH`) on each buffer. `summary` writes the means over
the buffers per design (the rows of every fit go to `output`).
"""

from __future__ import annotations

import json
import sys

from caps_rl.cli import parse_key_values

DEFAULTS = {
    "runs": "",
    "labeller": "",
    "fit": "",
    "seed": 0,
    "output": "",
    "data": "",
    "episodes": 96,
    "buffers": 3,
    "variants": "",
    "preset": "bench",
    "summary": "",
    "chosen": "",
}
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
    from caps_rl.models.files import load_stage1
    from caps_rl.run.state import portable_path

    cfg = parse_key_values(argv, DEFAULTS, minimum={"episodes": 1, "buffers": 1})
    if cfg["data"]:
        return score_designs(cfg)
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
                r["labeller"] = portable_path(cfg["labeller"]) if cfg["labeller"] else "own"
    except (CheckpointError, ValueError, OSError) as exc:
        print(f"buffer_composition.py: error: {exc}", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)
    print(alignment_table(rows) if fits else composition_table(rows))
    if cfg["output"]:
        with open(cfg["output"], "w", encoding="utf-8") as f:
            json.dump(rows, f, indent=1)
        print(f"wrote {cfg['output']}")
    return rows


def score_designs(cfg: dict) -> list[dict]:
    """`data=`: fit every variant's stage I on `buffers` disjoint slices of the dataset."""
    import os

    from caps_rl.checkpoint import CheckpointError
    from caps_rl.data.buffer import stored
    from caps_rl.data.dataset import load_dataset, read_dataset
    from caps_rl.experiments.composition import design_summary, design_table, fit_design

    variants = [v for v in cfg["variants"].split(",") if v]
    if not variants:
        raise SystemExit("variants=NAME[,NAME...] is required with data= (grid variants)")
    steps = batch = None
    if cfg["fit"]:
        try:
            steps, batch = (int(x) for x in cfg["fit"].split("x"))
            assert steps >= 1 and batch >= 1
        except (ValueError, AssertionError):
            print(
                f"buffer_composition.py: error: fit={cfg['fit']!r}: expected STEPSxBATCH, "
                "e.g. 600x32",
                file=sys.stderr,
            )
            sys.exit(EXIT_BAD_INPUT)
    if cfg["chosen"] and cfg["chosen"] not in variants:
        print(
            f"buffer_composition.py: error: chosen={cfg['chosen']!r} is not among variants",
            file=sys.stderr,
        )
        sys.exit(EXIT_BAD_INPUT)
    n = cfg["episodes"]
    rows = []
    try:
        from caps_rl.experiments.composition import design_config

        for v in variants:
            design_config(v, cfg["preset"])  # every variant checked before the first fit
        read_dataset(cfg["data"])
        for b in range(cfg["buffers"]):
            rb, _ = load_dataset(cfg["data"], episodes=n, first=b * n)
            samples = stored(rb)
            for v in variants:
                row = fit_design(
                    samples, v, seed=b, steps=steps, batch_size=batch, preset=cfg["preset"]
                )
                row["buffer"] = {"episodes": [b * n, (b + 1) * n], "samples": len(rb)}
                rows.append(row)
                print(
                    f"{v} buffer {b}: critical lift {row['draws']['alpha_1.0']['critical_lift']:.2f}"
                    f" rare lift {row['draws']['alpha_1.0']['rare_lift']:.2f} codes "
                    f"{row['codes_used']} ({row['fit_s']:.0f} s)",
                    flush=True,
                )
            del rb, samples
    except (CheckpointError, ValueError, OSError) as exc:
        print(f"buffer_composition.py: error: {exc}", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)
    source = {
        "dataset": os.path.basename(os.path.normpath(cfg["data"])),
        "episodes_per_buffer": n,
        "buffers": cfg["buffers"],
        "preset": cfg["preset"],
        "fit": cfg["fit"] or "preset",
    }
    summary = design_summary(rows, cfg["chosen"] or None, source)
    print(design_table(summary))
    for key, obj in (("output", rows), ("summary", summary)):
        if cfg[key]:
            os.makedirs(os.path.dirname(os.path.abspath(cfg[key])), exist_ok=True)
            with open(cfg[key], "w", encoding="utf-8") as f:
                json.dump(obj, f, indent=1, sort_keys=False)
                f.write("\n")
            print(f"wrote {cfg[key]}")
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
