"""The continual DAgger run of caps-rl (thin: parse, build, run).

    python scripts/continual_train.py                        # default config, <= 10 min on 2 cores
    python scripts/continual_train.py rounds=10 sampler.name=uniform collect.backend=ray

Config: configs/continual_train.yaml on the schema caps_rl/config.py::TrainConfig. An unknown key or a
wrong type exits (Hydra, status 1) naming the key; an out-of-range value or an impossible resume exits
with status 2 naming the key; both before anything is written. A resume whose checkpoint or round
data is missing, truncated or not what it should be (a pickle that would run code included) exits
with status 2 and one line naming the file, before anything in run_dir changes. SIGTERM / Ctrl-C stop at the next
safe point and exit with 128 + the signal number; a failed write (a full disk) exits with status 1
and one line; in both cases the same command resumes after the last complete round.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from caps_rl.config import ConfigError, register
from caps_rl.workers import use_forkserver

CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "configs")
EXIT_BAD_INPUT = 2
EXIT_IO_ERROR = 1

register()


def bad_input(message: str) -> None:
    print(f"continual_train.py: {message}", file=sys.stderr)
    sys.exit(EXIT_BAD_INPUT)


@hydra.main(version_base=None, config_path=CONFIG_DIR, config_name="continual_train")
def main(cfg: DictConfig) -> None:
    from caps_rl.checkpoint import CheckpointError
    from caps_rl.run.state import RunIOError
    from caps_rl.stops import StopRequested
    from caps_rl.train.trainer import ContinualTrainer

    try:
        trainer = ContinualTrainer(cfg)  # a resume reads and checks all its files here
    except ConfigError as exc:
        bad_input(f"config error: {exc}")
    except CheckpointError as exc:  # a checkpoint or round data file of the run dir is bad
        bad_input(f"error: {exc}")
    try:
        trainer.run()
    except CheckpointError as exc:
        bad_input(f"error: {exc}")
    except StopRequested as exc:  # SIGTERM / Ctrl-C: stopped cleanly, resumable
        sys.exit(exc.exit_code)
    except RunIOError as exc:  # a full disk, a failed write: nothing committed is lost
        print(f"continual_train.py: error: {exc}", file=sys.stderr)
        sys.exit(EXIT_IO_ERROR)


if __name__ == "__main__":
    use_forkserver()  # workers forked from one warm server, not fresh interpreters
    main()
