"""A fixed dataset: expert-labelled episodes of one suite, built once in immutable shards, read back
as one TorchRL buffer (whole, or its first ``episodes`` episodes).

Why shards: a 250k-sample dataset is about 10 GB; saving it whole every few episodes (what a single
buffer directory would need to be crash-safe) would copy it hundreds of times. A shard holds
``shard_episodes`` consecutive episodes in episode-id order and is written once, atomically, when
its last episode is in; a crash costs at most the shard in progress, and a re-run of the same
command continues with the first shard that is missing. Episode ids order everything (slots,
shards, prefixes), so the same command gives the same samples bit for bit with any worker count,
and the first ``n`` episodes of a large dataset are a dataset of their own (the ladder of
``scripts/collect.py`` builds the largest rung once; the smaller rungs are its prefixes).

Layout of a dataset directory::

    dataset.json          the manifest (DATASET_KIND, FORMAT): what was collected (``key``), by
                          which simulation (``sim``), and one entry per finished shard: its episodes,
                          samples, dropped episodes, per-family counts, bytes and build seconds
    shards/00000/         a saved buffer (caps_rl.data.buffer.save_buffer) of episodes 0..S-1
    shards/00001/         episodes S..2S-1, ...

``dataset_info(path, episodes)`` gives the manifest figures of a prefix without reading a sample;
``load_dataset(path, episodes=...)`` copies the prefix into one live buffer (any sampler).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import highway_env
import torch
from tensordict import TensorDictBase
from torchrl.data import RandomSampler, TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.samplers import Sampler

from caps_rl.checkpoint import CheckpointError, load_json, load_tensordict, reading
from caps_rl.data.buffer import (
    CLUSTER_KEY,
    _saved_storage,
    add_samples,
    finite_mask,
    is_buffer_dir,
    load_buffer,
    make_buffer,
    read_manifest,
    register_items,
    save_buffer,
)
from caps_rl.data.collect import CollectStats, EpisodeCollector
from caps_rl.sim.scenarios import FAMILIES, RARE_FAMILIES

DATASET_KIND = "caps-rl-dataset"
FORMAT = 1
MANIFEST = "dataset.json"
SHARDS = "shards"
ENV_RAISED = (
    "env raised"  # EpisodeResult.error of an episode whose simulator raised (deterministic)
)
RETRIES = 3  # collection passes over a shard's episodes that lost frames (not deterministic)
REPO_ROOT = Path(__file__).resolve().parents[2]
SIM_DIR = Path(__file__).resolve().parents[1] / "sim"


@dataclass
class Shard:
    """One finished shard: episodes [start, stop) of the dataset, as the manifest records it."""

    index: int
    start: int
    stop: int
    samples: int
    refused: int = 0
    dropped: dict[str, str] = field(default_factory=dict)  # episode id -> why
    families: dict[str, list[int]] = field(default_factory=dict)  # family -> [episodes, samples]
    critical: int = 0  # samples whose expert plan is critical
    bytes: int = 0
    build_s: float = 0.0

    @property
    def name(self) -> str:
        return f"{self.index:05d}"


def simulation_id() -> dict:
    """What made the samples: the repo commit (and whether the tree was dirty), a hash of the
    simulation's sources (``caps_rl/sim``) and highway-env's version. A resume must match ``sha``."""
    digest = hashlib.sha256()
    for path in sorted(SIM_DIR.glob("*.py")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())

    def git(*args: str) -> str:
        try:
            out = subprocess.run(
                ["git", *args], cwd=REPO_ROOT, capture_output=True, text=True, check=False
            )
        except OSError:
            return ""
        return out.stdout.strip() if out.returncode == 0 else ""

    return {
        "commit": git("rev-parse", "HEAD") or None,
        "dirty": bool(git("status", "--porcelain", "--", "caps_rl/sim")),
        "sha256": digest.hexdigest()[:16],
        "highway_env": getattr(highway_env, "__version__", "unknown"),
    }


def is_dataset_dir(path: str | os.PathLike) -> bool:
    return (Path(path) / MANIFEST).is_file()


def read_dataset(path: str | os.PathLike) -> dict:
    """The manifest of a dataset directory; CheckpointError (a ValueError) naming it if bad."""
    file = Path(path) / MANIFEST
    manifest = load_json(file, what="dataset manifest")
    if (
        not isinstance(manifest, dict)
        or manifest.get("kind") != DATASET_KIND
        or not isinstance(manifest.get("shards"), list)
        or not isinstance(manifest.get("key"), dict)
    ):
        raise CheckpointError(file, "dataset manifest", f"not a {DATASET_KIND} manifest")
    if manifest.get("format") != FORMAT:
        raise CheckpointError(
            file, "dataset manifest", f"format {manifest.get('format')!r}; expected {FORMAT}"
        )
    return manifest


def _shards(manifest: dict) -> list[Shard]:
    return [Shard(**s) for s in manifest["shards"]]


def _write_manifest(path: Path, manifest: dict) -> None:
    """Atomically: a temp file, fsynced, renamed over the old manifest."""
    tmp = path / f".{MANIFEST}.tmp"
    with open(tmp, "w") as f:
        json.dump(manifest, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path / MANIFEST)


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def dataset_info(path: str | os.PathLike, episodes: int | None = None) -> dict:
    """The manifest figures of the dataset's first ``episodes`` episodes (None: all it holds):
    episodes and samples (in total and per family), rare episodes per family, critical samples,
    bytes and build seconds (a partial last shard counts whole for bytes and seconds)."""
    manifest = read_dataset(path)
    shards = _shards(manifest)
    held = shards[-1].stop if shards else 0
    n = held if episodes is None else int(episodes)
    if n < 1 or n > held:
        raise ValueError(
            f"episodes={n}: the dataset {str(path)!r} holds episodes 0..{held - 1} "
            f"({manifest['key'].get('episodes')} planned)"
        )
    used = [s for s in shards if s.start < n]
    if used[-1].stop > n:  # a prefix that ends inside a shard: read the shard's episode ids
        return _info_from_samples(path, manifest, used, n)
    families: dict[str, list[int]] = {}
    for s in used:
        for f, (e, k) in s.families.items():
            families.setdefault(f, [0, 0])
            families[f][0] += e
            families[f][1] += k
    return _info(manifest, used, n, families, sum(s.critical for s in used), RARE_FAMILIES)


def _info(manifest, used, n, families, critical, rare_families) -> dict:
    samples = sum(k for _, k in families.values())
    return {
        "episodes": n - sum(len(s.dropped) for s in used if s.stop <= n),
        "episodes_planned": n,
        "samples": samples,
        "critical_samples": critical,
        "families": {f: {"episodes": e, "samples": k} for f, (e, k) in sorted(families.items())},
        "rare_episodes": {f: families.get(f, [0, 0])[0] for f in rare_families},
        "bytes": sum(s.bytes for s in used),
        "build_s": sum(s.build_s for s in used),
        "shards": len(used),
        "key": manifest["key"],
        "sim": manifest["sim"],
    }


def _family_counts(samples: TensorDictBase) -> dict[str, list[int]]:
    """family -> [episodes, samples] of a set of samples (``meta.family``, ``meta.episode``)."""
    fam, ep = samples["meta", "family"].long(), samples["meta", "episode"].long()
    out = {}
    for i, f in enumerate(FAMILIES):
        rows = fam == i
        if bool(rows.any()):
            out[f] = [int(torch.unique(ep[rows]).numel()), int(rows.sum())]
    return out


def _info_from_samples(path, manifest, used, n) -> dict:
    families: dict[str, list[int]] = {}
    critical = 0
    for s in used:
        td = _shard_samples(
            path, s, n, keys=[("meta", "episode"), ("meta", "family"), ("meta", "critical")]
        )
        critical += int(td["meta", "critical"].sum())
        for f, (e, k) in _family_counts(td).items():  # episodes do not span shards
            families.setdefault(f, [0, 0])
            families[f][0] += e
            families[f][1] += k
    return _info(manifest, used, n, families, critical, RARE_FAMILIES)


def _shard_samples(path, shard: Shard, stop: int, keys=None, first: int = 0) -> TensorDictBase:
    """The shard's samples of episodes in [first, stop) (read-only memory map; ``keys`` selects)."""
    folder = Path(path) / SHARDS / shard.name
    n = read_manifest(folder)["len"]
    with reading(folder, "dataset shard"):
        td = _saved_storage(folder, n)[:n]
        if keys is not None:
            td = td.select(*keys)
        if shard.stop > stop or shard.start < first:
            episode = td["meta", "episode"]
            td = td[(episode < stop) & (episode >= first)]
    return td


def load_dataset(
    path: str | os.PathLike,
    *,
    episodes: int | None = None,
    sampler: Sampler | None = None,
    batch_size: int = 256,
    scratch_dir: str | os.PathLike | None = None,
    first: int = 0,
) -> tuple[TensorDictReplayBuffer, dict]:
    """A live buffer holding the dataset's first ``episodes`` episodes (None: all), in slot order =
    episode-id order, and their ``dataset_info``; with ``first`` > 0, the ``episodes`` episodes
    from id ``first`` on (a disjoint slice: another buffer of the same size) and their counts. A
    buffer directory of an older ``collect.py`` loads as it was saved (``episodes`` must then be
    None). The dataset is never written."""
    if not is_dataset_dir(path):
        if is_buffer_dir(path):
            if episodes is not None:
                raise ValueError(
                    f"episodes={episodes}: {str(path)!r} is a single buffer directory, not a "
                    "sharded dataset; it loads only whole"
                )
            rb, meta = load_buffer(
                path, sampler=sampler, batch_size=batch_size, scratch_dir=scratch_dir
            )
            return rb, {"samples": len(rb), "key": meta.get("key", {}), "legacy_buffer": True}
        raise ValueError(f"{str(path)!r} is not a dataset directory (no {MANIFEST})")
    if first:
        if episodes is None:
            raise ValueError(f"first={first} needs episodes (the slice's length)")
        return _load_slice(path, first, int(episodes), sampler, batch_size, scratch_dir)
    info = dataset_info(path, episodes)
    manifest = read_dataset(path)
    n = info["episodes_planned"]
    rb = _fill(path, manifest, 0, n, sampler, batch_size, scratch_dir)
    if len(rb) != info["samples"]:
        raise CheckpointError(
            Path(path), "dataset", f"holds {len(rb)} samples, its manifest {info['samples']}"
        )
    return rb, info


FLAT_SUFFIX = ".flat"  # <dataset>.flat: all its samples as one memory map, built once
FLAT_SOURCE = "source.json"  # the dataset manifest the flat copy was made from


def flat_path(path: str | os.PathLike) -> Path:
    return Path(str(Path(path).absolute()) + FLAT_SUFFIX)


def flat_dataset(path: str | os.PathLike, log: Callable[[str], None] = print) -> TensorDictBase:
    """Every sample of the dataset, in episode-id order, as one memory-mapped TensorDict.

    Built once beside the dataset (``<dataset>.flat``, as large as the dataset; a temp directory
    renamed into place, so two cells starting together build it at most twice and keep one) and
    rebuilt when the dataset's manifest changes (a build continued). Every rung is a prefix of it,
    so the cells reading one dataset share one copy in the page cache instead of a copy each.
    """
    path = Path(path)
    manifest = read_dataset(path)
    source = json.dumps(manifest, sort_keys=True, default=str)
    flat = flat_path(path)
    if (flat / FLAT_SOURCE).is_file() and (flat / FLAT_SOURCE).read_text() != source:
        shutil.rmtree(flat)  # the dataset grew since (a continued build)
    if not (flat / FLAT_SOURCE).is_file():
        t0 = time.perf_counter()
        for old in flat.parent.glob(f"{flat.name}.tmp-*"):  # a build whose process was killed
            if not _alive(old.name.rpartition("-")[2]):
                shutil.rmtree(old, ignore_errors=True)
        tmp = flat.with_name(f"{flat.name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        stop = _shards(manifest)[-1].stop if manifest["shards"] else 0
        try:
            _fill(path, manifest, 0, stop, None, 1, tmp)
            (tmp / FLAT_SOURCE).write_text(source)
            os.rename(tmp, flat)
        except OSError:  # another process renamed its copy first: that one is the same
            if not (flat / FLAT_SOURCE).is_file():
                raise
        finally:  # a stop or an error mid-build leaves no half copy (as large as the dataset)
            shutil.rmtree(tmp, ignore_errors=True)
        log(f"[dataset] flat copy {flat} built in {time.perf_counter() - t0:.0f} s")
    return load_tensordict(flat, what="flat dataset copy")


def _alive(pid: str) -> bool:
    try:
        os.kill(int(pid), 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:  # another user's process
        return True
    return True


def load_dataset_view(
    path: str | os.PathLike,
    *,
    episodes: int | None = None,
    sampler: Sampler | None = None,
    batch_size: int = 256,
    log: Callable[[str], None] = print,
) -> tuple[TensorDictReplayBuffer, dict]:
    """`load_dataset`'s buffer, samples for samples, without a copy of its own: a TorchRL
    `TensorStorage` over the first samples of `flat_dataset` (read through its memory map) with
    a private ``cluster_id`` column in memory, the only one a cell writes. For datasets larger
    than the page cache read by several cells at once (the 6,144 rung, 16.6 GB, on 24 GB)."""
    info = dataset_info(path, episodes)
    n = info["samples"]
    view = flat_dataset(path, log)[:n]
    view.set(CLUSTER_KEY, view.get(CLUSTER_KEY).clone())  # in memory: the dataset stays as built
    rb = TensorDictReplayBuffer(
        storage=TensorStorage(view),
        sampler=sampler if sampler is not None else RandomSampler(),
        batch_size=batch_size,
    )
    register_items(rb)
    return rb, info


def _load_slice(path, first: int, episodes: int, sampler, batch_size, scratch_dir):
    """Episodes [first, first + episodes) as one live buffer, and their counts."""
    manifest = read_dataset(path)
    stop = first + episodes
    held = _shards(manifest)[-1].stop if manifest["shards"] else 0
    if first < 0 or episodes < 1 or stop > held:
        raise ValueError(
            f"episodes {first}..{stop - 1}: the dataset {str(path)!r} holds episodes 0..{held - 1}"
        )
    rb = _fill(path, manifest, first, stop, sampler, batch_size, scratch_dir)
    return rb, {"samples": len(rb), "first": first, "episodes_planned": episodes}


def _fill(path, manifest, first: int, stop: int, sampler, batch_size, scratch_dir):
    """A live buffer of exactly the samples of episodes [first, stop), in episode-id order."""
    parts = [
        _shard_samples(path, s, stop, first=first)
        for s in _shards(manifest)
        if s.stop > first and s.start < stop
    ]
    rb = make_buffer(
        max(sum(p.batch_size[0] for p in parts), 1),
        sampler=sampler,
        batch_size=batch_size,
        scratch_dir=scratch_dir,
    )
    for td in parts:
        for start in range(0, td.batch_size[0], 4096):
            rb.extend(td[start : start + 4096])
    return rb


# --- building ------------------------------------------------------------------------------------


def build_dataset(
    out: str | os.PathLike,
    specs: Sequence[Any],
    key: dict,
    *,
    collect_cfg: Any,
    shard_episodes: int,
    env_kwargs: dict | None = None,
    config: dict | None = None,
    overwrite: bool = False,
    max_samples: int | None = None,
    log: Callable[[str], None] = print,
) -> dict:
    """Collect ``specs`` (episode id = position) into the dataset directory ``out``, shard by
    shard; continue a partial build with the same ``key`` and simulation. Returns the summary.

    collect_cfg: a ``CollectorConfig`` (beta 1: the expert drives every episode).
    max_samples: stop with an error once the dataset would exceed this many samples.
    Raises ValueError (naming ``output``) for a directory that holds something else.
    """
    out = Path(out).absolute()
    sim = simulation_id()
    shards: list[Shard] = []
    resumed = False
    if out.exists() and any(out.iterdir()) and not overwrite:
        if not is_dataset_dir(out):
            raise ValueError(
                f"output: {str(out)!r} exists and is not empty (not a collection); pass "
                "overwrite=true to replace it or choose another output"
            )
        manifest = read_dataset(out)
        if manifest["key"] != key:
            raise ValueError(
                f"output: {str(out)!r} exists and is not empty (a collection with another "
                "config); pass overwrite=true to replace it or choose another output"
            )
        if manifest["sim"]["sha256"] != sim["sha256"]:
            raise ValueError(
                f"output: {str(out)!r} was built by another simulation (caps_rl/sim "
                f"{manifest['sim']['sha256']} at commit {manifest['sim']['commit']}, this checkout "
                f"{sim['sha256']}): continue it from a worktree at that commit, or overwrite=true"
            )
        shards = _shards(manifest)
        for shard in shards:  # every finished shard is readable before anything is written
            _shard_samples(out, shard, shard.stop)
        resumed = True
    elif out.exists() and overwrite:
        shutil.rmtree(out)
    (out / SHARDS).mkdir(parents=True, exist_ok=True)
    manifest = {
        "kind": DATASET_KIND,
        "format": FORMAT,
        "key": key,
        "sim": sim if not resumed else read_dataset(out)["sim"],
        "shard_episodes": shard_episodes,
        "config": config or {},
        "shards": [vars(s) for s in shards],
    }
    if not resumed:
        _write_manifest(out, manifest)
    for stale in (out / SHARDS).iterdir():  # a shard whose save was cut off: not in the manifest
        if stale.name not in {s.name for s in shards}:
            shutil.rmtree(stale, ignore_errors=True)
    total = sum(s.samples for s in shards)
    starts = range(shards[-1].stop if shards else 0, len(specs), shard_episodes)
    t_run = time.perf_counter()
    new_samples = new_episodes = 0
    if len(starts):
        with EpisodeCollector(collect_cfg, env_kwargs=env_kwargs) as collector:
            for start in starts:
                stop = min(start + shard_episodes, len(specs))
                shard = _collect_shard(collector, specs, len(shards), start, stop, out)
                if max_samples is not None and total + shard.samples > max_samples:
                    shutil.rmtree(out / SHARDS / shard.name, ignore_errors=True)
                    raise ValueError(
                        f"capacity: {max_samples} samples would be exceeded by episodes "
                        f"{start}..{stop - 1}; raise capacity (the {len(shards)} finished shards "
                        "are kept)"
                    )
                shards.append(shard)
                total += shard.samples
                new_samples += shard.samples
                new_episodes += stop - start - len(shard.dropped)
                manifest["shards"] = [vars(s) for s in shards]
                _write_manifest(out, manifest)
                log(
                    f"dataset {out.name}: shard {shard.index} (episodes {start}..{stop - 1}) "
                    f"{shard.samples} samples in {shard.build_s:.0f} s; {total} in all"
                )
    wall = time.perf_counter() - t_run
    info = dataset_info(out) if shards else {"samples": 0, "episodes": 0}
    return {
        "output": str(out),
        "resumed": resumed,
        "episodes_total": len(specs),
        "episodes_done": info["episodes"],
        "episodes_dropped": sum(len(s.dropped) for s in shards),
        "samples": info["samples"],
        "refused": sum(s.refused for s in shards),
        "rare_episodes": info.get("rare_episodes", {}),
        "bytes": info.get("bytes", 0),
        "build_s": info.get("build_s", 0.0),
        "this_run": {
            "shards": len(starts),
            "episodes": new_episodes,
            "samples": new_samples,
            "wall_s": wall,
            "samples_per_s": new_samples / wall if wall > 0 else 0.0,
        },
    }


def _collect_shard(collector, specs, index: int, start: int, stop: int, out: Path) -> Shard:
    """Collect episodes [start, stop), retrying those that lost frames; save them as one buffer."""
    t0 = time.perf_counter()
    kept: dict[int, TensorDictBase] = {}
    dropped: dict[str, str] = {}
    todo = list(range(start, stop))
    for attempt in range(RETRIES + 1):
        lost = []
        for result in collector.collect(
            [specs[e] for e in todo], episode_ids=todo, stats=CollectStats()
        ):
            if result.samples is not None:
                kept[result.episode] = result.samples
            elif (result.error or "").startswith(ENV_RAISED) or attempt == RETRIES:
                dropped[str(result.episode)] = result.error or "dropped"
            else:
                lost.append(result.episode)
        if not lost:
            break
        todo = sorted(lost)
    order = sorted(kept)
    samples = torch.cat([kept[e] for e in order]) if order else None
    refused = 0
    shard = Shard(index, start, stop, 0, dropped=dropped)
    if samples is not None:
        ok = finite_mask(samples)
        refused = int((~ok).sum())
        rb = make_buffer(max(int(ok.sum()), 1), batch_size=1)
        add_samples(rb, samples)
        save_buffer(rb, out / SHARDS / shard.name, {"kind": DATASET_KIND, "shard": index})
        good = samples[ok]
        shard.families = _family_counts(good)
        shard.samples = len(rb)
        shard.critical = int(good["meta", "critical"].sum())
    else:
        save_buffer(make_buffer(1, batch_size=1), out / SHARDS / shard.name, {"shard": index})
    shard.refused = refused
    shard.bytes = _dir_bytes(out / SHARDS / shard.name)
    shard.build_s = time.perf_counter() - t0
    return shard


__all__ = [
    "DATASET_KIND",
    "Shard",
    "build_dataset",
    "dataset_info",
    "is_dataset_dir",
    "load_dataset",
    "read_dataset",
    "simulation_id",
]
