"""The replay buffer of a saved continual run, read back from its checkpoint and round data logs.

A checkpoint does not copy the buffer: it records which round data log (``data/round_XXXX``) wrote
which storage slot, and the round-robin writer's later rounds overwrite earlier ones. `RunBuffer`
maps every slot of the checkpoint's buffer to the log row that holds its sample now, so tools can
read one sample, one column or the whole buffer without the trainer (the cluster gallery, the
buffer-composition table of selective capture). Reads only: nothing of the run is changed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import tensordict
import torch
from tensordict import TensorDictBase

from caps_rl.checkpoint import CHECKPOINT_MARKER, CheckpointError, latest_checkpoint
from caps_rl.config import to_config
from caps_rl.run.state import load_state, round_logs


def checkpoint_dir(run_dir: str, round_idx: int | None = None) -> str:
    """The newest complete checkpoint of ``run_dir`` (or that of round ``round_idx``)."""
    if round_idx is None:
        ck = latest_checkpoint(run_dir)
        if ck is None:
            raise CheckpointError(run_dir, "run", "no complete checkpoint (checkpoints/round_*)")
        return ck
    ck = os.path.join(run_dir, "checkpoints", f"round_{int(round_idx):04d}")
    if not os.path.isfile(os.path.join(ck, CHECKPOINT_MARKER)):
        folder = os.path.join(run_dir, "checkpoints")
        have = sorted(os.listdir(folder)) if os.path.isdir(folder) else []
        raise CheckpointError(ck, "round checkpoint", f"not there or incomplete (have: {have})")
    return ck


@dataclass
class RunBuffer:
    """The buffer of one checkpoint: ``n`` slots, their cluster ids, and where each sample lives."""

    run_dir: str
    checkpoint: str
    state: dict  # the checkpoint's trainer state (state.pt)
    config: Any  # the run's TrainConfig
    cluster_ids: torch.Tensor  # int64 [n], -1 = unlabelled
    logs: list[TensorDictBase]  # the round data logs still holding samples of the buffer
    where_log: np.ndarray  # [n] index into logs of each slot's sample (-1: none found)
    where_row: np.ndarray  # [n] its row in that log

    @property
    def n(self) -> int:
        return len(self.cluster_ids)

    @property
    def round(self) -> int:
        """The last complete round of the checkpoint."""
        return int(self.state["round"]) - 1

    def sample(self, slot: int) -> TensorDictBase:
        """The sample in storage slot ``slot`` (a copy)."""
        return self.logs[int(self.where_log[slot])][int(self.where_row[slot])].clone()

    def column(self, key: str | tuple, fill: int = -1) -> torch.Tensor:
        """One entry of every slot's sample ``[n, ...]`` in slot order (``fill`` where none)."""
        out = None
        for li, samples in enumerate(self.logs):
            sel = self.where_log == li
            if not sel.any():
                continue
            values = samples.get(key)[torch.from_numpy(self.where_row[sel])]
            if out is None:
                out = torch.full((self.n, *values.shape[1:]), fill, dtype=values.dtype)
            out[torch.from_numpy(np.flatnonzero(sel))] = values
        return out if out is not None else torch.full((self.n,), fill, dtype=torch.long)

    def samples(self) -> TensorDictBase:
        """Every sample of the buffer ``[n]`` in slot order (memory: the whole buffer)."""
        missing = np.flatnonzero(self.where_log < 0)
        if len(missing):
            raise ValueError(f"{len(missing)} slots of {self.checkpoint} have no data log row")
        parts, order = [], []
        for li, samples in enumerate(self.logs):
            sel = np.flatnonzero(self.where_log == li)
            if len(sel):
                parts.append(samples[torch.from_numpy(self.where_row[sel])].clone())
                order.append(sel)
        stacked = tensordict.cat(parts) if len(parts) > 1 else parts[0]
        inverse = np.empty(self.n, dtype=np.int64)
        inverse[np.concatenate(order)] = np.arange(self.n)
        return stacked[torch.from_numpy(inverse)]


def open_run_buffer(run_dir: str, round_idx: int | None = None) -> RunBuffer:
    """The buffer of ``run_dir``'s newest complete checkpoint (or round ``round_idx``'s)."""
    run_dir = os.path.abspath(run_dir)
    ck = checkpoint_dir(run_dir, round_idx)
    st = load_state(ck)
    cfg = to_config({**dict(st["config"]), "run_dir": run_dir, "resume": None})
    n = int(st["buffer_len"])
    where_log = np.full(n, -1, dtype=np.int64)
    where_row = np.zeros(n, dtype=np.int64)
    logs = []
    for _folder, slots, samples in round_logs(run_dir, st, cfg.buffer.capacity, ck):
        if samples is None:
            continue
        s = slots.numpy()
        keep = s < n
        where_log[s[keep]] = len(logs)  # later rounds overwrite the slots of earlier ones
        where_row[s[keep]] = np.flatnonzero(keep)
        logs.append(samples)
    ids = st["cluster_ids"].long()[:n]
    return RunBuffer(run_dir, ck, st, cfg, ids, logs, where_log, where_row)


__all__ = ["RunBuffer", "checkpoint_dir", "open_run_buffer"]
