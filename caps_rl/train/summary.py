"""What a continual run reports: the per-round line, the summary (printed, returned, summary.json),
and the one-line accounts of a failed write and of a stop. A mixin of ContinualTrainer."""

from __future__ import annotations

import os
from collections.abc import Mapping

import torch

from caps_rl.checkpoint import (
    latest_checkpoint,
    write_json_atomic,
)
from caps_rl.data.buffer import (
    stored_column,
)
from caps_rl.run.state import (
    plain,
)
from caps_rl.stops import StopRequested


class RunReport:
    """What a continual run reports: the per-round line, the summary (printed, returned, summary.json),"""

    def _write_failure_line(self, r: int, exc: BaseException) -> str:
        what = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        where = getattr(exc, "filename", None) or self.run_dir
        ck = latest_checkpoint(self.run_dir)
        kept = f"the last complete checkpoint {ck} is intact" if ck else "no round was completed"
        return (
            f"round {r} could not be written to {where}: {what}; {kept}; "
            "free space and rerun the same command to resume"
        ).replace("\n", " ")

    def _stopped_line(self, stop: StopRequested) -> str:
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
        write_json_atomic(os.path.join(self.run_dir, "summary.json"), out)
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
