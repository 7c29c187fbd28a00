"""Collect expert-driven episodes of a suite into a TorchRL buffer directory (thin: parse, call).

    python scripts/collect.py suite=train_mix episodes=300 workers=2 output=data/train_mix

Re-running the same command continues where it stopped (the buffer is saved atomically every
`save_every` episodes); a non-empty output that is not this collection needs overwrite=true.
Schema: caps_rl/train/offline.py::CollectRunConfig. Bad values exit with status 2 naming the key.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from caps_rl.train.offline import register
from caps_rl.workers import use_forkserver

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "configs")
EXIT_BAD_INPUT = 2

register()


@hydra.main(version_base=None, config_path=CONFIG_DIR, config_name="collect")
def main(cfg: DictConfig) -> None:
    from caps_rl.train.offline import collect_dataset

    try:
        summary = collect_dataset(cfg)
    except ValueError as exc:
        print(f"collect.py: error: {exc}", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)
    print(json.dumps(summary, indent=1, default=str))


if __name__ == "__main__":
    use_forkserver()  # workers forked from one warm server, not fresh interpreters
    main()
