"""The cluster gallery of a continual run: one self-contained HTML page (the paper's Fig. 2).

    python scripts/clusters.py run_dir=runs/continual
    python scripts/clusters.py run_dir=runs/continual round=1 examples=8 output=clusters.html

Every live cluster of the run's newest complete checkpoint (or `round`), largest first: count,
share, sampling probability, family mix and a row of bird's-eye examples. Logic:
caps_rl/experiments/gallery.py. A bad run dir exits with status 2 and one line naming it.
"""

from __future__ import annotations

import sys

from caps_rl.cli import parse_key_values

DEFAULTS = {"run_dir": "", "round": -1, "examples": 6, "output": "", "plans": 1}
EXIT_BAD_INPUT = 2


def main(argv: list[str]) -> dict:
    from caps_rl.experiments.gallery import cluster_gallery

    cfg = parse_key_values(argv, DEFAULTS, minimum={"round": -1, "examples": 0, "plans": 0})
    if not cfg["run_dir"]:
        raise SystemExit("run_dir=RUN is required (a continual run directory)")
    try:
        res = cluster_gallery(
            cfg["run_dir"],
            cfg["output"] or None,
            None if cfg["round"] < 0 else cfg["round"],
            cfg["examples"],
            bool(cfg["plans"]),
        )
    except ValueError as exc:
        print(f"clusters.py: error: {exc}", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)
    print(f"{len(res['clusters'])} live clusters of round {res['round']}: wrote {res['html']}")
    return res


if __name__ == "__main__":
    main(sys.argv[1:])
