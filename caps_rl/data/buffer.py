"""The replay buffer of caps-rl: a TorchRL `TensorDictReplayBuffer` over `LazyMemmapStorage`.

- `make_buffer`: storage on disk (memmap in a scratch directory), any TorchRL sampler, batch size.
- `add_samples`: the one way samples go in; a sample with a NaN or inf anywhere is refused and
  counted (one bad simulator state must not poison a training batch or a k-means fit).
- `save_buffer` / `load_buffer`: a buffer directory written atomically (a temp directory renamed into
  place, the previous version kept until the new one is complete), with a JSON manifest of counters
  and caps-rl metadata next to TorchRL's own `rb.dumps` layout. A buffer saved with one sampler can
  be loaded with another (train_offline reads expert data with any sampler): then only storage and
  writer are restored and the new sampler is told about every stored item as the writer would.
- `reassign_clusters`: cluster ids of every stored item rewritten in place (only the small
  `cluster_id` column is touched), then the sampler's `update_clusters` (CAPS-style samplers).

Stored items are scene TensorDicts (caps_rl.sim.scene contract) plus `expert_driven` (bool, who
drove the episode, from collection); items are 1-D indexed, slots 0..len(rb)-1 are valid.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyMemmapStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from tqdm import tqdm

from caps_rl.checkpoint import CheckpointError, load_json, load_tensordict, reading

CLUSTER_KEY = "cluster_id"
MANIFEST = "manifest.json"
RB_DIR = "rb"  # TorchRL's dumps layout inside a buffer directory
FORMAT_VERSION = 1


@dataclass
class InsertResult:
    """What `add_samples` did: the storage indices written and how many samples were refused."""

    index: torch.Tensor
    added: int
    refused: int


def make_buffer(
    capacity: int,
    *,
    sampler: Sampler | None = None,
    batch_size: int = 256,
    scratch_dir: str | os.PathLike | None = None,
) -> TensorDictReplayBuffer:
    """A memmap-backed buffer of `capacity` samples (oldest overwritten first).

    scratch_dir: where the live memmap files go (None: a fresh temporary directory). It must be
        empty or absent; the buffer's contents there are not a saved buffer (see save_buffer).
    """
    if not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"buffer capacity must be a positive int, got {capacity!r}")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"buffer batch_size must be a positive int, got {batch_size!r}")
    if scratch_dir is not None:
        scratch = Path(scratch_dir)
        if scratch.exists() and any(scratch.iterdir()):
            raise ValueError(f"scratch_dir={str(scratch)!r} is not empty")
        scratch.mkdir(parents=True, exist_ok=True)
        scratch_dir = str(scratch)
    storage = LazyMemmapStorage(capacity, scratch_dir=scratch_dir, existsok=True)
    return TensorDictReplayBuffer(
        storage=storage,
        sampler=sampler if sampler is not None else RandomSampler(),
        batch_size=batch_size,
    )


def finite_mask(samples: TensorDictBase) -> torch.Tensor:
    """[B] bool: True where every floating-point entry of the sample is finite."""
    n = samples.batch_size[0]
    ok = torch.ones(n, dtype=torch.bool, device=samples.device)
    for value in samples.values(include_nested=True, leaves_only=True):
        if value.is_floating_point():  # flatten(1), not reshape(n, -1): n may be 0
            flat = value.flatten(1) if value.dim() > 1 else value.unsqueeze(1)
            ok &= torch.isfinite(flat).all(-1)
    return ok


def add_samples(rb: TensorDictReplayBuffer, samples: TensorDictBase) -> InsertResult:
    """Extend `rb` with the finite samples of `samples` [B]; non-finite ones are refused."""
    if samples.batch_dims != 1:
        raise ValueError(
            f"samples must have one batch dim [B], got batch_size {samples.batch_size}"
        )
    ok = finite_mask(samples)
    refused = int((~ok).sum())
    good = samples[ok] if refused else samples
    if good.batch_size[0] == 0:
        return InsertResult(torch.zeros(0, dtype=torch.long), 0, refused)
    index = rb.extend(good)
    return InsertResult(torch.as_tensor(index).reshape(-1), good.batch_size[0], refused)


def stored(rb: TensorDictReplayBuffer, start: int = 0, stop: int | None = None) -> TensorDictBase:
    """Stored items [start:stop] in slot order (a copy read from the memmap)."""
    n = len(rb)
    stop = n if stop is None else min(stop, n)
    return rb.storage.get(torch.arange(start, stop))


def iter_stored(rb: TensorDictReplayBuffer, batch_size: int = 1024, keys=None):
    """(slot index [b], items [b]) chunks over the whole storage; `keys` selects entries."""
    n = len(rb)
    for start in range(0, n, batch_size):
        idx = torch.arange(start, min(start + batch_size, n))
        td = rb.storage.get(idx)
        yield idx, (td.select(*keys, strict=False) if keys is not None else td)


def stored_column(rb: TensorDictReplayBuffer, key) -> torch.Tensor:
    """One entry of every stored item [len(rb), ...] (cheap: reads only that memmap)."""
    return rb.storage._storage.get(key)[: len(rb)].clone()


# --- sampler registration --------------------------------------------------------------------------


def register_items(rb: TensorDictReplayBuffer, index: torch.Tensor | None = None) -> None:
    """Tell the sampler about stored items as the writer does (mark_update, then extend)."""
    if index is None:
        index = torch.arange(len(rb))
    if len(index) == 0:
        return
    sampler = rb.sampler
    sampler.mark_update(index, storage=rb.storage)
    sampler.extend(index)


def reassign_clusters(
    rb: TensorDictReplayBuffer,
    assign: Callable[[TensorDictBase], torch.Tensor] | Any,
    *,
    batch_size: int = 1024,
    keys=None,
    progress: bool = False,
) -> torch.Tensor:
    """Rewrite `cluster_id` of every stored item with `assign(items) -> ids [b]`, update the sampler.

    `assign` is a function or an object with `.assign(items)` (a clusterer). Returns the new ids
    (int16 [len(rb)]). The sampler's `update_clusters(index, ids)` is called when it has one.
    """
    fn = assign.assign if hasattr(assign, "assign") else assign
    keys = keys if keys is not None else getattr(assign, "keys", None)
    n = len(rb)
    ids = torch.empty(n, dtype=torch.int16)

    with tqdm(
        total=n, desc="cluster ids", unit="smp", disable=not progress, dynamic_ncols=True
    ) as bar:
        for idx, td in iter_stored(rb, batch_size, keys):
            ids[idx] = torch.as_tensor(fn(td)).reshape(-1).to(torch.int16).cpu()
            bar.update(len(idx))
    write_clusters(rb, torch.arange(n), ids)
    return ids


def write_clusters(rb: TensorDictReplayBuffer, index: torch.Tensor, ids: torch.Tensor) -> None:
    """Write `ids` into the `cluster_id` column of slots `index` and update the sampler."""
    index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
    ids = torch.as_tensor(ids).reshape(-1).to(torch.int16)
    if len(index) != len(ids):
        raise ValueError(f"{len(index)} indices for {len(ids)} cluster ids")
    if len(index) == 0:
        return
    column = rb.storage._storage.get(CLUSTER_KEY)
    column[index] = ids.to(column.dtype)
    update = getattr(rb.sampler, "update_clusters", None)
    if update is not None:
        update(index, ids)


# --- persistence -----------------------------------------------------------------------------------


def _sampler_name(sampler: Sampler) -> str:
    return f"{type(sampler).__module__}.{type(sampler).__qualname__}"


def save_buffer(
    rb: TensorDictReplayBuffer, directory: str | os.PathLike, meta: dict | None = None
) -> Path:
    """Write `rb` (storage, sampler, writer) and `meta` to `directory`, atomically.

    The new version is written to a sibling temp directory, then renamed into place; the previous
    version is renamed aside first and removed last, so a crash leaves one complete version
    (`load_buffer` also looks at the aside copy).
    """
    target = Path(directory).absolute()
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        if len(rb):
            rb.dumps(tmp / RB_DIR)
        manifest = {
            "format": FORMAT_VERSION,
            "len": len(rb),
            "capacity": rb.storage.max_size,
            "sampler": _sampler_name(rb.sampler),
            "write_count": written_total(rb),
            "meta": meta or {},
        }
        _write_json(tmp / MANIFEST, manifest)
        old = target.parent / f".{target.name}.old"
        if old.exists():
            shutil.rmtree(old)
        if target.exists():
            target.rename(old)
        tmp.rename(target)
        if old.exists():
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def _write_json(path: Path, obj: Any) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True, default=str)
        f.flush()
        os.fsync(f.fileno())


def _resolve(directory: str | os.PathLike) -> Path:
    path = Path(directory).absolute()
    if not (path / MANIFEST).is_file():
        old = path.parent / f".{path.name}.old"
        if (old / MANIFEST).is_file():  # a save crashed between its two renames
            return old
        if not path.exists():
            raise ValueError(f"buffer directory {str(path)!r} does not exist")
        raise ValueError(f"{str(path)!r} is not a caps-rl buffer directory (no {MANIFEST})")
    return path


def read_manifest(directory: str | os.PathLike) -> dict:
    """The manifest of a saved buffer (len, capacity, sampler, meta); ValueError if none or bad."""
    path = _resolve(directory) / MANIFEST
    manifest = load_json(path, what="buffer manifest")
    ok = isinstance(manifest, dict) and all(
        isinstance(manifest.get(k), int) and manifest[k] >= 0
        for k in ("len", "capacity", "write_count")
    )
    if (
        not ok
        or manifest["len"] > manifest["capacity"]
        or not isinstance(manifest.get("meta"), dict)
    ):
        raise CheckpointError(
            path,
            "buffer manifest",
            "not a caps-rl buffer manifest (len, capacity, write_count, meta)",
        )
    return manifest


def is_buffer_dir(directory: str | os.PathLike) -> bool:
    try:
        _resolve(directory)
    except ValueError:
        return False
    return True


def load_buffer(
    directory: str | os.PathLike,
    *,
    sampler: Sampler | None = None,
    batch_size: int = 256,
    capacity: int | None = None,
    scratch_dir: str | os.PathLike | None = None,
) -> tuple[TensorDictReplayBuffer, dict]:
    """A live copy of the buffer saved in `directory`, and its manifest's `meta`.

    sampler: None or one of the saved class: the saved sampler state is restored; another class:
        the sampler is told about every stored item (CAPS-style samplers read `cluster_id` then).
    capacity: default the saved capacity; another one (>= the saved items) copies them over, oldest
        first.
    scratch_dir: where the live copy's memmap files go; the saved directory is never written.
    """
    manifest = read_manifest(directory)
    cap = int(capacity or manifest["capacity"])
    rb = make_buffer(cap, sampler=sampler, batch_size=batch_size, scratch_dir=scratch_dir)
    return rb, restore_buffer(rb, directory)


def restore_buffer(rb: TensorDictReplayBuffer, directory: str | os.PathLike) -> dict:
    """Load the buffer saved in `directory` into the (empty) buffer `rb`; returns the saved `meta`.

    The storage is copied into `rb`'s own scratch memmap, so later writes to `rb` never touch the
    saved copy. Same sampler class and capacity: storage, writer and sampler state restored (what
    `rb.loads` restores, read without pickle); otherwise storage and counters are restored and the
    sampler is told about every item (`register_items`). A missing, truncated or foreign file is a
    one-line `CheckpointError` (a ValueError) naming it.
    """
    path = _resolve(directory)
    manifest = read_manifest(path)
    if manifest.get("format") != FORMAT_VERSION:
        raise ValueError(
            f"buffer format {manifest.get('format')!r} in {str(path)!r}; expected {FORMAT_VERSION}"
        )
    cap = rb.storage.max_size
    if cap < manifest["len"]:
        raise ValueError(f"capacity={cap} is smaller than the {manifest['len']} saved samples")
    if len(rb):
        raise ValueError(f"restore_buffer needs an empty buffer, this one holds {len(rb)} samples")
    if manifest["len"] == 0:
        return manifest.get("meta", {})
    scratch = getattr(rb.storage, "scratch_dir", None)
    if scratch and Path(scratch).absolute() == (path / RB_DIR / "storage").absolute():
        raise ValueError("the live buffer's scratch_dir must not be the saved storage directory")
    n = manifest["len"]
    saved = _saved_storage(path, n)
    if cap != manifest["capacity"]:  # copy the items over, oldest first, then the counters
        meta = read_writer_meta(path / RB_DIR / "writer", required=False)
        cursor = int(meta.get("cursor", n)) % manifest["capacity"]
        order = torch.arange(n) if n < manifest["capacity"] else (torch.arange(n) + cursor) % n
        with reading(path / RB_DIR / "storage", "saved buffer storage"):
            for start in range(0, n, 4096):
                rb.extend(saved[order[start : start + 4096]])
        rb.writer._write_count = manifest["write_count"]
    else:
        # not TorchRL's rb.loads / storage.loads: they unpickle `prefetch.pkl` and load the storage
        # with allow_pickle=True (a buffer directory could run code); the same state, safely:
        with reading(path / RB_DIR / "storage", "saved buffer storage"):
            rb.storage.set(torch.arange(n), saved[:n])  # another version's fields: one line too
        writer = path / RB_DIR / "writer"
        read_writer_meta(writer)
        with reading(writer, "buffer writer state"):
            rb.writer.loads(writer)
        if _sampler_name(rb.sampler) == manifest["sampler"]:
            with reading(path / RB_DIR / "sampler", "buffer sampler state"):
                rb.sampler.loads(path / RB_DIR / "sampler")
        else:
            register_items(rb)
    if len(rb) != n:
        raise CheckpointError(path, "saved buffer", f"holds {len(rb)} samples, its manifest {n}")
    return manifest.get("meta", {})


def _saved_storage(path: Path, n: int) -> TensorDictBase:
    """The saved storage of a buffer directory (read-only, no pickle), checked to hold ``n`` items."""
    storage = path / RB_DIR / "storage"
    saved = load_tensordict(storage, what="saved buffer storage")
    if saved.batch_dims < 1 or saved.batch_size[0] < n:
        raise CheckpointError(
            storage, "saved buffer storage", f"holds {saved.batch_size} items, its manifest {n}"
        )
    return saved


def read_writer_meta(writer_dir: str | os.PathLike, required: bool = True) -> dict:
    """TorchRL's writer dump in ``writer_dir`` (its JSON: cursor, write count), checked; {} if
    absent and not ``required``; a CheckpointError naming the file if missing or bad."""
    file = Path(writer_dir) / "metadata.json"
    if not required and not file.exists():
        return {}
    meta = load_json(file, what="buffer writer state")
    if not isinstance(meta, dict) or not isinstance(meta.get("cursor"), int):
        raise CheckpointError(file, "buffer writer state", "no integer 'cursor'")
    return meta


def written_total(rb: TensorDictReplayBuffer) -> int:
    """Samples ever written into `rb` (>= len(rb) once the oldest are overwritten); survives save/load."""
    return int(rb.writer._write_count)


def scratch_for(directory: str | os.PathLike) -> str:
    """A fresh scratch directory for a live buffer next to `directory` (same filesystem)."""
    parent = Path(directory).absolute().parent
    parent.mkdir(parents=True, exist_ok=True)
    return tempfile.mkdtemp(prefix=f".{Path(directory).name}.scratch-", dir=parent)


__all__ = [
    "CLUSTER_KEY",
    "InsertResult",
    "add_samples",
    "finite_mask",
    "is_buffer_dir",
    "iter_stored",
    "load_buffer",
    "make_buffer",
    "read_manifest",
    "read_writer_meta",
    "reassign_clusters",
    "register_items",
    "restore_buffer",
    "save_buffer",
    "scratch_for",
    "stored",
    "stored_column",
    "write_clusters",
    "written_total",
]
