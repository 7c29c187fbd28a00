"""Benchmark CAPSPrioritizedSampler against TorchRL's RandomSampler and PrioritizedSampler (PER).

    python scripts/bench_sampler.py                       # 1M items, batch 256, 64 Zipf clusters
    python scripts/bench_sampler.py items=100000 output=bench.json

All samplers get their own full buffer of the same small TensorDict; every figure is timed for all
of them interleaved in one process (the order rotates each repeat) and the median is reported, with
each figure's ratio to RandomSampler and to PER. Config: configs/benchmark.yaml. The JSON output
holds the config, every figure (median, mean, all repeats), the ratios, the memory figure and the
issue's must-show checks. The benchmark itself is `caps_rl.bench.sampler.run(cfg)`.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from caps_rl.bench.report import write_json
from caps_rl.bench.sampler import FIGURES, format_table, run

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "configs")
__all__ = ["FIGURES", "format_table", "main", "run"]


@hydra.main(version_base=None, config_path=CONFIG_DIR, config_name="benchmark")
def main(cfg: DictConfig) -> None:
    conf = OmegaConf.to_container(cfg, resolve=True)
    output = conf.pop("output", None)
    print(f"bench_sampler: {conf}", file=sys.stderr)
    result = run(conf)
    print(format_table(result))
    if output:
        print(f"wrote {write_json(output, result)}", file=sys.stderr)


if __name__ == "__main__":
    main()
