"""The one place caps-rl reads and writes checkpoint files: nothing read can run code, every
failure is one line, every write is atomic.

A checkpoint is something people download and share, so loading one must never execute what it holds:

- `load_checkpoint`: a `torch.save` file read with ``torch.load(weights_only=True)``. Only tensors,
  numbers, strings, bytes, None, lists, tuples and dicts are rebuilt (configs as plain dicts, k-means
  as its centroid tensor); a pickle that names any other Python object (a class, ``os.system`` ...)
  is refused before it is built. No allow-list of extra globals is needed by any caps-rl file.
- `load_tensordict`: a memory-mapped TensorDict folder (the trainer's round data logs, the storage of
  a saved buffer) read with ``allow_pickle=False`` and read-only (``mode="r"``: a truncated file is an
  error and is never grown or written to); every entry named in its ``meta.json`` must be there.
- `reading(path, what)`: any other read (TorchRL's JSON + memmap writer and sampler dumps, a JSON
  manifest) with its failures turned into the same error.

Writes: `save_checkpoint` (torch) and `write_json_atomic` (strict JSON) write a temp file in the
target's folder, fsync it and rename it over the target; `CHECKPOINT_MARKER` is the file a round
checkpoint folder gets last, and `latest_checkpoint` the newest folder that has it.

Every failure is a `CheckpointError` (a ValueError, so the scripts' "bad input" path reports it and
exits with status 2) whose message is one line: the file, what it should have been, what is wrong.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

ZIP_MAGIC = b"PK\x03\x04"  # torch.save writes a zip archive (the default since torch 1.6)
_GLOBAL = re.compile(r"GLOBAL ([\w.]+)")


class CheckpointError(ValueError):
    """A file that cannot be loaded as what it should be; the message is one line naming the file."""

    def __init__(self, path: str | os.PathLike, what: str, problem: str) -> None:
        self.path = str(path)
        self.what = what
        self.problem = one_line(problem)
        super().__init__(f"{self.path} ({what}): {self.problem}")


def one_line(text: str, limit: int = 300) -> str:
    """``text`` as one line of at most ``limit`` characters (exception messages can span many)."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def describe(exc: BaseException) -> str:
    """A short one-line account of an exception raised while reading a file."""
    if isinstance(exc, FileNotFoundError):
        return f"a file it needs is missing: {exc.filename or exc}"
    if isinstance(exc, json.JSONDecodeError):
        return f"invalid JSON ({exc.msg}, line {exc.lineno}): truncated or not written by caps-rl"
    message = one_line(str(exc)) or "(no message)"
    return f"{type(exc).__name__}: {message}"


def check_file(path: str | os.PathLike, what: str) -> int:
    """The size of the file ``path``; CheckpointError if it is missing, not a regular file or empty."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(path, what, "no such file")
    if path.is_dir():
        raise CheckpointError(path, what, "is a directory, not a file")
    if not path.is_file():
        raise CheckpointError(path, what, "is not a regular file")
    size = path.stat().st_size
    if size == 0:
        raise CheckpointError(path, what, "empty file (0 bytes)")
    return size


def load_checkpoint(
    path: str | os.PathLike,
    *,
    what: str,
    kind: type | tuple[type, ...] = dict,
    map_location: Any = "cpu",
) -> Any:
    """The object a `torch.save` file holds, rebuilt without running any code from the file.

    what: what the file should be ("planner checkpoint", "trainer state" ...), for the message.
    kind: the type the loaded object must have (default dict).
    """
    path = Path(path)
    size = check_file(path, what)
    try:
        with open(path, "rb") as f:
            head = f.read(len(ZIP_MAGIC))
    except OSError as exc:
        raise CheckpointError(path, what, f"cannot be read: {describe(exc)}") from exc
    if head != ZIP_MAGIC:
        raise CheckpointError(
            path,
            what,
            f"not a checkpoint: not a torch.save archive ({size} bytes of something else)",
        )
    if not zipfile.is_zipfile(path):
        raise CheckpointError(
            path, what, f"truncated or corrupt: the torch.save archive ({size} bytes) has no end"
        )
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - every failure is reported as one line
        found = _GLOBAL.search(str(exc))
        if isinstance(exc, torch.serialization.pickle.UnpicklingError) and found:
            raise CheckpointError(
                path,
                what,
                f"refused: it holds a Python object ({found.group(1)}) that only a load able to "
                "run code would build; caps-rl checkpoints hold only tensors, numbers, strings, "
                "lists and dicts",
            ) from exc
        raise CheckpointError(path, what, f"truncated or corrupt: {describe(exc)}") from exc
    if not isinstance(obj, kind):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise CheckpointError(
            path, what, f"not a {what}: it holds a {type(obj).__name__}, expected a {names}"
        )
    return obj


def require_keys(obj: dict, keys: tuple[str, ...], path: str | os.PathLike, what: str) -> None:
    """CheckpointError naming the first of ``keys`` that ``obj`` (a loaded checkpoint) lacks."""
    missing = [k for k in keys if k not in obj]
    if missing:
        have = ", ".join(sorted(map(str, obj))[:8]) or "none"
        raise CheckpointError(
            path, what, f"not a {what}: no {missing[0]!r} entry (its keys: {have})"
        )


@contextlib.contextmanager
def reading(path: str | os.PathLike, what: str) -> Iterator[None]:
    """Turn any exception raised inside the block into a CheckpointError about ``path``."""
    try:
        yield
    except CheckpointError:
        raise
    except Exception as exc:  # noqa: BLE001 - every failure is reported as one line
        raise CheckpointError(path, what, f"cannot be restored: {describe(exc)}") from exc


def load_json(path: str | os.PathLike, *, what: str) -> Any:
    """A JSON file (a manifest, TorchRL's dump metadata); CheckpointError if absent or invalid."""
    path = Path(path)
    check_file(path, what)
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as exc:  # unreadable, not UTF-8, invalid JSON
        raise CheckpointError(path, what, describe(exc)) from exc


def _leaves(folder: Path, meta: dict, prefix: tuple = ()) -> Iterator[tuple]:
    """Every tensor entry a TensorDict ``meta.json`` names (nested folders included)."""
    for key, value in meta.items():
        if not isinstance(value, dict) or key.startswith("_"):
            continue
        if "dtype" in value:
            yield (*prefix, key)
        elif "type" in value:
            sub = folder / key / "meta.json"
            if sub.is_file():
                yield from _leaves(folder / key, load_json(sub, what="metadata"), (*prefix, key))


def load_tensordict(path: str | os.PathLike, *, what: str):
    """A memory-mapped TensorDict folder, read-only, pickled entries refused, every entry present."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(path, what, "no such directory")
    if not path.is_dir():
        raise CheckpointError(path, what, "not a directory")
    meta = load_json(path / "meta.json", what=f"{what} metadata")
    if not isinstance(meta, dict):
        raise CheckpointError(path / "meta.json", f"{what} metadata", "not a TensorDict meta.json")
    try:
        td = TensorDict.load_memmap(path, allow_pickle=False, mode="r")
    except Exception as exc:  # noqa: BLE001 - every failure is reported as one line
        if "Refusing to load pickled" in str(exc):
            problem = (
                "refused: it holds pickled (non-tensor) data that only a load able to run code "
                "would read; caps-rl saves only tensors here"
            )
        elif "smaller than the required mapping size" in str(exc):
            problem = f"truncated: {describe(exc)}"
        else:
            problem = f"cannot be read: {describe(exc)}"
        raise CheckpointError(path, what, problem) from exc
    have = set(td.keys(include_nested=True, leaves_only=True))
    for key in _leaves(path, meta):
        if (key if len(key) > 1 else key[0]) not in have:
            file = path.joinpath(*key[:-1], f"{key[-1]}.memmap")
            raise CheckpointError(path, what, f"the entry {'.'.join(key)!r} is missing ({file})")
    return td


def save_checkpoint(path: str | os.PathLike, checkpoint: dict[str, Any]) -> Path:
    """`torch.save` to a temp file next to `path`, fsynced, then renamed: never a half-written
    checkpoint (the one policy of every caps-rl write; `write_json_atomic` is its JSON twin)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(checkpoint, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def _json_safe(obj):
    """NaN / inf -> None (strict JSON), numpy scalars -> Python."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json_atomic(path: str, payload) -> None:
    """Write ``payload`` as strict JSON to ``path`` via a temp file in the same folder + os.replace."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp_", suffix=".json", dir=folder)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(_json_safe(payload), fh, indent=2, allow_nan=False)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; results are ordinary files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


__all__ = [
    "CheckpointError",
    "check_file",
    "describe",
    "load_checkpoint",
    "load_json",
    "load_tensordict",
    "one_line",
    "reading",
    "require_keys",
    "save_checkpoint",
    "write_json_atomic",
]


CHECKPOINT_MARKER = "COMPLETE"  # file in a checkpoint dir written last: the round is complete


def latest_checkpoint(run_dir: str) -> str | None:
    """The newest complete round checkpoint in ``run_dir/checkpoints`` (marker file present)."""
    root = os.path.join(run_dir, "checkpoints")
    if not os.path.isdir(root):
        return None
    done = [
        d
        for d in os.listdir(root)
        if d.startswith("round_") and os.path.isfile(os.path.join(root, d, CHECKPOINT_MARKER))
    ]
    if not done:
        return None
    return os.path.join(root, max(done, key=lambda d: int(d.split("_", 1)[1])))
