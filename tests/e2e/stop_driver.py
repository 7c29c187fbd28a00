"""Runs scripts/continual_train.py and sends this process a signal at a chosen point of round 1.

    python tests/e2e/stop_driver.py PHASE SIGNAL OVERRIDE...

PHASE: collect (at round 1's first sample insertion, workers mid-episode), stage1 / stage2 (at the
second optimiser step of that stage), eval (half a second into the evaluation, its workers
starting), checkpoint (at the start of the checkpoint write itself), checkpoint_write (with
state.pt half written in the checkpoint's temp folder). SIGNAL: TERM, INT or KILL. The
signal is sent from inside the run, so it lands in the phase every time; everything else is the
real script, unchanged.
"""

from __future__ import annotations

import os
import runpy
import signal
import sys
import threading
from pathlib import Path

import torch

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "continual_train.py"
TARGET_ROUND = 1
EVAL_DELAY_S = 0.5  # [s] eval workers take seconds to start: the signal lands while they run


def main() -> None:
    phase, signame, overrides = sys.argv[1], sys.argv[2], sys.argv[3:]
    signum = getattr(signal, f"SIG{signame}")
    fired = threading.Event()

    def fire() -> None:
        if not fired.is_set():
            fired.set()
            print(f"stop_driver: SIG{signame} in {phase}", flush=True)
            os.kill(os.getpid(), signum)

    from caps_rl.train import stage1, stage2
    from caps_rl.train.trainer import ContinualTrainer

    def in_round(trainer) -> bool:
        return trainer.round == TARGET_ROUND

    if phase == "collect":
        insert = ContinualTrainer.insert

        def patched(self, samples):
            if in_round(self):
                fire()
            return insert(self, samples)

        ContinualTrainer.insert = patched
    elif phase in ("stage1", "stage2"):
        module = stage1 if phase == "stage1" else stage2
        step = module.clip_and_step
        calls = {"n": 0}
        target = ContinualTrainer.stage1 if phase == "stage1" else ContinualTrainer.stage2

        def patched_step(model, optimizer, grad_clip):
            calls["n"] += 1
            if calls["n"] == 2:
                fire()
            return step(model, optimizer, grad_clip)

        def patched_stage(self, r):
            module.clip_and_step = patched_step if in_round(self) else step
            try:
                return target(self, r)
            finally:
                module.clip_and_step = step

        setattr(ContinualTrainer, phase, patched_stage)
    elif phase == "eval":
        evaluate = ContinualTrainer.evaluate

        def patched(self, r, *args, **kwargs):
            if in_round(self):
                threading.Timer(EVAL_DELAY_S, fire).start()
            return evaluate(self, r, *args, **kwargs)

        ContinualTrainer.evaluate = patched
    elif phase == "checkpoint":
        save = ContinualTrainer.save_checkpoint

        def patched(self):
            if self.round - 1 == TARGET_ROUND:  # self.round is already the next round here
                fire()
            return save(self)

        ContinualTrainer.save_checkpoint = patched
    elif phase == "checkpoint_write":  # half of state.pt written, then the signal (SIGKILL)
        import io

        from caps_rl.run.state import STATE_FILE
        from caps_rl.train import checkpointing  # where state.pt is written

        atomic_save = checkpointing.save_checkpoint

        def patched(path, obj):
            path = Path(path)
            if path.name == STATE_FILE and f"_round_{TARGET_ROUND:04d}_" in str(path):
                buf = io.BytesIO()
                torch.save(obj, buf)
                with open(path.with_name(f".{path.name}.tmp-{os.getpid()}"), "wb") as f:
                    f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
                    f.flush()
                fire()
            return atomic_save(path, obj)

        checkpointing.save_checkpoint = patched
    else:
        raise SystemExit(f"stop_driver: unknown phase {phase!r}")
    sys.argv = [str(SCRIPT), *overrides]
    runpy.run_path(str(SCRIPT), run_name="__main__")


if __name__ == "__main__":
    main()
