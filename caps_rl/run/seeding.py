"""The seeding rule of a run: every phase and every episode from (run seed, round, label) alone.

Nothing a phase draws depends on what ran before it in the process, so a resumed run (a new
process that skipped the finished rounds) draws exactly what the uninterrupted run drew, and no
RNG state is checkpointed. The labels are constants here, apart from the text a run prints: the
printed line of a phase can be reworded without changing what the run draws.
"""

from __future__ import annotations

import random
import zlib

import numpy as np
import torch

from caps_rl.sim.scenarios import train_mix

EPISODE_STRIDE = 1_000_000  # meta.episode of round r, episode i = r * EPISODE_STRIDE + i
MIX_BLOCK = 100  # [episodes] train_mix is drawn in blocks of this size (keeps the ~8 % rare share)
MIX_SEED_STRIDE = 100_003  # train_mix block b of run seed s is drawn from seed s * stride + b
PHASE_SEED_STRIDE = 1_000_003

# the phase labels (seed_phase): fixed strings, whatever a run prints for the phase
COLLECT = "collect"
STAGE1 = "stage1"
STAGE2 = "stage2"
CHECKPOINT = "checkpoint"


def eval_label(suite: str) -> str:
    """The label of a round's evaluation on ``suite``."""
    return f"evaluate {suite}"


def final_eval_label(suite: str) -> str:
    """The label of the run's final evaluation on ``suite``."""
    return f"evaluate {suite} (final)"


# the stages' own seeds (stage_seed): (run seed * STAGE_SEED_STRIDE + round) * 4 + salt
STAGE_SEED_STRIDE = 1009
STAGE1_SALT = 1
STAGE2_SALT = 2
STAGE2_AFTER_UNIFORM_SALT = 3  # an offline cell's sampler part after uniform draws (deferred)


def stage_seed(seed: int, round_idx: int, salt: int) -> int:
    """The seed a stage's run config carries (its buffer draws and its model's noise)."""
    return (int(seed) * STAGE_SEED_STRIDE + int(round_idx)) * 4 + salt


def round_specs(seed: int, round_idx: int, n: int) -> list:
    """The ``train_mix`` scenarios of round ``round_idx``: episodes [r n, (r + 1) n) of the run's mix.

    The mix is drawn in blocks of MIX_BLOCK episodes (block b from seed (seed, b)), so a round of a
    few episodes still sees the rare families at their natural rate over the run, and the specs of a
    round do not depend on how many rounds the run has.
    """
    start, stop = round_idx * n, (round_idx + 1) * n
    out: list = []
    for block in range(start // MIX_BLOCK, (stop - 1) // MIX_BLOCK + 1):
        specs = train_mix(MIX_BLOCK, seed=seed * MIX_SEED_STRIDE + block)
        lo, hi = max(start - block * MIX_BLOCK, 0), min(stop - block * MIX_BLOCK, MIX_BLOCK)
        out.extend(specs[lo:hi])
    return out


def seed_phase(seed: int, round_idx: int, phase: str) -> int:
    """Seed torch, numpy and ``random`` for one phase of one round; returns the seed used.

    Every phase starts from a seed that is a function of (run seed, round, phase) alone, so what a
    phase draws does not depend on what ran before it in this process: a resumed run (a new process
    that skipped the completed rounds and built its models, logger and workers in another order)
    draws exactly what the uninterrupted run drew, and no RNG state needs to be checkpointed.
    """
    s = (int(seed) * PHASE_SEED_STRIDE + int(round_idx)) * PHASE_SEED_STRIDE + zlib.crc32(
        phase.encode()
    )
    s %= 2**63
    torch.manual_seed(s)
    np.random.seed(s % 2**32)
    random.seed(s)
    return s


__all__ = [
    "CHECKPOINT",
    "COLLECT",
    "EPISODE_STRIDE",
    "MIX_BLOCK",
    "MIX_SEED_STRIDE",
    "PHASE_SEED_STRIDE",
    "STAGE1",
    "STAGE1_SALT",
    "STAGE2",
    "STAGE2_AFTER_UNIFORM_SALT",
    "STAGE2_SALT",
    "STAGE_SEED_STRIDE",
    "eval_label",
    "final_eval_label",
    "round_specs",
    "seed_phase",
    "stage_seed",
]
