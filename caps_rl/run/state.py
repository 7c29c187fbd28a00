"""The run directory's layout and the trainer state in it, read and written safely.

Layout (``ContinualTrainer``)::

    run_dir/
      buffer/                       live memmap storage of the replay buffer (scratch)
      data/round_XXXX/              slots.pt + samples/: what round XXXX inserted (immutable log)
      checkpoints/round_XXXX/       state.pt + COMPLETE (written last: the round is complete)
      models/round_XXXX/            planner.pt, stage1.pt (small; kept; W&B artifacts)
      eval/round_XXXX.json          suite results; eval/videos/ GIFs of failed episodes
      wandb/                        the offline W&B run(s)
      summary.json                  what the printed summary says

Every write goes through a temp name renamed into place, so whatever still has a temp name after a
crash was never committed (``remove_leftovers``). A state holds no RNG state (``seeding``): the
buffer is rebuilt from the round data logs its ``data_rounds`` name (``round_logs``).
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from caps_rl.checkpoint import CheckpointError, load_checkpoint, load_tensordict, require_keys

STATE_FILE = "state.pt"
DATA_DIR = "data"  # run_dir/data/round_XXXX: the samples a round inserted (immutable memmap log)
STATE_VERSION = 2  # 2: no RNG state (phases are seeded, see seed_phase)
SPACE_MARGIN = 8 * 2**20  # [bytes] kept free beyond a write's own size (JSON, W&B, metadata)


# config keys that must not change when a run is resumed (they shape the state that is loaded)
FROZEN_KEYS = ("buffer", "sampler", "model", "seed")


REPO_ROOT = Path(__file__).resolve().parents[2]
RUN_FOLDERS = ("models", "checkpoints")  # folders only a run dir has: where a path enters a run


def portable_path(path: str | os.PathLike, repo: Path = REPO_ROOT) -> str:
    """How an output meant for committing names a run or a file: relative to the repo when it is
    inside it, else from its runs folder on (``<runs folder>/<run>[/models/...]``), never the
    absolute path of the machine that wrote it."""
    p = Path(os.path.abspath(path))
    try:
        return str(p.relative_to(repo.resolve()))
    except ValueError:
        pass
    parts = p.parts
    for i in range(len(parts) - 1, 1, -1):
        if parts[i] in RUN_FOLDERS:
            return str(Path(*parts[i - 2 :]))
    return str(Path(*parts[-2:]))


class RunIOError(RuntimeError):
    """A write of the run failed (a full disk, a read-only folder); the message is one line that
    names the file, and the last complete checkpoint is intact."""


def check_free_space(folder: str, nbytes: int, what: str) -> None:
    """Raise ENOSPC before a write of ``nbytes`` into ``folder`` that the disk cannot hold.

    Memory-mapped writes (the live buffer, the round data logs) do not fail with an error on a full
    disk: the kernel kills the process with SIGBUS. Checking first turns that into an error.
    """
    free = shutil.disk_usage(folder).free
    if free < nbytes + SPACE_MARGIN:
        raise OSError(
            errno.ENOSPC,
            f"No space left on device: {what} needs {nbytes / 2**20:.1f} MiB "
            f"(+ {SPACE_MARGIN / 2**20:.0f} MiB margin), {free / 2**20:.1f} MiB free",
            folder,
        )


def is_write_failure(exc: BaseException) -> bool:
    """An OSError, or torch.save's RuntimeError for a failed file write."""
    return isinstance(exc, OSError) or (
        isinstance(exc, RuntimeError) and "write" in str(exc) and "file" in str(exc)
    )


def is_leftover(name: str) -> bool:
    """A temp file or folder of an interrupted atomic write (``.tmp_*``, ``*.tmp-<pid>``)."""
    return name.startswith(".tmp") or ".tmp-" in name


def remove_leftovers(run_dir: str) -> list[str]:
    """Remove the half-written pieces a killed run left in its run dir; returns their paths.

    Every write of the trainer goes through a temp name renamed into place, so whatever still has a
    temp name was never committed. W&B's own folder is W&B's business and is not touched.
    """
    removed = []
    for root, dirs, files in os.walk(run_dir):
        if os.path.abspath(root) == os.path.join(os.path.abspath(run_dir), "wandb"):
            dirs[:] = []
            continue
        for name in [d for d in dirs if is_leftover(d)]:
            shutil.rmtree(os.path.join(root, name), ignore_errors=True)
            removed.append(os.path.join(root, name))
            dirs.remove(name)
        for name in files:
            if is_leftover(name):
                os.remove(os.path.join(root, name))
                removed.append(os.path.join(root, name))
    return removed


def plain(obj: Any) -> Any:
    """``obj`` with numpy scalars and arrays turned into Python numbers and lists (recursively), so
    a checkpoint holds only what ``torch.load(weights_only=True)`` accepts."""
    if isinstance(obj, Mapping):
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj


def fsync_dir(path: str) -> None:
    """Make a folder's new entries (a renamed-in file or folder) durable; best effort."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def frozen_models(old: Any, new: Any) -> tuple[Any, Any]:
    """The ``model`` keys a resume compares: a run saved before FSQ existed has no ``quantizer`` (it
    was ``vq``), and the FSQ settings count only when both runs use ``quantizer=fsq``."""
    if not isinstance(old, Mapping) or not isinstance(new, Mapping):
        return old, new
    # keys added later, at the values every run had before they existed
    added = {"quantizer": "vq", "stage1_future": "hindsight", "conditional": False}
    old, new = {**added, **old}, dict(new)
    if isinstance(old.get("vq"), Mapping):
        old["vq"] = {"restart": "recent", "dead_after_samples": 0, **old["vq"]}
    for name in ("fsq", "rvq"):  # a quantiser's settings count only when both runs use it
        if old["quantizer"] != name or new["quantizer"] != name:
            old.pop(name, None)
            new.pop(name, None)
    return old, new


def diff_frozen(old: Mapping, new: Mapping, prefix: str = "") -> str | None:
    """The first dotted key whose value differs between two nested config dicts."""
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        name = f"{prefix}{key}"
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            sub = diff_frozen(a, b, name + ".")
            if sub:
                return sub
        elif a != b and not (
            isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and list(a) == list(b)
        ):
            return name
    return None


# what a trainer state.pt must hold to be read at all (the rest is checked as it is restored)
STATE_KEYS = ("version", "round", "config", "counters", "data_rounds", "buffer_len", "cluster_ids")


def load_state(checkpoint_dir: str) -> dict:
    """``state.pt`` of a round checkpoint, read with ``caps_rl.checkpoint.load_checkpoint``
    (weights_only: nothing in it runs); CheckpointError (one line) if it is not a trainer state."""
    path = os.path.join(checkpoint_dir, STATE_FILE)
    what = "trainer state"
    st = load_checkpoint(path, what=what)
    require_keys(st, STATE_KEYS, path, what)
    if st["version"] != STATE_VERSION:
        raise CheckpointError(
            path, what, f"state version {st['version']!r}; this caps-rl reads {STATE_VERSION}"
        )
    if not isinstance(st["config"], Mapping) or not isinstance(st["data_rounds"], Mapping):
        raise CheckpointError(path, what, "its config or data_rounds is not a dict")
    return st


def round_logs(run_dir: str, st: Mapping, capacity: int, checkpoint_dir: str | None = None):
    """(folder, slots, samples) of every round data log of ``run_dir`` that the buffer of the
    trainer state ``st`` still holds samples of, each read safely (weights_only slots, read-only
    pickle-free memmap) and checked; samples is None for a round that inserted nothing.
    ``checkpoint_dir``: the checkpoint ``st`` is from (named when a log it needs is missing)."""
    cap = capacity
    for r in sorted(int(k) for k in st["data_rounds"]):
        folder = os.path.join(run_dir, DATA_DIR, f"round_{r:04d}")
        w0, w1 = st["data_rounds"][r]
        if not os.path.isdir(folder):
            if w1 > st["counters"]["samples_written"] - cap and w1 > w0:
                raise CheckpointError(
                    folder,
                    f"round {r} data",
                    f"missing: samples of round {r} are in the buffer of {checkpoint_dir}",
                )
            continue
        path = os.path.join(folder, "slots.pt")
        slots = load_checkpoint(path, what=f"round {r} data slots", kind=torch.Tensor)
        if (
            slots.ndim != 1
            or slots.dtype != torch.long
            or (len(slots) and not (0 <= int(slots.min()) and int(slots.max()) < cap))
        ):
            raise CheckpointError(
                path, f"round {r} data slots", f"not a 1-D int64 tensor of slots in [0, {cap})"
            )
        samples = None
        if len(slots):
            samples = load_tensordict(
                os.path.join(folder, "samples"), what=f"round {r} data samples"
            )
            if samples.batch_dims != 1 or samples.batch_size[0] != len(slots):
                raise CheckpointError(
                    os.path.join(folder, "samples"),
                    f"round {r} data samples",
                    f"holds {list(samples.batch_size)} samples, its slots.pt {len(slots)}",
                )
        yield folder, slots, samples
