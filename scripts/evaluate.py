"""Closed-loop evaluation of a driving policy over a caps-bench suite (thin: parse, call caps_rl).

    python scripts/evaluate.py policy=expert suite=bench220 workers=2 output=results.json

Prints a table per family and overall; writes JSON (overall, families, scenarios) if output= is set.
Bad values exit with status 2 and a message naming the value and the valid ones.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from caps_rl.eval.config import register, unknown_override_keys, valid_keys
from caps_rl.workers import use_forkserver

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "configs")
EXIT_BAD_INPUT = 2

register()


@hydra.main(version_base=None, config_path=CONFIG_DIR, config_name="evaluate")
def main(cfg: DictConfig) -> None:
    from caps_rl.eval.report import evaluate

    try:
        evaluate(cfg)
    except ValueError as exc:
        print(f"evaluate.py: error: {exc}", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)


if __name__ == "__main__":
    use_forkserver()  # workers forked from one warm server, not fresh interpreters
    bad = unknown_override_keys(sys.argv[1:])
    if bad:
        print(
            f"evaluate.py: error: unknown key {bad[0]!r}; valid keys: {', '.join(valid_keys())}",
            file=sys.stderr,
        )
        sys.exit(EXIT_BAD_INPUT)
    main()
