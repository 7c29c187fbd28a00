"""Offline CAPS: stage I, cluster ids into the buffer, stage II, checkpoint (thin: parse, call).

    python scripts/train_offline.py data=data/train_mix sampler=caps steps=2000 output=runs/caps
    python scripts/train_offline.py data=data/train_mix sampler=uniform steps=2000 output=runs/uniform

Then `python scripts/evaluate.py policy=checkpoint checkpoint=runs/caps/checkpoint.pt suite=quick`.
Samplers (configs/sampler/): caps, caps_no_agents, caps_no_agents_map, uniform, endpoint, anchor, per.
Schema: caps_rl/train/offline.py::TrainOfflineConfig. Bad values exit with status 2 naming the key.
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


@hydra.main(version_base=None, config_path=CONFIG_DIR, config_name="train_offline")
def main(cfg: DictConfig) -> None:
    from caps_rl.train.offline import train_offline

    try:
        summary = train_offline(cfg)
    except ValueError as exc:
        print(f"train_offline.py: error: {exc}", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)
    print(json.dumps(summary, indent=1, default=float))


if __name__ == "__main__":
    use_forkserver()  # workers forked from one warm server, not fresh interpreters
    main()
