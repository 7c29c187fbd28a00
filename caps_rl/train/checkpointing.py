"""What of a continual run a round checkpoint holds, and how a resume rebuilds it.

The trainer's state in the run dir (caps_rl.run.state's layout): the round data logs (the samples
each round inserted, immutable), the round checkpoints (TorchRL's writer and sampler dumps, the
cluster ids, state.pt) committed by renaming a complete temp folder, the per-round model files;
and, on resume, the frozen-config check, every file read before anything is touched, the buffer
replayed from the logs. A mixin of ContinualTrainer: it reads and sets the trainer's attributes."""

from __future__ import annotations

import os
import shutil
from collections.abc import Mapping
from dataclasses import asdict

import torch

from caps_rl.checkpoint import (
    CHECKPOINT_MARKER,
    CheckpointError,
    reading,
    save_checkpoint,
)
from caps_rl.config import (
    ConfigError,
    as_dict,
)
from caps_rl.data.buffer import (
    make_buffer,
    read_writer_meta,
    stored_column,
)
from caps_rl.models.files import planner_entries, trained_perception_entry
from caps_rl.run.state import (
    DATA_DIR,
    FROZEN_KEYS,
    STATE_FILE,
    STATE_VERSION,
    check_free_space,
    diff_frozen,
    frozen_models,
    fsync_dir,
    load_state,
    plain,
    remove_leftovers,
    round_logs,
)
from caps_rl.train.clusters import make_strategy


class RoundCheckpoints:
    """What of a continual run a round checkpoint holds, and how a resume rebuilds it."""

    # ------------------------------------------------------------------ construction
    def _check_frozen(self) -> None:
        """Resume: read the checkpoint's state.pt and every file the resume will read, and compare
        the frozen config keys; all before anything in run_dir is touched (CheckpointError or
        ConfigError, one line)."""
        if self.resume_from is None:
            return

        saved = load_state(self.resume_from)
        old = {k: saved["config"].get(k) for k in FROZEN_KEYS}
        new = {k: as_dict(self.cfg)[k] for k in FROZEN_KEYS}
        old["model"], new["model"] = frozen_models(old["model"], new["model"])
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
        bad = diff_frozen(old, new)
        if bad is not None:
            raise ConfigError(
                bad,
                f"differs from the run being resumed in {self.run_dir!r}; "
                "use the same value or a new run_dir",
            )

        with reading(os.path.join(self.resume_from, STATE_FILE), "trainer state"):
            self._check_resume_files(saved)  # a malformed entry of state.pt: about state.pt
        self._saved_state = saved

    def _check_resume_files(self, st: Mapping) -> None:
        """Read (without keeping) the round data logs and the writer and sampler dumps a resume from
        ``st`` needs: a missing, truncated or foreign file is a CheckpointError naming it."""
        for _ in self._round_logs(st):
            pass
        if int(st["buffer_len"]):
            read_writer_meta(os.path.join(self.resume_from, "writer"))
            folder = os.path.join(self.resume_from, "sampler")
            with reading(folder, "buffer sampler state"):
                make_strategy(self.cfg).sampler.loads(folder)  # a fresh sampler, thrown away

    def _open_run_dir(self) -> None:
        """Create (fresh run) or rebuild (resume) everything on disk; the first write of the run."""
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
            save_checkpoint(os.path.join(tmp, "slots.pt"), slots)
            fsync_dir(tmp)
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
            save_checkpoint(os.path.join(tmp, STATE_FILE), self._state())
            with open(os.path.join(tmp, CHECKPOINT_MARKER), "w") as f:
                f.write(f"round {r}\n")
                f.flush()
                os.fsync(f.fileno())
            fsync_dir(tmp)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)  # give the space back; nothing was committed
            raise
        if os.path.exists(final):  # the final eval re-commits the last round
            shutil.rmtree(final)
        os.rename(tmp, final)  # the commit point
        fsync_dir(root)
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
        folder = os.path.join(self.run_dir, "models", f"round_{r:04d}")
        if os.path.isfile(os.path.join(folder, "planner.pt")):
            return folder

        trained = trained_perception_entry(self.cfg.perception, self.cfg.noise)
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
