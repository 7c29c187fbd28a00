"""CAPSPrioritizedSampler against TorchRL's RandomSampler and PrioritizedSampler (PER).

All samplers get their own full buffer of the same small TensorDict; every figure is timed for all
of them interleaved in one process (`caps_rl.bench.timing.interleaved`) and the median is reported,
with each figure's ratio to RandomSampler and to PER. `run(cfg)` returns the JSON-ready result
(config, every figure, ratios, memory, the issue's must-show checks); `format_table` prints it.
Entry point: scripts/bench_sampler.py (config: configs/benchmark.yaml).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import (
    LazyTensorStorage,
    PrioritizedSampler,
    RandomSampler,
    TensorDictReplayBuffer,
)

from caps_rl.bench.report import machine_info, markdown_table
from caps_rl.bench.timing import CLOCKS, interleaved, ratio, summary
from caps_rl.data.sampler import CAPSPrioritizedSampler

SAMPLERS = ("random", "per", "caps")
# (figure, ratio limit vs RandomSampler, ratio limit vs PER): the must-show goals
MUST_SHOW = {
    "rb_sample": (1.3, 0.5),
    "recluster_all_sample": (None, 0.5),
    "write_sample": (None, 2.0),
    "write_sample_mean": (None, 2.0),
    "dumps_loads": (None, 0.05),
}
MUST_SHOW_WORST = {"rb_sample": (1.6, 0.8)}
MEMORY_LIMIT_BYTES_PER_ITEM = 4.0
NO_RANDOM_RATIO = ("dumps_loads",)  # RandomSampler's dumps/loads are no-ops: a ratio means nothing
FIGURES = {  # key: (label, unit)
    "sampler_sample": ("sampler.sample(storage, batch)", "us"),
    "rb_sample": ("rb.sample()", "us"),
    "rb_sample_weights": ("rb.sample() with weights (CAPS beta=per_beta)", "us"),
    "recluster_all_sample": ("re-cluster all items + rb.sample()", "ms"),
    "update_small": ("update of `update` items", "us"),
    "update_small_sample": ("update of `update` items + rb.sample()", "us"),
    "write_sample": ("rb.extend(`write` items) + rb.sample(), median", "ms"),
    "write_sample_mean": ("rb.extend(`write` items) + rb.sample(), mean", "ms"),
    "dumps_loads": ("sampler.dumps + sampler.loads", "ms"),
}


def _zipf_ids(n: int, clusters: int, zipf: float, gen: torch.Generator) -> torch.Tensor:
    """n cluster ids whose cluster sizes follow rank ** -zipf, shuffled over the slots."""
    weight = torch.arange(1, clusters + 1, dtype=torch.float64) ** -zipf
    return torch.multinomial(weight / weight.sum(), n, replacement=True, generator=gen).to(
        torch.int16
    )


def _make_data(n: int, cfg: Mapping, gen: torch.Generator):
    return TensorDict(
        {
            "obs": torch.randn(n, 8, generator=gen),
            "action": torch.randn(n, 2, generator=gen),
            "reward": torch.randn(n, generator=gen),
            "cluster_id": _zipf_ids(n, cfg["clusters"], cfg["zipf"], gen),
        },
        batch_size=[n],
    )


def _make_buffers(cfg: Mapping, data) -> dict[str, Any]:
    pass

    n = cfg["items"]
    samplers = {
        "random": RandomSampler(),
        "per": PrioritizedSampler(n, alpha=cfg["per_alpha"], beta=cfg["per_beta"]),
        "caps": CAPSPrioritizedSampler(
            n, num_clusters=cfg["clusters"], alpha=cfg["caps_alpha"], beta=cfg["caps_beta"]
        ),
    }
    buffers = {}
    for name, sampler in samplers.items():
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(n), sampler=sampler, batch_size=cfg["batch"]
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rb.extend(data)
        rb.set_rng(torch.Generator().manual_seed(cfg["seed"]))
        buffers[name] = rb
    return buffers


def _caps_memory(sampler, items: int) -> dict[str, Any]:
    """Exact bytes of the CAPS state: arrays growing with the capacity (per item) and O(K) ones.

    "peak" counts a full pending overlay (capacity / 8 entries). Transients are not counted: a
    rebuild holds per-block sort orders next to the new perm (2 bytes/item) while it runs, and merging
    pending chunks briefly doubles the pending list.
    """
    arrays = dict(sampler._arrays())  # codes, perm, seg_end, main_counts, pending, pending_bits
    arrays["segbase"] = sampler._segbase
    if sampler._seg_guide is not None:
        arrays["seg_guide"] = sampler._seg_guide
    fixed = {  # O(num_clusters)
        "main_counts": arrays.pop("main_counts"),
        "main_start": sampler._main_start,
        "counts": sampler._counts,
    }
    if getattr(sampler, "_group_guide", None) is not None:
        fixed["group_guide"] = sampler._group_guide
    now = sum(int(a.nbytes) for a in arrays.values())
    peak = now - arrays["pending"].nbytes + sampler._pending_cap * np.dtype(np.int32).itemsize
    return {
        "bytes_per_item_now": now / items,
        "bytes_per_item_peak": peak / items,
        "bytes_fixed": sum(int(a.nbytes) for a in fixed.values()),
        "arrays": {k: int(v.nbytes) for k, v in {**arrays, **fixed}.items()},
    }


_PROBE = """
import gc, os, sys
from torchrl.data import PrioritizedSampler
def rss():
    gc.collect()
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
before = rss()
per = PrioritizedSampler(int(sys.argv[1]), alpha=0.6, beta=0.4)  # allocates both trees in full
print(rss() - before)
"""


def _per_rss_probe(n: int) -> float | None:
    """Resident bytes per item of a fresh PrioritizedSampler (C++ trees), in a clean process."""
    try:
        out = subprocess.run(
            [sys.executable, "-c", _PROBE, str(n)],
            capture_output=True,
            text=True,
            timeout=600,
            check=True,
        ).stdout.split()
        return int(out[-1]) / n
    except (subprocess.SubprocessError, ValueError, IndexError, OSError):
        return None


def run(cfg: Mapping) -> dict[str, Any]:
    """Runs every figure and returns the results dict (the JSON written by main)."""
    cfg = dict(cfg)
    n, batch = int(cfg["items"]), int(cfg["batch"])
    if n < max(cfg["write"], cfg["update"], batch):
        raise ValueError(f"items={n} must be at least write, update and batch")
    if cfg["clock"] not in CLOCKS:
        raise ValueError(f"clock must be one of {CLOCKS}, got clock={cfg['clock']!r}")
    if cfg["threads"]:
        torch.set_num_threads(int(cfg["threads"]))
    gen = torch.Generator().manual_seed(cfg["seed"])
    data = _make_data(n, cfg, gen)
    buffers = _make_buffers(cfg, data)
    rbs = {k: buffers[k] for k in SAMPLERS}
    caps, per = rbs["caps"].sampler, rbs["per"].sampler
    caps.sample(rbs["caps"].storage, batch)  # first index build, outside the timings
    figures: dict[str, dict[str, dict[str, Any]]] = {}
    reps, inner = int(cfg["repeats"]), int(cfg["inner"])

    def record(key: str, times: dict[str, list[tuple[float, float]]]) -> None:
        unit = FIGURES[key][1]
        figures[key] = {name: summary(t, unit, cfg["clock"]) for name, t in times.items()}
        row = ", ".join(
            f"{k} {v['median_process']:.1f} cpu / {v['median_wall']:.1f} wall"
            for k, v in figures[key].items()
        )
        print(f"  {key} [{unit}]: {row}", file=sys.stderr, flush=True)

    # 1-2: sampling
    record(
        "sampler_sample",
        interleaved(
            {k: (lambda rb=rb: rb.sampler.sample(rb.storage, batch)) for k, rb in rbs.items()},
            reps,
            inner,
        ),
    )
    record("rb_sample", interleaved({k: rb.sample for k, rb in rbs.items()}, reps, inner))
    caps.beta = cfg["per_beta"]
    record("rb_sample_weights", interleaved({k: rb.sample for k, rb in rbs.items()}, reps, inner))
    caps.beta = cfg["caps_beta"]

    # 3: re-clustering every item, then one sample
    all_index = torch.arange(n)
    id_sets = [_zipf_ids(n, cfg["clusters"], cfg["zipf"], gen) for _ in range(2)]
    prio_sets = [torch.rand(n, generator=gen) + 1e-3 for _ in range(2)]
    state = {"caps": 0, "per": 0}

    def recluster_caps():
        state["caps"] ^= 1
        caps.update_clusters(all_index, id_sets[state["caps"]])
        rbs["caps"].sample()

    def recluster_per():
        state["per"] ^= 1
        per.update_priority(all_index, prio_sets[state["per"]])
        rbs["per"].sample()

    record(
        "recluster_all_sample",
        interleaved({"per": recluster_per, "caps": recluster_caps}, reps, 1),
    )

    # 4: a small update (alone, and followed by one sample)
    small = cfg["update"]
    small_index = [torch.randint(n, (small,), generator=gen) for _ in range(8)]
    small_ids = [_zipf_ids(small, cfg["clusters"], cfg["zipf"], gen) for _ in range(8)]
    small_prio = [torch.rand(small, generator=gen) + 1e-3 for _ in range(8)]
    turn = {"caps": 0, "per": 0}

    def update_caps(sample: bool):
        i = turn["caps"] = (turn["caps"] + 1) % 8
        caps.update_clusters(small_index[i], small_ids[i])
        if sample:
            rbs["caps"].sample()

    def update_per(sample: bool):
        i = turn["per"] = (turn["per"] + 1) % 8
        per.update_priority(small_index[i], small_prio[i])
        if sample:
            rbs["per"].sample()

    record(
        "update_small",
        interleaved(
            {"per": lambda: update_per(False), "caps": lambda: update_caps(False)}, reps, inner
        ),
    )
    record(
        "update_small_sample",
        interleaved(
            {"per": lambda: update_per(True), "caps": lambda: update_caps(True)}, reps, inner
        ),
    )

    # 5: the online pattern: write `write` items into the full buffer, then sample
    chunks = [_make_data(cfg["write"], cfg, gen) for _ in range(4)]
    wturn = dict.fromkeys(SAMPLERS, 0)

    def write_sample(name: str):
        wturn[name] = (wturn[name] + 1) % len(chunks)
        rbs[name].extend(chunks[wturn[name]].clone())
        rbs[name].sample()

    times = interleaved(
        {k: (lambda k=k: write_sample(k)) for k in SAMPLERS}, int(cfg["write_repeats"]), 1
    )
    record("write_sample", times)
    figures["write_sample_mean"] = figures["write_sample"]  # same runs; the mean is the figure

    # 6: dumps + loads of the sampler
    tmp = Path(tempfile.mkdtemp(prefix="bench_sampler_"))

    def dumps_loads(name: str):
        sampler = rbs[name].sampler
        sampler.dumps(tmp / name)
        sampler.loads(tmp / name)

    slow = {"per": lambda: dumps_loads("per")}  # seconds per call: fewer repeats, after the rest
    fast = {k: (lambda k=k: dumps_loads(k)) for k in ("random", "caps")}
    try:
        times = interleaved(fast, reps, 1)
        times["per"] = interleaved(slow, int(cfg["slow_repeats"]), 1, warmup=0)["per"]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    record("dumps_loads", times)

    # 7: memory beyond the storage
    memory = {"caps": _caps_memory(caps, n)}
    per_rss = _per_rss_probe(n) if cfg.get("memory_probe", True) else None
    memory["per"] = {"rss_bytes_per_item": per_rss}

    return _finish(cfg, figures, memory)


def _finish(cfg: Mapping, figures: dict, memory: dict) -> dict[str, Any]:
    ratios, checks = {}, {}

    def within(got, limits) -> bool:
        return all(
            lim is None or (g is not None and g <= lim) for g, lim in zip(got, limits, strict=True)
        )

    for key, row in figures.items():
        stat = "mean" if key == "write_sample_mean" else "median"
        caps = row["caps"][stat]
        random = None if key in NO_RANDOM_RATIO else row.get("random", {}).get(stat)
        ratios[key] = {
            "caps_vs_random": ratio(caps, random),
            "caps_vs_per": ratio(caps, row.get("per", {}).get(stat)),
        }
        if key in MUST_SHOW:
            got = (ratios[key]["caps_vs_random"], ratios[key]["caps_vs_per"])
            checks[key] = {
                "goal": MUST_SHOW[key],
                "ratios": got,
                "pass": within(got, MUST_SHOW[key]),
            }
            if key in MUST_SHOW_WORST:
                checks[key]["worst"] = MUST_SHOW_WORST[key]
                checks[key]["pass_worst"] = within(got, MUST_SHOW_WORST[key])
    peak = memory["caps"]["bytes_per_item_peak"]
    checks["memory"] = {
        "goal": MEMORY_LIMIT_BYTES_PER_ITEM,
        "bytes_per_item_peak": peak,
        "pass": peak <= MEMORY_LIMIT_BYTES_PER_ITEM,
    }
    return {
        "config": dict(cfg),
        "machine": machine_info(clock=cfg["clock"]),
        "figures": {k: v for k, v in figures.items() if k != "write_sample_mean"},
        "ratios": ratios,
        "memory": memory,
        "must_show": checks,
    }


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.2f}"


def format_table(result: Mapping) -> str:
    """Markdown table: one row per figure, medians per sampler and CAPS's ratios."""
    figures, ratios = result["figures"], result["ratios"]

    def rcell(value):
        return "-" if value is None else f"{value:.2f}x"

    rows = []
    for key, (label, unit) in FIGURES.items():
        row = figures["write_sample" if key == "write_sample_mean" else key]
        stat = "mean" if key == "write_sample_mean" else "median"
        cells = [f"{row[n][stat]:.1f}" if n in row else "-" for n in SAMPLERS]
        r = ratios[key]
        rows.append(
            [f"{label} [{unit}]", *cells, rcell(r["caps_vs_random"]), rcell(r["caps_vs_per"])]
        )
    mem = result["memory"]
    rows.append(
        [
            "memory beyond storage [bytes/item]",
            0,
            f"{_fmt(mem['per']['rss_bytes_per_item'])} (RSS of its trees)",
            f"{mem['caps']['bytes_per_item_now']:.2f} now, "
            f"{mem['caps']['bytes_per_item_peak']:.2f} peak, + "
            f"{mem['caps']['bytes_fixed'] / 1024:.0f} KiB O(K) (exact array bytes)",
            "-",
            "-",
        ]
    )
    header = ["figure", "RandomSampler", "PER", "CAPS", "CAPS / Random", "CAPS / PER"]
    table = markdown_table(header, rows)

    def ratios_text(got) -> str:
        return " / ".join("-" if g is None else f"{g:.2f}x" for g in got)

    def goal_text(goal) -> str:
        return " / ".join("-" if g is None else f"<= {g}x" for g in goal)

    checks = []
    for key, c in result["must_show"].items():
        if key == "memory":
            checks.append(
                f"- memory: {'PASS' if c['pass'] else 'FAIL'} "
                f"{c['bytes_per_item_peak']:.2f} bytes/item (goal <= {c['goal']})"
            )
            continue
        line = (
            f"- {key}: {'PASS' if c['pass'] else 'FAIL'} vs Random / PER "
            f"{ratios_text(c['ratios'])} (goal {goal_text(c['goal'])})"
        )
        if "pass_worst" in c:
            line += (
                f"; worst-case bound ({goal_text(c['worst'])}) "
                f"{'PASS' if c['pass_worst'] else 'FAIL'}"
            )
        checks.append(line)
    machine = result["machine"]
    note = (
        f"\nclock: {machine['clock']} (median of interleaved repeats), torch threads: "
        f"{machine['torch_threads']}, cpus: {machine['cpus']}, load average at the end: "
        f"{', '.join(f'{x:.1f}' for x in machine['load_average'])}"
    )
    return table + note + "\n\nMust show:\n" + "\n".join(checks)
