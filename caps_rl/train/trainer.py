"""ContinualTrainer: the continual DAgger loop of caps-rl, crash-safe round by round.

A round r (DESIGN section 1):
1. **collect** ``collect.episodes_per_round`` episodes of ``train_mix`` in worker processes (or Ray),
   the expert driving an episode with probability beta_r and the learned planner otherwise; every
   state labelled with the expert's plan, hindsight futures filled at episode end. Each new episode
   gets its cluster ids from the current clusterer at once, then goes into the buffer (non-finite
   samples refused and counted); with ``collect.selective.enabled`` the samples of clusters that
   already fill the buffer are thinned first (``caps_rl.data.selective``).
2. **stage I** every ``stage1.every`` rounds (always in round 0): warm-started re-fit of the stage I
   model (or the k-means of a trajectory baseline), then the whole buffer re-clustered and the
   sampler updated.
3. **stage II**: planner steps with the configured sampler.
4. **evaluate** on ``eval.suite`` every ``eval.every`` rounds (and ``bench220`` once at the end if
   ``eval.final``).
5. **checkpoint**: models, optimisers, sampler + buffer (``save_buffer`` = ``rb.dumps``), RNG states,
   counters, the per-round history and the W&B run id, written to a temp directory that is renamed
   to ``checkpoints/round_XXXX`` only when complete (a ``COMPLETE`` marker inside). A crash at any
   point leaves the last complete round; re-running with the same ``run_dir`` (or ``resume=true``)
   loads it and redoes the interrupted round with the same episode ids, so no sample of a
   completed round is lost or duplicated.

Run directory::

    run_dir/
      buffer/                       live memmap storage of the replay buffer (scratch)
      checkpoints/round_XXXX/       state.pt + buffer/ (rb.dumps) + COMPLETE
      models/round_XXXX/            planner.pt, stage1.pt (small; kept; W&B artifacts)
      eval/round_XXXX.json          suite results; eval/videos/ GIFs of failed episodes
      wandb/                        the offline W&B run(s)
      summary.json                  what the printed summary says
"""

from __future__ import annotations

import contextlib
import errno
import glob
import json
import os
import random
import shutil
import sys
import time
import zlib
from collections.abc import Callable, Mapping
from dataclasses import replace
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from caps_rl.config import (
    CHECKPOINT_MARKER,
    ConfigError,
    TrainConfig,
    as_dict,
    beta_at,
    check_resume,
    stage1_config,
    to_config,
)
from caps_rl.sim.perception import perception_kwargs
from caps_rl.stops import StopGuard, StopRequested

EPISODE_STRIDE = 1_000_000  # meta.episode of round r, episode i = r * EPISODE_STRIDE + i
MIX_BLOCK = 100  # [episodes] train_mix is drawn in blocks of this size (keeps the ~8 % rare share)
STATE_FILE = "state.pt"
DATA_DIR = "data"  # run_dir/data/round_XXXX: the samples a round inserted (immutable memmap log)
STATE_VERSION = 2  # 2: no RNG state (phases are seeded, see seed_phase)
PHASE_SEED_STRIDE = 1_000_003
SPACE_MARGIN = 8 * 2**20  # [bytes] kept free beyond a write's own size (JSON, W&B, metadata)
UNLABELLED = -1
# config keys that must not change when a run is resumed (they shape the state that is loaded)
FROZEN_KEYS = ("buffer", "sampler", "model", "seed")


def round_specs(seed: int, round_idx: int, n: int) -> list:
    """The ``train_mix`` scenarios of round ``round_idx``: episodes [r n, (r + 1) n) of the run's mix.

    The mix is drawn in blocks of MIX_BLOCK episodes (block b from seed (seed, b)), so a round of a
    few episodes still sees the rare families at their natural rate over the run, and the specs of a
    round do not depend on how many rounds the run has.
    """
    from caps_rl.sim.scenarios import train_mix

    start, stop = round_idx * n, (round_idx + 1) * n
    out: list = []
    for block in range(start // MIX_BLOCK, (stop - 1) // MIX_BLOCK + 1):
        specs = train_mix(MIX_BLOCK, seed=seed * 100_003 + block)
        lo, hi = max(start - block * MIX_BLOCK, 0), min(stop - block * MIX_BLOCK, MIX_BLOCK)
        out.extend(specs[lo:hi])
    return out


def eval_specs(suite_name: str, limit: int | None = None) -> list:
    """The evaluation scenarios: the whole suite, or its first ``limit`` taken round-robin over the
    families (so ``limit=11`` of ``quick`` is one scenario of every family)."""
    from caps_rl.sim.scenarios import suite

    specs = list(suite(suite_name))
    if limit is None or limit >= len(specs):
        return specs
    by_family: dict[str, list] = {}
    for s in specs:
        by_family.setdefault(s.family, []).append(s)
    depth = max(len(v) for v in by_family.values())
    inter = [v[i] for i in range(depth) for v in by_family.values() if i < len(v)]
    return inter[:limit]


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


def _atomic_torch_save(obj: Any, path: str) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _write_json(path: str, obj: Any) -> None:
    from caps_rl.eval.report import write_json_atomic

    write_json_atomic(path, obj)


def _fsync_dir(path: str) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _frozen_models(old: Any, new: Any) -> tuple[Any, Any]:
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


def _diff_frozen(old: Mapping, new: Mapping, prefix: str = "") -> str | None:
    """The first dotted key whose value differs between two nested config dicts."""
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        name = f"{prefix}{key}"
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            sub = _diff_frozen(a, b, name + ".")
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
    from caps_rl.checkpoint import CheckpointError, load_checkpoint, require_keys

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
    from caps_rl.checkpoint import CheckpointError, load_checkpoint, load_tensordict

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


def pick_examples(
    ids: torch.Tensor, clusters: list[int], per_cluster: int
) -> dict[int, torch.Tensor]:
    """Up to ``per_cluster`` slots of each cluster in ``ids`` (evenly spaced over the buffer)."""
    out: dict[int, torch.Tensor] = {}
    if per_cluster <= 0:
        return out
    for c in clusters:
        where = torch.nonzero(ids == c).reshape(-1)
        if len(where) == 0:
            continue
        out[c] = where[
            torch.linspace(0, len(where) - 1, min(per_cluster, len(where))).round().long()
        ]
    return out


@torch.no_grad()
def plans_of(planner, examples: Mapping[int, list], device: Any = "cpu") -> dict[int, list]:
    """The planner's plan for each example scene (drawn beside the expert's)."""
    from caps_rl.models.planner import PLANNER_IN_KEYS

    was_training = planner.training
    planner.eval()
    try:
        out = {}
        for c, scenes in examples.items():
            batch = torch.stack([s.select(*PLANNER_IN_KEYS) for s in scenes]).to(device)
            out[c] = list(planner.plan(batch).cpu())
        return out
    finally:
        planner.train(was_training)


def cluster_stats(ids: torch.Tensor, num_clusters: int, sampler: Any = None) -> dict:
    """Counts per cluster of stored cluster ids, per-cluster draw probability (the sampler's
    ``stats()`` where it has one, else the count share) and per-item weight (max 1)."""
    k = num_clusters
    ids = ids.long()
    labelled = ids[ids >= 0]
    if labelled.numel() and int(labelled.max()) >= k:  # a labeller with more codes than clusters
        raise ValueError(
            f"cluster id {int(labelled.max())} is outside sampler.num_clusters={k} (ids 0..{k - 1})"
        )
    counts = torch.bincount(labelled, minlength=k).numpy()
    stats = sampler.stats() if hasattr(sampler, "stats") else None
    if stats is not None:
        probs = np.asarray(stats["cluster_probability"], dtype=np.float64)
    else:
        probs = counts / max(counts.sum(), 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        per_item = np.where(counts > 0, probs / np.maximum(counts, 1), 0.0)
    weights = per_item / per_item.max() if per_item.max() > 0 else per_item
    return {"counts": counts, "probs": probs, "weights": weights, "stats": stats}


def _make_strategy(cfg: TrainConfig):
    """The run's SamplingStrategy (its TorchRL sampler) of a config."""
    from caps_rl.clustering import make_sampler

    s = cfg.sampler
    return make_sampler(
        s.name,
        cfg.buffer.capacity,
        num_clusters=s.num_clusters,
        alpha=s.alpha,
        beta=s.beta,
        weighting=s.weighting,
        nested_inner=s.nested_inner,
        unlabelled_priority=s.unlabelled_priority,
        per_alpha=s.per_alpha,
        per_beta=s.per_beta,
        per_eps=s.per_eps,
        seed=cfg.seed,
    )


class ContinualTrainer:
    """The continual DAgger run of a ``TrainConfig`` (see module docstring).

    cfg: a TrainConfig, DictConfig or dict (validated here, before anything is written).
    env_kwargs: extra arguments of the collection env (picklable; tests inject a scenario factory).
    print_fn: where phase lines and the summary go.
    """

    def __init__(
        self,
        cfg: Any,
        *,
        env_kwargs: Mapping[str, Any] | None = None,
        print_fn: Callable[[str], None] = print,
    ) -> None:
        self.cfg: TrainConfig = to_config(cfg)
        if self.cfg.offline.dataset is not None:
            raise ConfigError(
                "offline.dataset",
                f"{self.cfg.offline.dataset!r} makes this an offline grid cell: run it with "
                "scripts/benchmark.py (caps_rl.experiments.offline_cell), not as a continual run",
            )
        self.resume_from = check_resume(self.cfg)
        # the learner's perception (collection and every evaluation; {} = privileged)
        self.perception_kwargs = perception_kwargs(self.cfg.perception, self.cfg.noise)
        self.env_kwargs = {**self.perception_kwargs, **dict(env_kwargs or {})}
        self.print = print_fn
        self.run_dir = os.path.abspath(self.cfg.run_dir)
        self.device = torch.device(self.cfg.device)
        # counters (all restored on resume)
        self.round = 0  # next round to run
        self.samples_written = 0  # ever inserted (the buffer keeps the newest `capacity`)
        self.refused = 0  # non-finite samples refused at insertion, ever
        self.dropped = 0  # episodes dropped (env raised / worker died), ever
        self.stage1_fitted = False
        self.history: list[dict] = []
        self.data_rounds: dict[int, tuple[int, int]] = {}  # round -> global write range [w0, w1)
        self.checkpoint_written: dict[int, int] = {}  # checkpoint round -> samples_written then
        self._round_slots: list[torch.Tensor] = []
        self._round_w0 = 0
        self.final_eval: dict | None = None
        self.run_id: str | None = None
        self.resumed_at: int | None = None
        self.logger = None
        self._wandb_mode, self._wandb_path = "disabled", "disabled"
        self._episode_collector = None
        self._guard = StopGuard()  # replaced by the active one while run() runs
        self._active_round = 0  # the round run_round is in (for the stop message)
        self._check_frozen()
        self._build()

    # ------------------------------------------------------------------ construction
    def _check_frozen(self) -> None:
        """Resume: read the checkpoint's state.pt and every file the resume will read, and compare
        the frozen config keys; all before anything in run_dir is touched (CheckpointError or
        ConfigError, one line)."""
        if self.resume_from is None:
            return
        from caps_rl.config import ConfigError

        saved = load_state(self.resume_from)
        old = {k: saved["config"].get(k) for k in FROZEN_KEYS}
        new = {k: as_dict(self.cfg)[k] for k in FROZEN_KEYS}
        old["model"], new["model"] = _frozen_models(old["model"], new["model"])
        # what the learner sees is frozen too (a run saved before the perception track was
        # privileged); the noise parameters only matter, and only count, under noisy perception
        old["perception"] = saved["config"].get("perception", "privileged")
        new["perception"] = self.cfg.perception
        if self.cfg.perception != "privileged" or old["perception"] != "privileged":
            old["noise"] = saved["config"].get("noise")
            new["noise"] = as_dict(self.cfg)["noise"]
        # selective capture shapes what the buffer holds (and, for uniform/per, adds a capture-only
        # stage I to the state); a run saved before it existed captured everything
        old_sel = (saved["config"].get("collect") or {}).get("selective") or {"enabled": False}
        new_sel = as_dict(self.cfg)["collect"]["selective"]
        if old_sel.get("enabled") or new_sel["enabled"]:
            old["collect"], new["collect"] = {"selective": old_sel}, {"selective": new_sel}
        bad = _diff_frozen(old, new)
        if bad is not None:
            raise ConfigError(
                bad,
                f"differs from the run being resumed in {self.run_dir!r}; "
                "use the same value or a new run_dir",
            )
        from caps_rl.checkpoint import reading

        with reading(os.path.join(self.resume_from, STATE_FILE), "trainer state"):
            self._check_resume_files(saved)  # a malformed entry of state.pt: about state.pt
        self._saved_state = saved

    def _check_resume_files(self, st: Mapping) -> None:
        """Read (without keeping) the round data logs and the writer and sampler dumps a resume from
        ``st`` needs: a missing, truncated or foreign file is a CheckpointError naming it."""
        from caps_rl.checkpoint import reading
        from caps_rl.data.buffer import read_writer_meta

        for _ in self._round_logs(st):
            pass
        if int(st["buffer_len"]):
            read_writer_meta(os.path.join(self.resume_from, "writer"))
            folder = os.path.join(self.resume_from, "sampler")
            with reading(folder, "buffer sampler state"):
                _make_strategy(self.cfg).sampler.loads(folder)  # a fresh sampler, thrown away

    def _build(self) -> None:
        from caps_rl.models.planner import Planner, PlannerConfig, Stage1Model
        from caps_rl.train.common import make_ema, make_optimizer

        cfg = self.cfg
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)
        random.seed(cfg.seed)
        m = cfg.model
        self.planner_cfg = PlannerConfig(
            encoder=replace(m.encoder, use_future=False), decoder=m.decoder
        )
        self.planner = Planner(self.planner_cfg).to(self.device)
        self.planner_opt = make_optimizer(self.planner, cfg.stage2)  # fused AdamW where it can
        self.planner_ema = make_ema(self.planner, cfg.stage2.ema_decay)  # None: raw weights
        self.strategy = _make_strategy(cfg)
        self.stage1_model = None
        self.stage1_opt = None
        sel = cfg.collect.selective
        self.capture = sel if sel.enabled else None  # selective capture's settings, or None
        self._capture_stats = None  # CaptureStats of the round being collected
        # a sampler without cluster ids of its own gets a CAPS stage I for selective capture only
        self.capture_stage1 = self.capture is not None and self.strategy.labels is None
        if self.strategy.needs_stage1 or self.capture_stage1:
            s1 = stage1_config(m, self.strategy.stage1_variant or "caps")
            self.stage1_model = Stage1Model(s1).to(self.device)
            self.stage1_opt = make_optimizer(self.stage1_model, cfg.stage1)

    @property
    def deployed(self):
        """The planner that collects, is evaluated and saved: the weights' moving average when
        ``stage2.ema_decay`` > 0, else the trained weights themselves."""
        return self.planner if self.planner_ema is None else self.planner_ema.module

    @property
    def has_stage1(self) -> bool:
        """Whether this run has a stage I (VQ re-fit or k-means) that clusters the buffer: the
        sampler's own, or the one selective capture fits for a sampler without clusters."""
        return self.strategy.labels is not None or self.stage1_model is not None

    def _open_run_dir(self) -> None:
        """Create (fresh run) or rebuild (resume) everything on disk; the first write of the run."""
        from caps_rl.data.buffer import make_buffer

        cfg = self.cfg
        os.makedirs(self.run_dir, exist_ok=True)
        remove_leftovers(self.run_dir)
        live = os.path.join(self.run_dir, "buffer")
        if os.path.exists(live):  # the live storage of a crashed (or finished) process
            shutil.rmtree(live)
        batch = max(cfg.stage1.batch_size, cfg.stage2.batch_size)
        self.rb = make_buffer(
            cfg.buffer.capacity, sampler=self.strategy.sampler, batch_size=batch, scratch_dir=live
        )
        if self.resume_from is not None:
            from caps_rl.checkpoint import reading

            with reading(os.path.join(self.resume_from, STATE_FILE), "trainer state"):
                self._load_state(self._saved_state)
        # data of rounds after the resumed checkpoint belongs to the interrupted round: redone
        data_root = os.path.join(self.run_dir, DATA_DIR)
        if os.path.isdir(data_root):
            for d in os.listdir(data_root):
                if d.startswith("round_") and int(d.split("_", 1)[1]) >= self.round:
                    shutil.rmtree(os.path.join(data_root, d))

    def _round_data_dir(self, r: int) -> str:
        return os.path.join(self.run_dir, DATA_DIR, f"round_{r:04d}")

    def _round_logs(self, st: Mapping):
        """``round_logs`` of this run's ``st`` (the checkpoint being resumed)."""
        return round_logs(self.run_dir, st, self.cfg.buffer.capacity, self.resume_from)

    def _restore_buffer(self, st: Mapping) -> None:
        """Rebuild the live buffer of a checkpoint: replay the round data logs into their slots, then
        the writer and sampler states (TorchRL dumps) and the cluster ids of the checkpoint."""
        from caps_rl.checkpoint import CheckpointError, reading
        from caps_rl.data.buffer import read_writer_meta

        ck = self.resume_from
        for folder, slots, samples in self._round_logs(st):
            if samples is not None:
                with reading(folder, "round data"):
                    self.rb.storage.set(slots, samples)
        n = int(st["buffer_len"])
        if n:
            read_writer_meta(os.path.join(ck, "writer"))
            for name, what in (
                ("writer", "buffer writer state"),
                ("sampler", "buffer sampler state"),
            ):
                with reading(os.path.join(ck, name), what):
                    getattr(self.rb, name).loads(os.path.join(ck, name))
            self.rb.storage._storage.get("cluster_id")[:n] = st["cluster_ids"].to(torch.int16)
        if len(self.rb) != n:
            raise CheckpointError(
                ck,
                "round checkpoint",
                f"its data logs rebuild {len(self.rb)} samples, its state {n}",
            )

    # ------------------------------------------------------------------ checkpoint / resume
    def _state(self) -> dict:
        from caps_rl.data.buffer import stored_column

        n = len(self.rb)
        return {
            "version": STATE_VERSION,
            "round": self.round,
            "config": as_dict(self.cfg),
            "planner": self.planner.state_dict(),
            "planner_opt": self.planner_opt.state_dict(),
            "planner_ema": None if self.planner_ema is None else self.planner_ema.state_dict(),
            "stage1": self.stage1_model.state_dict() if self.stage1_model is not None else None,
            "stage1_opt": self.stage1_opt.state_dict() if self.stage1_opt is not None else None,
            "strategy": self.strategy.state_dict() if self.stage1_fitted else None,
            "stage1_fitted": self.stage1_fitted,
            "counters": {
                "samples_written": self.samples_written,
                "refused": self.refused,
                "dropped": self.dropped,
            },
            "data_rounds": dict(self.data_rounds),
            "checkpoint_written": dict(self.checkpoint_written),
            "buffer_len": n,
            "cluster_ids": stored_column(self.rb, "cluster_id")
            if n
            else torch.zeros(0, dtype=torch.int16),
            "history": plain(self.history),
            "wandb_run_id": self.run_id,
        }

    def _load_state(self, st: Mapping) -> None:
        if st.get("version") != STATE_VERSION:
            raise ValueError(
                f"checkpoint {self.resume_from!r} has state version {st.get('version')}, "
                f"expected {STATE_VERSION}"
            )
        self.round = int(st["round"])
        self.planner.load_state_dict(st["planner"])
        self.planner_opt.load_state_dict(st["planner_opt"])
        if self.planner_ema is not None and st.get("planner_ema") is not None:
            self.planner_ema.load_state_dict(st["planner_ema"])
        # else (a run resumed with ema_decay newly > 0): the average starts from these weights
        if self.stage1_model is not None and st.get("stage1") is not None:
            self.stage1_model.load_state_dict(st["stage1"])
            self.stage1_opt.load_state_dict(st["stage1_opt"])
        self.stage1_fitted = bool(st["stage1_fitted"])
        if self.stage1_fitted and st.get("strategy") is not None:
            self.strategy.load_state_dict(st["strategy"], stage1_model=self.stage1_model)
        c = st["counters"]
        self.samples_written, self.refused, self.dropped = (
            c["samples_written"],
            c["refused"],
            c["dropped"],
        )
        self.data_rounds = {int(k): tuple(v) for k, v in st["data_rounds"].items()}
        self.checkpoint_written = {int(k): int(v) for k, v in st["checkpoint_written"].items()}
        self.history = list(st["history"])
        self._restore_buffer(st)
        self.run_id = st.get("wandb_run_id")
        self.resumed_at = self.round

    def _write_round_data(self, r: int) -> None:
        """The samples inserted in round r (as stored now) as an immutable memmap log."""
        final = self._round_data_dir(r)
        if os.path.isdir(final):
            return
        root = os.path.dirname(final)
        os.makedirs(root, exist_ok=True)
        tmp = os.path.join(root, f".tmp_round_{r:04d}_{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        os.makedirs(tmp)
        try:
            slots = (
                torch.cat(self._round_slots)
                if self._round_slots
                else torch.zeros(0, dtype=torch.long)
            )
            if len(slots):
                samples = self.rb.storage.get(slots)
                check_free_space(tmp, samples.bytes(), f"the samples of round {r}")
                samples.memmap(os.path.join(tmp, "samples"))
            _atomic_torch_save(slots, os.path.join(tmp, "slots.pt"))
            _fsync_dir(tmp)
            os.rename(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)  # give the space back; nothing was committed
            raise

    def save_checkpoint(self) -> str:
        """Commit the state after round ``self.round - 1``; return the checkpoint directory.

        Not a copy of the whole storage (O(capacity) per round): the round's new samples go to an
        immutable data log (``data/round_XXXX``), the checkpoint holds TorchRL's writer and sampler
        dumps, the cluster ids of every stored sample and ``state.pt``. Written to a temp directory
        renamed into place (the commit); old checkpoints and data logs no checkpoint needs are pruned.
        """
        r = self.round - 1
        self.data_rounds.setdefault(r, (self._round_w0, self.samples_written))
        self._write_round_data(r)
        self.checkpoint_written[r] = self.samples_written
        root = os.path.join(self.run_dir, "checkpoints")
        os.makedirs(root, exist_ok=True)
        final = os.path.join(root, f"round_{r:04d}")
        tmp = os.path.join(root, f".tmp_round_{r:04d}_{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        os.makedirs(tmp)
        try:
            if len(self.rb):
                self.rb.writer.dumps(os.path.join(tmp, "writer"))
                self.rb.sampler.dumps(os.path.join(tmp, "sampler"))
            _atomic_torch_save(self._state(), os.path.join(tmp, STATE_FILE))
            with open(os.path.join(tmp, CHECKPOINT_MARKER), "w") as f:
                f.write(f"round {r}\n")
                f.flush()
                os.fsync(f.fileno())
            _fsync_dir(tmp)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)  # give the space back; nothing was committed
            raise
        if os.path.exists(final):  # the final eval re-commits the last round
            shutil.rmtree(final)
        os.rename(tmp, final)  # the commit point
        _fsync_dir(root)
        self._prune(root)
        return final

    def _prune(self, root: str) -> None:
        done = sorted(int(d.split("_", 1)[1]) for d in os.listdir(root) if d.startswith("round_"))
        keep = done[-self.cfg.keep_checkpoints :]
        for d in done[: -self.cfg.keep_checkpoints]:
            shutil.rmtree(os.path.join(root, f"round_{d:04d}"), ignore_errors=True)
        # a data log is needed while one of its samples is in the buffer of a kept checkpoint
        oldest = min(self.checkpoint_written.get(k, self.samples_written) for k in keep)
        for rr, (_w0, w1) in list(self.data_rounds.items()):
            if w1 <= oldest - self.cfg.buffer.capacity:
                shutil.rmtree(self._round_data_dir(rr), ignore_errors=True)

    def _save_models(self, r: int) -> str:
        """Small per-round model files (kept; what W&B artifacts and evaluation point at); written
        once per round (the models do not change between the evaluation and the checkpoint)."""
        from dataclasses import asdict

        from caps_rl.train.stage2 import planner_entries, save_checkpoint

        folder = os.path.join(self.run_dir, "models", f"round_{r:04d}")
        if os.path.isfile(os.path.join(folder, "planner.pt")):
            return folder
        from caps_rl.sim.perception import perception_kwargs

        trained = {
            "perception": "privileged",
            **perception_kwargs(self.cfg.perception, self.cfg.noise),
        }
        save_checkpoint(
            os.path.join(folder, "planner.pt"),
            # what the learner saw in training: evaluate.py says so when it evaluates otherwise
            {**planner_entries(self.deployed), "round": r, "trained_perception": trained},
        )
        if self.stage1_model is not None:
            save_checkpoint(
                os.path.join(folder, "stage1.pt"),
                {
                    "stage1_cfg": asdict(self.stage1_model.cfg),
                    "stage1": self.stage1_model.state_dict(),
                    "round": r,
                },
            )
        return folder

    # ------------------------------------------------------------------ labelling
    def label(self, samples: TensorDictBase) -> torch.Tensor:
        """Cluster ids (int16 [B]) of new samples from the current clusterer; -1 before its first fit."""
        if self.capture_stage1 and self.stage1_fitted:  # the capture-only stage I's codes
            from caps_rl.clustering.caps import VQClusterer

            bs = self.cfg.stage1.relabel_batch_size
            return VQClusterer(self.stage1_model, batch_size=bs).assign(samples)
        return self.strategy.label(samples)

    def _capture(
        self, samples: TensorDictBase, ids: torch.Tensor, ok: torch.Tensor
    ) -> torch.Tensor:
        """Selective capture of labelled new samples: bool [B], False for the samples it drops.

        Only finite samples are offered (the others stay for ``add_samples`` to refuse and count);
        the shares are the buffer's as it stands, the draws a function of (seed, episode, step).
        """
        from caps_rl.data.buffer import stored_column
        from caps_rl.data.selective import keep_draws, keep_probability

        sel = self.capture
        stored = (
            stored_column(self.rb, "cluster_id").long()
            if len(self.rb)
            else torch.zeros(0, dtype=torch.long)
        )
        counts = torch.bincount(stored[stored >= 0], minlength=self.cfg.sampler.num_clusters)
        offered = ids[ok]
        p = keep_probability(offered, counts, sel.target_share, sel.min_keep)
        u = keep_draws(
            self.cfg.seed, samples.get(("meta", "episode"))[ok], samples.get(("meta", "step"))[ok]
        )
        kept = u < p
        if self._capture_stats is not None:
            self._capture_stats.add(offered, kept, p)
        keep = torch.ones(samples.batch_size[0], dtype=torch.bool)
        keep[ok] = kept
        return keep

    def insert(self, samples: TensorDictBase) -> tuple[int, int]:
        """Label and add samples [B] to the buffer; (added, refused) (non-finite ones are refused)."""
        from caps_rl.data.buffer import add_samples, finite_mask

        samples = samples.clone()
        ok = finite_mask(samples)
        ids = torch.full((samples.batch_size[0],), UNLABELLED, dtype=torch.int16)
        if bool(ok.any()):
            ids[ok] = self.label(samples[ok])
        samples.set("cluster_id", ids)
        if self.capture is not None:
            keep = self._capture(samples, ids, ok)
            if not bool(keep.any()):
                return 0, 0  # the whole episode thinned away (it held no non-finite sample)
            if not bool(keep.all()):
                samples = samples[keep]
        check_free_space(
            os.path.join(self.run_dir, "buffer") if len(self.rb) else self.run_dir,
            samples.bytes(),
            "the live replay buffer",
        )
        res = add_samples(self.rb, samples)
        if res.added:
            self._round_slots.append(res.index.reshape(-1).long().cpu())
        self.samples_written += res.added
        self.refused += res.refused
        return res.added, res.refused

    # ------------------------------------------------------------------ phases
    def _phase(self, r: int, name: str) -> None:
        """Announce a phase of round r and seed it (``seed_phase``)."""
        self.print(f"[round {r}] {name}")
        sys.stdout.flush()
        seed_phase(self.cfg.seed, r, name)

    def _collector(self):
        """The persistent collection workers (started on first use, kept between rounds)."""
        if self._episode_collector is None:
            from caps_rl.data.collect import CollectConfig, EpisodeCollector

            c = self.cfg.collect
            ccfg = CollectConfig(
                workers=c.workers,
                envs_per_worker=c.envs_per_worker,
                backend=c.backend,
                seed=self.cfg.seed * 7919,
                max_restarts=c.max_worker_restarts,
                ray_address=c.ray_address,
                progress=self.cfg.progress,
                max_episode_s=c.max_episode_s,
                # the learner's plans on `device` (a GPU with device=cuda) in worker processes;
                # Ray's remote collectors are given no GPU and plan on their CPUs
                device=self.cfg.device if c.backend == "process" else "cpu",
            )
            self._episode_collector = EpisodeCollector(
                ccfg, planner_cfg=self.planner_cfg, env_kwargs=self.env_kwargs
            )
        return self._episode_collector

    def close(self) -> None:
        """Stop the collection workers (idempotent)."""
        if self._episode_collector is not None:
            self._episode_collector.close()
            self._episode_collector = None

    def collect(self, r: int) -> dict:
        """Collect round r's episodes; they enter the buffer in episode-id order (not in the order
        the workers finish them), so the same samples land in the same slots for any number of
        workers and any timing."""
        from caps_rl.data.collect import CollectStats, in_episode_order
        from caps_rl.data.selective import CaptureStats

        cfg = self.cfg
        self._capture_stats = CaptureStats() if self.capture is not None else None
        beta = beta_at(cfg.collect.beta, r)
        specs = round_specs(cfg.seed, r, cfg.collect.episodes_per_round)
        ids = [r * EPISODE_STRIDE + i for i in range(len(specs))]
        stats = CollectStats()
        added = refused = 0
        planner = self.deployed if beta < 1.0 else None
        was_training = self.deployed.training
        self.deployed.eval()
        try:
            results = self._collector().collect(
                specs, episode_ids=ids, beta=beta, planner=planner, stats=stats
            )
            for result in in_episode_order(results, ids):
                if result.samples is not None:
                    a, f = self.insert(result.samples)
                    added += a
                    refused += f
        finally:
            self.deployed.train(was_training)
        self.dropped += stats.dropped
        d = stats.as_dict()
        out = {f"collect/{k}": v for k, v in d.items()}
        out.update(
            {
                "collect/beta": beta,
                "collect/added": added,
                "collect/refused": refused,
                "collect/buffer_size": len(self.rb),
                "collect/samples_written": self.samples_written,
                "collect/overwritten": self.samples_written - len(self.rb),
                "collect/dropped_total": self.dropped,
                "collect/refused_total": self.refused,
                "collect/steps_per_s": d["samples_per_s"],  # one env step = one replan = one sample
            }
        )
        if self._capture_stats is not None:
            out.update(
                {f"collect/selective/{k}": v for k, v in self._capture_stats.as_dict().items()}
            )
        for e in stats.errors[:5]:
            self.print(f"[round {r}] collect: {e}")
        return out

    def _run_cfg(self, params, r: int, salt: int) -> dict:
        from dataclasses import asdict

        return {
            **asdict(params),
            "device": self.cfg.device,
            "progress": self.cfg.progress,
            "seed": (self.cfg.seed * 1009 + r) * 4 + salt,
        }

    def stage1(self, r: int) -> dict:
        """Re-fit the clusterer (warm start) on the buffer, re-cluster every stored sample."""
        cfg = self.cfg
        if len(self.rb) == 0:
            self.print(f"[round {r}] stage1: empty buffer, skipped")
            return {}
        if self.stage1_model is not None:
            from caps_rl.train.stage1 import run_stage1

            stats = run_stage1(
                self.stage1_model,
                self.rb,
                self._run_cfg(cfg.stage1, r, 1),
                optimizer=self.stage1_opt,
                strategy=self.strategy,
            )
        else:  # k-means baselines: re-fit on the stored plans
            if len(self.rb) < cfg.sampler.num_clusters:
                self.print(
                    f"[round {r}] stage1: {len(self.rb)} samples < {cfg.sampler.num_clusters} "
                    "clusters; k-means skipped"
                )
                return {}
            t0 = time.perf_counter()
            stats = self.strategy.recluster(
                self.rb, batch_size=cfg.stage1.relabel_batch_size, progress=cfg.progress
            )
            stats["kmeans_s"] = time.perf_counter() - t0
        self.stage1_fitted = True
        return {f"stage1/{k}": v for k, v in stats.items()}

    def stage2(self, r: int) -> dict:
        from caps_rl.train.stage2 import run_stage2

        if len(self.rb) == 0 or self.cfg.stage2.steps == 0:
            return {}
        stats = run_stage2(
            self.planner,
            self.planner_opt,
            self.rb,
            self._run_cfg(self.cfg.stage2, r, 2),
            strategy=self.strategy,
            ema=self.planner_ema,
        )
        return {f"stage2/{k}": v for k, v in stats.items()}

    def sampler_stats(self) -> dict:
        """Counts per cluster (buffer), per-cluster draw probability and per-item weight."""
        from caps_rl.data.buffer import stored_column

        k = self.cfg.sampler.num_clusters
        ids = (
            stored_column(self.rb, "cluster_id").long()
            if len(self.rb)
            else torch.zeros(0, dtype=torch.long)
        )
        cs = cluster_stats(ids, k, self.rb.sampler)
        counts, stats = cs["counts"], cs["stats"]
        scalars = {
            "sampler/buffer_size": float(len(self.rb)),
            "sampler/unlabelled": float((ids < 0).sum()),
            "sampler/live_clusters": float((counts > 0).sum()),
        }
        if stats is not None:
            scalars["sampler/effective_sample_size"] = float(stats["effective_sample_size"])
            scalars["sampler/ess_fraction"] = float(stats["ess_fraction"])
            scalars["sampler/max_cluster_probability"] = float(stats["max_cluster_probability"])
        from caps_rl.data.selective import buffer_composition

        families = stored_column(self.rb, ("meta", "family")) if len(self.rb) else None
        composition = buffer_composition(ids, families)
        for name, value in composition.items():  # what selective capture is meant to raise
            if value is not None:
                scalars[f"sampler/{name}"] = float(value)
        diagnostics = None
        if bool((ids >= 0).any()):  # does the clustering give CAPS leverage (whole buffer)?
            from caps_rl.clustering.diagnostics import cluster_diagnostics, headline

            critical = stored_column(self.rb, ("meta", "critical"))
            s = self.cfg.sampler
            nested = s.nested_inner if s.weighting == "nested" else None
            diagnostics = headline(
                cluster_diagnostics(ids, families, critical, k, nested_inner=nested)
            )
            scalars.update({f"clusters/{name}": v for name, v in diagnostics.items()})
        return {
            "scalars": scalars,
            "composition": composition,
            "diagnostics": diagnostics,
            "counts": counts,
            "probs": cs["probs"],
            "weights": cs["weights"],
            "ids": ids,
        }

    def cluster_examples(
        self, ids: torch.Tensor, clusters: list[int], per_cluster: int
    ) -> dict[int, list]:
        """Up to ``per_cluster`` stored scenes of each cluster (evenly spaced over the buffer)."""
        out: dict[int, list] = {}
        for c, pick in pick_examples(ids, clusters, per_cluster).items():
            td = self.rb.storage.get(pick)
            out[c] = [td[i] for i in range(td.batch_size[0])]
        return out

    def _plans_of(self, examples: Mapping[int, list]) -> dict[int, list]:
        """The deployed planner's plan for each example scene (drawn beside the expert's)."""
        return plans_of(self.deployed, examples, self.device)

    def evaluate(self, r: int, suite_name: str, limit: int | None, prefix: str) -> dict:
        """Closed loop of the current planner over a suite; result dict of ``metrics.aggregate``."""
        from caps_rl.eval.closed_loop import evaluate_spec, run_suite
        from caps_rl.eval.metrics import aggregate
        from caps_rl.sim.scenarios import FAMILIES

        cfg = self.cfg
        ckpt = os.path.join(self.run_dir, "models", f"round_{r:04d}", "planner.pt")
        if not os.path.isfile(ckpt):
            self._save_models(r)
        specs = eval_specs(suite_name, limit)
        t0 = time.perf_counter()
        rows = run_suite(
            specs,
            "checkpoint",
            workers=cfg.eval.workers,
            progress=cfg.progress,
            driver_kwargs={"checkpoint": ckpt, **self.perception_kwargs},
            batch=cfg.eval.batch,
        )
        result = aggregate(rows, family_order=FAMILIES)
        result["wall_time_s"] = time.perf_counter() - t0
        result["scenarios"] = rows
        videos: list[str] = []
        failed = [
            s
            for s, row in zip(specs, rows, strict=True)
            if not row.get("success", False) and row.get("status") == "ok"
        ]
        tag = f"{prefix.replace('/', '_')}_round_{r:04d}"
        video_dir = os.path.join(self.run_dir, "eval", "videos", tag)
        stage1 = os.path.join(os.path.dirname(ckpt), "stage1.pt")
        stage1 = stage1 if os.path.isfile(stage1) else None  # cluster ids on the frames
        probes: list[str] = []
        for spec in failed[: cfg.eval.videos]:
            row = evaluate_spec(
                spec,
                "checkpoint",
                {"checkpoint": ckpt, **self.perception_kwargs},
                video_dir=video_dir,
                stage1=stage1,
                probe_dir=os.path.join(self.run_dir, "eval", "probes", tag)
                if cfg.eval.probes
                else None,
                keyframes=cfg.eval.keyframes,
            )
            if row.get("video"):
                videos.append(row["video"])
            if row.get("probe"):
                probes.append(row["probe"])
        result["videos"] = videos
        result["probes"] = probes
        _write_json(os.path.join(self.run_dir, "eval", f"{prefix}_round_{r:04d}.json"), result)
        return result

    # ------------------------------------------------------------------ the loop
    def _due_eval(self, r: int) -> bool:
        every = self.cfg.eval.every
        return every > 0 and ((r + 1) % every == 0 or r == self.cfg.rounds - 1)

    def run_round(self, r: int) -> dict:
        cfg = self.cfg
        self._active_round = r
        t0 = time.perf_counter()
        rec: dict[str, Any] = {"round": r}
        self._round_slots = []
        self._round_w0 = self.samples_written
        shutil.rmtree(
            os.path.join(self.run_dir, "models", f"round_{r:04d}"), ignore_errors=True
        )  # a redo
        tick = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal tick
            now = time.perf_counter()
            rec[f"{name}_s"] = now - tick
            tick = now

        self._phase(r, "collect")
        m = self.collect(r)
        lap("collect")
        self.logger.log_scalars(r, m)
        rec.update(
            beta=m["collect/beta"],
            episodes=int(m["collect/episodes"]),
            samples=int(m["collect/added"]),
            dropped=int(m["collect/dropped"]),
            refused=int(m["collect/refused"]),
            collect_sps=float(m["collect/samples_per_s"]),
            expert_share=float(m["collect/expert_share"]),
        )
        if self._capture_stats is not None:
            cs = self._capture_stats
            rec.update(
                selective_offered=cs.offered,
                selective_kept=cs.kept,
                selective_kept_fraction=cs.kept_fraction,
                selective_thinned=cs.thinned(),  # cluster id -> [offered, kept], thinned ones
            )
        if r % cfg.stage1.every == 0 and self.has_stage1:
            self._phase(r, "stage1")
            m = self.stage1(r)
            self.logger.log_scalars(r, m)
            rec["stage1_loss"] = m.get("stage1/loss")
            rec["stage1_perplexity"] = m.get("stage1/perplexity")
            lap("stage1")
        st = self.sampler_stats()
        self.logger.log_scalars(r, st["scalars"])
        order = [int(i) for i in np.argsort(-st["counts"], kind="stable") if st["counts"][i] > 0]
        order = order[: cfg.logger.table_clusters]
        if self.logger.enabled:
            examples = self.cluster_examples(st["ids"], order, cfg.logger.cluster_examples)
            self.logger.log_clusters(
                r,
                st["counts"],
                st["probs"],
                st["weights"],
                examples,
                max_clusters=cfg.logger.table_clusters,
                plans=self._plans_of(examples),
            )
        rec["clusters_used"] = int((st["counts"] > 0).sum())
        labelled = int(st["counts"].sum())
        rec["largest_cluster_share"] = float(st["counts"].max() / labelled) if labelled else None
        rec["max_cluster_probability"] = float(st["probs"].max()) if len(st["probs"]) else None
        rec["buffer_cluster_entropy"] = st["composition"]["cluster_entropy"]
        rec["buffer_rare_share"] = st["composition"]["rare_share"]
        if st["diagnostics"] is not None:
            rec["clusters"] = st["diagnostics"]
        lap("sampler_log")
        self._phase(r, "stage2")
        m = self.stage2(r)
        lap("stage2")
        self.logger.log_scalars(r, m)
        rec["stage2_loss"] = m.get("stage2/loss")
        rec["draw_rare_share"] = m.get("stage2/draw/rare_share")
        rec["draw_critical_share"] = m.get("stage2/draw/critical_share")
        if self._due_eval(r):
            self._phase(r, f"evaluate {cfg.eval.suite}")
            result = self.evaluate(r, cfg.eval.suite, cfg.eval.limit, "eval")
            self.logger.log_eval(
                r, result, prefix="eval", videos=result["videos"], images=result["probes"]
            )
            rec.update(
                eval_suite=cfg.eval.suite,
                eval_ds=result["overall"].get("ds"),
                eval_sr=result["overall"].get("sr"),
                eval_rc=result["overall"].get("rc"),
                eval_n=result["overall"].get("n"),
            )
            lap("eval")
        rec["buffer"] = len(self.rb)
        rec["wall_s"] = time.perf_counter() - t0
        self.history.append(rec)
        self.round = r + 1
        self._phase(r, "checkpoint")
        rec["checkpoint_s"] = 0.0
        with self._guard.critical():  # a stop waits for the commit
            folder = self._save_models(r)
            self.save_checkpoint()
        self.logger.log_checkpoint(folder, r)
        lap("checkpoint")
        self.history[-1] = rec
        return rec

    def run(self) -> dict:
        """All remaining rounds, the final evaluation, the summary (printed, returned, summary.json).

        SIGTERM or Ctrl-C stops the run at the next safe point (never inside the checkpoint
        write): workers, Ray and the W&B run are closed and `StopRequested` is raised; the last
        complete round's checkpoint is what the same command resumes from.
        """
        with StopGuard() as self._guard:
            return self._run()

    def _run(self) -> dict:
        from caps_rl.logging import make_logger

        cfg = self.cfg
        t_start = time.perf_counter()
        self._open_run_dir()
        if self.resumed_at is not None:
            self.print(
                f"resuming {self.run_dir} after round {self.resumed_at - 1} "
                f"({len(self.rb)} samples in the buffer)"
            )
        final_path = os.path.join(self.run_dir, "eval", f"final_round_{cfg.rounds - 1:04d}.json")
        done = self.round >= cfg.rounds and not (cfg.eval.final and not os.path.isfile(final_path))
        if done:  # a finished run re-run: report it, do not open an empty W&B segment
            from caps_rl.config import logger_mode
            from caps_rl.logging import RunLogger

            self.print(
                f"{self.run_dir} already holds all {cfg.rounds} rounds (rounds=N continues it)"
            )
            self.logger = RunLogger("disabled", self.run_dir, run_id=self.run_id)
            self._wandb_mode = logger_mode(cfg.logger)
            segments = sorted(
                glob.glob(os.path.join(self.run_dir, "wandb", f"offline-run-*-{self.run_id}"))
            )
            self._wandb_path = (
                segments[-1] if segments and self._wandb_mode == "offline" else self.run_id
            )
        else:
            self.logger = make_logger(
                cfg.logger, self.run_dir, config=as_dict(cfg), run_id=self.run_id
            )
            self.run_id = self.logger.run_id
            self._wandb_mode, self._wandb_path = self.logger.mode, self.logger.run_path
        exit_code = 1
        stop: StopRequested | None = None
        try:
            for r in range(self.round, cfg.rounds):
                try:
                    rec = self.run_round(r)
                except Exception as exc:
                    if not is_write_failure(exc):
                        raise
                    raise RunIOError(self._write_failure_line(r, exc)) from exc
                self.print(self._round_line(rec))
            if cfg.eval.final and not os.path.isfile(final_path):
                r = cfg.rounds - 1
                self._phase(r, f"evaluate {cfg.eval.final_suite} (final)")
                result = self.evaluate(
                    r, cfg.eval.final_suite, cfg.eval.final_limit, "final"
                )  # writes final_path last
                self.logger.log_eval(
                    r,
                    result,
                    prefix="eval/final",
                    videos=result["videos"],
                    images=result["probes"],
                )
            if cfg.eval.final and os.path.isfile(final_path):
                with open(final_path) as f:
                    overall = json.load(f)["overall"]
                self.final_eval = {k: overall.get(k) for k in ("ds", "sr", "rc", "n")}
                self.final_eval["suite"] = cfg.eval.final_suite
            summary = self.summary(time.perf_counter() - t_start)
            self.logger.summary(
                {
                    "rounds": summary["rounds"],
                    "samples_written": summary["samples_written"],
                    "clusters_used": summary["clusters_used"],
                }
            )
            exit_code = 0
        except StopRequested as exc:
            stop, exit_code = exc, exc.exit_code
            self._guard.hold()  # a second signal must not cut the clean-up short
            self.print(f"{exc}: stopping (closing workers and the W&B run)")
        finally:
            self.close()
            self.logger.finish(exit_code=exit_code)
        if stop is not None:
            self.print(self._stopped_line(stop))
            raise stop
        self.print(self.format_summary(summary))
        return summary

    def _write_failure_line(self, r: int, exc: BaseException) -> str:
        from caps_rl.config import latest_checkpoint

        what = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        where = getattr(exc, "filename", None) or self.run_dir
        ck = latest_checkpoint(self.run_dir)
        kept = f"the last complete checkpoint {ck} is intact" if ck else "no round was completed"
        return (
            f"round {r} could not be written to {where}: {what}; {kept}; "
            "free space and rerun the same command to resume"
        ).replace("\n", " ")

    def _stopped_line(self, stop: StopRequested) -> str:
        from caps_rl.config import latest_checkpoint

        ck = latest_checkpoint(self.run_dir)
        where = f"the last complete checkpoint is {ck}" if ck else "no round was completed"
        return f"{stop} in round {self._active_round}: {where}; rerun the same command to resume"

    # ------------------------------------------------------------------ reporting
    @staticmethod
    def _round_line(rec: Mapping) -> str:
        ev = ""
        if rec.get("eval_ds") is not None:
            suite = rec.get("eval_suite", "eval")
            ev = f" {suite} DS {rec['eval_ds']:.1f} SR {rec['eval_sr']:.1f}%"
        loss = rec.get("stage2_loss")
        return (
            f"[round {rec['round']}] done in {rec['wall_s']:.0f}s: beta {rec['beta']:.2f}, "
            f"{rec['episodes']} episodes, {rec['samples']} samples ({rec['collect_sps']:.1f}/s), "
            f"buffer {rec['buffer']}, {rec['clusters_used']} clusters, stage II loss "
            f"{loss if loss is None else round(loss, 3)}{ev}"
        )

    def summary(self, wall_s: float) -> dict:
        from caps_rl.data.buffer import stored_column

        ids = stored_column(self.rb, "cluster_id") if len(self.rb) else torch.zeros(0)
        out = {
            "run_dir": self.run_dir,
            "rounds": len(self.history),
            "samples_written": self.samples_written,
            "buffer_size": len(self.rb),
            "overwritten": self.samples_written - len(self.rb),
            "refused": self.refused,
            "dropped_episodes": self.dropped,
            "clusters_used": int(torch.unique(ids[ids >= 0]).numel()) if len(ids) else 0,
            "num_clusters": self.cfg.sampler.num_clusters,
            "sampler": self.cfg.sampler.name,
            "history": plain(self.history),
            "selective": self._selective_summary(),
            "final_eval": self.final_eval,
            "wandb_mode": self._wandb_mode,
            "wandb_run_id": self.run_id,
            "wandb_run_path": self._wandb_path,
            "wall_s": wall_s,
            "resumed_at": self.resumed_at,
        }
        _write_json(os.path.join(self.run_dir, "summary.json"), out)
        return out

    def _selective_summary(self) -> dict | None:
        """Selective capture over the run's rounds (offered, kept) and the buffer it left; None
        when the run does not use it."""
        if self.capture is None:
            return None
        offered = sum(int(h.get("selective_offered", 0)) for h in self.history)
        kept = sum(int(h.get("selective_kept", 0)) for h in self.history)
        last = self.history[-1] if self.history else {}
        return {
            "target_share": self.capture.target_share,
            "min_keep": self.capture.min_keep,
            "offered": offered,
            "kept": kept,
            "kept_fraction": kept / offered if offered else 1.0,
            "buffer_cluster_entropy": last.get("buffer_cluster_entropy"),
            "buffer_rare_share": last.get("buffer_rare_share"),
        }

    @staticmethod
    def format_summary(s: Mapping) -> str:
        lines = [
            f"caps-rl continual run {s['run_dir']}: {s['rounds']} rounds, sampler={s['sampler']}",
            f"{'round':>5} {'beta':>5} {'episodes':>8} {'samples':>7} {'buffer':>7} {'clusters':>8} "
            f"{'stage2':>7} {'DS':>6} {'SR%':>6} {'wall[s]':>7}",
        ]
        for h in s["history"]:
            ds = "-" if h.get("eval_ds") is None else f"{h['eval_ds']:.1f}"
            sr = "-" if h.get("eval_sr") is None else f"{h['eval_sr']:.1f}"
            loss = "-" if h.get("stage2_loss") is None else f"{h['stage2_loss']:.3f}"
            lines.append(
                f"{h['round']:>5} {h['beta']:>5.2f} {h['episodes']:>8} {h['samples']:>7} "
                f"{h['buffer']:>7} {h['clusters_used']:>8} {loss:>7} {ds:>6} {sr:>6} {h['wall_s']:>7.0f}"
            )
        lines.append(
            f"samples: {s['samples_written']} written, {s['buffer_size']} in the buffer "
            f"({s['overwritten']} overwritten), {s['refused']} refused (non-finite), "
            f"{s['dropped_episodes']} episodes dropped; clusters used: {s['clusters_used']}/{s['num_clusters']}"
        )
        clusters = next((h["clusters"] for h in reversed(s["history"]) if "clusters" in h), None)
        if clusters:
            lift = clusters.get("alpha_1.0/critical_lift")
            rare = clusters.get("alpha_1.0/rare_lift")
            lines.append(
                f"clusters of the final buffer: perplexity {clusters['buffer_perplexity']:.1f} over "
                f"{int(clusters['codes_used'])} codes, Gini {clusters['gini']:.2f}; draws at alpha 1: "
                f"critical {'-' if lift is None else f'{lift:.2f}x'}, rare-family "
                f"{'-' if rare is None else f'{rare:.2f}x'} the buffer's share; NMI with the "
                f"oracle id {clusters['nmi_oracle']:.2f}"
            )
        if s.get("selective"):
            sc = s["selective"]
            ent, rare = sc["buffer_cluster_entropy"], sc["buffer_rare_share"]
            lines.append(
                f"selective capture (target share {sc['target_share']}, min keep "
                f"{sc['min_keep']}): kept {sc['kept']} of {sc['offered']} samples offered "
                f"({100 * sc['kept_fraction']:.1f}%); buffer cluster entropy "
                f"{'-' if ent is None else f'{ent:.2f}'} nats, rare-family share "
                f"{'-' if rare is None else f'{100 * rare:.1f}%'}"
            )
        if s.get("final_eval"):
            fe = s["final_eval"]
            suite = fe.get("suite", "bench220")
            lines.append(f"{suite}: DS {fe['ds']:.1f} SR {fe['sr']:.1f}% over {fe['n']} scenarios")
        if s["wandb_mode"] == "offline":
            lines.append(f"W&B run (offline) {s['wandb_run_id']}: {s['wandb_run_path']}")
            lines.append(
                f"  upload later: wandb sync {s['run_dir']}/wandb/offline-run-*-{s['wandb_run_id']}"
            )
        elif s["wandb_mode"] == "online":
            lines.append(f"W&B run: {s['wandb_run_path']}")
        else:
            lines.append("W&B: disabled")
        lines.append(f"wall time {s['wall_s']:.0f}s")
        return "\n".join(lines)


def run(cfg: Any, **kwargs: Any) -> dict:
    """Build a ContinualTrainer for ``cfg`` and run it (what ``scripts/continual_train.py`` calls)."""
    return ContinualTrainer(cfg, **kwargs).run()


__all__ = ["ContinualTrainer", "EPISODE_STRIDE", "eval_specs", "round_specs", "run"]
