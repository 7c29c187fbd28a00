"""One bench_train measurement in a fresh process, against whichever `caps_rl` is on sys.path.

`caps_rl.bench.train` runs this file (``python -c`` + runpy, cwd and PYTHONPATH = a source tree)
once for today's code (a checkout of the base commit) and once for this tree, so it may only use
APIs that both have: `caps_rl.config.to_config`, the models, `load_buffer`, `run_stage1`,
`run_stage2`, `make_optimizer`. Reads one JSON argument, prints one JSON line (prefixed, after
whatever else the libraries print):

  stage2: `run_stage2` for `steps` x `batch_size` draws of the buffer's own sampler (seeded);
  stage1: `run_stage1` for `steps` uniform draws, then `relabel` of the whole buffer;
  each on a model freshly built from `seed`, after an untimed warm-up run (and relabel) on a
  throwaway copy (first calls import modules and size allocations: not what a round costs),
  timed on process CPU time and wall; then the loss of the trained model on a fixed held-out
  set of `eval_samples` buffer samples (the same set for both trees), in eval mode.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from dataclasses import fields, replace

import torch

from caps_rl.config import ModelConfig, to_config
from caps_rl.data.buffer import load_buffer
from caps_rl.models.planner import Planner, PlannerConfig, Stage1Config, Stage1Model
from caps_rl.models.vq import VQConfig
from caps_rl.train.losses import PLANNER_KEYS, STAGE1_KEYS
from caps_rl.train.stage1 import relabel, run_stage1
from caps_rl.train.stage2 import run_stage2

RESULT_PREFIX = "BENCH_TRAIN_RESULT "
WARMUP_STEPS = 3  # untimed steps first: lazy inits, allocator warm-up
# model keys added after some base commits, with the value every run had before: (group, key, value)
ADDED_KEYS = (
    ("", "stage1_future", "hindsight"),
    ("", "conditional", False),
    ("", "rvq", None),  # None: any value (used only with quantizer=rvq, which such a tree refuses)
    ("vq", "restart", "recent"),
    ("vq", "dead_after_samples", 0),
)


def _configs(spec: dict):
    model = dict(spec["model"])
    known = {f.name for f in fields(ModelConfig)}
    if "quantizer" not in known:  # the old side of a run: a tree from before FSQ, so the VQ
        if model.pop("quantizer", "vq") != "vq":
            raise ValueError("model.quantizer=fsq: the tree measured here has no FSQ quantiser")
        model.pop("fsq", None)
    # keys added later: a tree from before them ran as their defaults; anything else it cannot run
    vq_known = {f.name for f in fields(VQConfig)}
    model["vq"] = dict(model.get("vq", {}))
    for where, key, default in ADDED_KEYS:
        table, names = (model["vq"], vq_known) if where == "vq" else (model, known)
        if key in table and key not in names:
            value = table.pop(key)
            if default is not None and value != default:
                raise ValueError(
                    f"model.{where + '.' if where else ''}{key}={value!r}: the tree measured here "
                    "does not have it"
                )
    m = to_config({"model": model}).model
    planner = PlannerConfig(encoder=replace(m.encoder, use_future=False), decoder=m.decoder)
    quantizer = {"quantizer": m.quantizer, "fsq": m.fsq} if "quantizer" in known else {}
    designs = (
        {"future": m.stage1_future, "conditional": m.conditional, "rvq": m.rvq}
        if "stage1_future" in known
        else {}
    )
    stage1 = Stage1Config(
        encoder=replace(m.encoder, use_future=True),
        decoder=m.decoder,
        vq=m.vq,
        vq_weight=1.0,
        **quantizer,
        **designs,
    )
    return planner, stage1


def _build(stage: str, spec: dict):
    pass

    planner_cfg, stage1_cfg = _configs(spec)
    torch.manual_seed(spec["seed"])
    return Planner(planner_cfg) if stage == "stage2" else Stage1Model(stage1_cfg)


def _eval_loss(model, rb, keys, n: int, batch: int, device) -> float:
    """Mean training loss over the first n stored samples (planner: imitation; stage I: total)."""
    model.eval()
    total = 0.0
    with torch.no_grad():
        for start in range(0, n, batch):
            idx = torch.arange(start, min(start + batch, n))
            td = rb.storage.get(idx).select(*keys).to(device)
            total += float(model(td)["loss"]) * len(idx)
    model.train()
    return total / n


def _clocked(fn):
    """(fn(), wall s, process CPU s). The timer of a tree that has no caps_rl.bench (the base)."""
    w0, c0 = time.perf_counter(), time.process_time()
    value = fn()
    return value, time.perf_counter() - w0, time.process_time() - c0


def measure(spec: dict) -> dict:
    torch.set_num_threads(int(spec["threads"]))
    device = torch.device(spec["device"])
    out: dict = {"torch_threads": torch.get_num_threads()}
    steps, batch = int(spec["steps"]), int(spec["batch_size"])
    for stage in spec["stages"]:
        rb, _ = load_buffer(spec["data"], scratch_dir=tempfile.mkdtemp(prefix="bench_train_"))
        run = {"batch_size": batch, "lr": spec["lr"], "seed": spec["seed"], "progress": False}
        run["device"] = spec["device"]

        def train(model, steps, stage=stage, rb=rb, run=run):
            if stage == "stage2":
                return run_stage2(model, None, rb, {**run, "steps": steps})
            return run_stage1(model, rb, {**run, "steps": steps, "relabel": False})

        warm = _build(stage, spec).to(device)
        train(warm, WARMUP_STEPS)
        if stage == "stage1":  # its first call imports the clustering modules (seconds)
            relabel(warm, rb, batch_size=int(spec["relabel_batch_size"]))
        model = _build(stage, spec).to(device)
        start = sum(float(p.double().sum()) for p in model.parameters())
        stats, wall, cpu = _clocked(lambda model=model, train=train: train(model, steps))
        keys = PLANNER_KEYS if stage == "stage2" else STAGE1_KEYS
        n_eval = min(int(spec["eval_samples"]), len(rb))
        res = {
            "samples": steps * batch,
            "train_wall_s": wall,
            "train_cpu_s": cpu,
            "param_checksum_start": start,
            "params": sum(p.numel() for p in model.parameters()),
            "loss_first": stats["loss_first"],
            "loss_last": stats["loss_last"],
            "loss_mean": stats["loss"],
            "eval_loss": _eval_loss(model, rb, keys, n_eval, 256, device),
            "eval_samples": n_eval,
        }
        if stage == "stage1":  # the trained stage I model labels the whole buffer
            size = int(spec["relabel_batch_size"])
            _, wall, cpu = _clocked(
                lambda model=model, rb=rb, size=size: relabel(model, rb, batch_size=size)
            )
            res.update(relabel_samples=len(rb), relabel_wall_s=wall, relabel_cpu_s=cpu)
        out[stage] = res
    return out


if __name__ == "__main__":
    result = measure(json.loads(sys.argv[1]))
    print(RESULT_PREFIX + json.dumps(result), flush=True)
