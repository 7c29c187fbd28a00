"""The benchmark grid and its report (thin: parse, call caps_rl.experiments).

    python scripts/benchmark.py preset=bench samplers=[uniform,endpoint,anchor,per,caps] seeds=[0,1,2]
    python scripts/benchmark.py report preset=bench        # docs/results.md from results/bench/*.json
                                                           # and the offline_<n> presets' (scale)

Config: configs/grid.yaml on caps_rl/experiments/grid.py::GridConfig, key=value overrides. Every cell
is cached: a re-run skips finished cells and resumes an interrupted one. Bad values exit with status 2
naming the key; SIGTERM or Ctrl-C stops a cell at once (never inside a file it writes) and exits with
128 + the signal number.
"""

from __future__ import annotations

import sys

from caps_rl.config import ConfigError
from caps_rl.workers import use_forkserver

EXIT_BAD_INPUT = 2


def main(argv: list[str]) -> None:
    from caps_rl.experiments.grid import load_grid_config, run_grid
    from caps_rl.experiments.report import write_report
    from caps_rl.experiments.scale import HOST_PRESET, write_scale
    from caps_rl.stops import StopRequested

    try:
        grid = load_grid_config(argv)
    except ConfigError as exc:
        print(f"benchmark.py: config error: {exc}", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)
    if grid.action == "run":
        try:
            run_grid(grid)
        except ConfigError as exc:  # a cell's continual_train config (preset, variant overrides)
            print(f"benchmark.py: config error: {exc}", file=sys.stderr)
            sys.exit(EXIT_BAD_INPUT)
        except StopRequested as exc:  # SIGTERM / Ctrl-C inside a cell: the same command resumes it
            print(f"benchmark.py: {exc}; the same command resumes the grid", file=sys.stderr)
            sys.exit(exc.exit_code)
    # the continual report also carries the data-scale study of the offline presets
    appendix = write_scale(grid.results_dir, grid.docs) if grid.preset == HOST_PRESET else []
    write_report(grid.results_dir, grid.preset, grid.docs, appendix)
    print(f"wrote {grid.docs}")


if __name__ == "__main__":
    use_forkserver()  # workers forked from one warm server, not fresh interpreters
    main(sys.argv[1:])
