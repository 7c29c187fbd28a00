"""Closed-loop suites: a list of scenarios with one policy -> metric rows (``caps_rl.eval.rollout``
drives each one).

``run_suite`` fans scenarios out to worker processes (``caps_rl.workers.worker_context``: never
forked from this process, so no inherited simulator state). Each worker builds its own driver once
and resets it per episode, and every ``Scenario`` is deterministic from its spec, so a row does not
depend on which worker ran it. A scenario that raises becomes an error row (DS 0, a failure) instead of ending the suite.
"""

from __future__ import annotations

import os
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import numpy as np
from tqdm import tqdm

from caps_rl.eval.metrics import aggregate, episode_metrics, error_row
from caps_rl.eval.policies import Driver
from caps_rl.eval.probe import embed_recording, probe_figure
from caps_rl.eval.recording import record_episode, video_frames
from caps_rl.eval.rollout import (
    _build_driver,
    _policy_name,
    make_scenario,
    run_episode,
    run_lockstep,
)
from caps_rl.models.files import load_stage1
from caps_rl.sim.contract import DT
from caps_rl.sim.scenarios import FAMILIES, suite
from caps_rl.workers import children_ignore_sigint, worker_context, worker_init

# ----------------------------------------------------------------------------- per-step measurements


# ----------------------------------------------------------------------------- one episode


# ----------------------------------------------------------------------------- a suite

_WORKER: dict[str, Any] = {}


def render_frame(scenario) -> np.ndarray | None:
    """RGB frame of the scenario (highway-env's offscreen viewer); None if rendering is unavailable.

    Rendering only draws: it does not touch the simulation state, so a recorded run scores the same.
    """
    env = scenario.env
    if getattr(env, "render_mode", None) != "rgb_array":
        env.render_mode = "rgb_array"
    return env.render()


VIDEO_EVERY = 2  # [control steps] a frame every 0.2 s (5 fps): one per replan


def save_gif(frames: Sequence[np.ndarray], path: str, fps: float = 1.0 / (VIDEO_EVERY * DT)) -> str:
    """Write frames as an animated GIF (Pillow, a matplotlib dependency)."""
    from PIL import Image

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path


def _worker_stage1(path: str | None):
    """This process's stage I model of ``path`` (loaded once), or None."""
    if not path:
        return None
    if _WORKER.get("stage1_path") != path:
        _WORKER["stage1"] = load_stage1(path)
        _WORKER["stage1_path"] = path
    return _WORKER["stage1"]


def _record_failure(
    spec,
    driver,
    name: str,
    video_dir: str | None,
    stage1: str | None,
    probe_dir: str | None,
    scenario_factory,
    keyframes=None,
) -> dict:
    """One recorded rollout -> its row, with ``video`` (an annotated GIF, see
    ``caps_rl.eval.recording``) and ``probe`` (the key-frame probe PNG, needs ``stage1``) of a
    failed scenario."""
    rec = record_episode(
        spec,
        driver,
        render=bool(video_dir),
        scenes=bool(stage1),
        scenario_factory=scenario_factory,
    )
    row = dict(rec.row)
    row["outcome"] = rec.outcome
    if row.get("success", False):
        return row
    stem = f"{spec.family}_{spec.seed}_{name}"
    probe = None
    try:
        model = _worker_stage1(stage1)
        if model is not None and rec.scenes is not None:
            probe = embed_recording(model, rec, keyframes)
            row["cluster_ids"] = [int(c) for c in probe.codes]
    except Exception as exc:  # noqa: BLE001 - a label is a bonus; the score stands
        row["probe_error"] = f"{type(exc).__name__}: {exc}"
    if video_dir:
        try:
            frames = video_frames(rec, None if probe is None else probe.codes)
            row["video"] = save_gif(frames, os.path.join(video_dir, stem + ".gif"))
        except Exception as exc:  # noqa: BLE001 - a video is a bonus; the score stands
            row["video_error"] = f"{type(exc).__name__}: {exc}"
    if probe_dir and probe is not None:
        try:
            row["probe"] = probe_figure(rec, probe, os.path.join(probe_dir, stem + "_probe.png"))
        except Exception as exc:  # noqa: BLE001
            row["probe_error"] = f"{type(exc).__name__}: {exc}"
    return row


def _worker_driver(policy, driver_kwargs: dict | None) -> Driver:
    """This process's driver for (policy, kwargs): built once, reused for every scenario."""
    key = (_policy_name(policy), repr(sorted((driver_kwargs or {}).items())))
    if _WORKER.get("key") != key:
        _WORKER["driver"] = _build_driver(policy, driver_kwargs)
        _WORKER["key"] = key
    return _WORKER["driver"]


def evaluate_spec(
    spec,
    policy,
    driver_kwargs: dict | None = None,
    video_dir: str | None = None,
    scenario_factory: Callable[[Any], Any] | None = None,
    stage1: str | None = None,
    probe_dir: str | None = None,
    keyframes=None,
) -> dict:
    """One scenario -> its metric row; any exception becomes an error row.

    The driver is built once per process (cached) and reset per episode. With ``video_dir``, a
    failed scenario (no success) leaves ``<family>_<seed>_<policy>.gif`` there (row key ``video``):
    highway-env's view around the ego with the learner's and the expert's plans, time, speed, the
    cluster id of the frame (with ``stage1``, a stage I checkpoint) and what ended the episode.
    With ``stage1`` and ``probe_dir``, a failure also leaves its key-frame probe PNG there (row
    key ``probe``, ``caps_rl.eval.probe``; ``keyframes``: its ``KeyframeRule``).
    """
    name = _policy_name(policy)
    try:
        driver = _worker_driver(policy, driver_kwargs)
        factory = scenario_factory or make_scenario
        if video_dir or (stage1 and probe_dir):
            return _record_failure(
                spec, driver, name, video_dir, stage1, probe_dir, factory, keyframes
            )
        return episode_metrics(run_episode(spec, driver, scenario_factory=factory))
    except Exception as exc:  # noqa: BLE001 - recorded, not swallowed: the row carries it
        _WORKER.pop("key", None)  # rebuild the driver next time, its state may be broken
        row = error_row(spec.family, spec.seed, name, f"{type(exc).__name__}: {exc}")
        row["traceback"] = traceback.format_exc(limit=-6)
        return row


def evaluate_specs(
    specs: Sequence,
    policy,
    driver_kwargs: dict | None = None,
    video_dir: str | None = None,
    scenario_factory: Callable[[Any], Any] | None = None,
) -> list[dict]:
    """Several scenarios -> their rows: side by side in lock-step (``run_lockstep``) when the
    driver plans in batches and no videos are asked for, one after the other otherwise."""
    specs = list(specs)
    try:
        driver = _worker_driver(policy, driver_kwargs)
    except Exception:  # noqa: BLE001 - evaluate_spec turns it into error rows
        driver = None
    if len(specs) == 1 or video_dir or not hasattr(driver, "plan_scenes"):
        return [evaluate_spec(s, policy, driver_kwargs, video_dir, scenario_factory) for s in specs]
    rows = []
    for spec, log in zip(
        specs, run_lockstep(specs, driver, scenario_factory or make_scenario), strict=True
    ):
        if isinstance(log, BaseException):
            row = error_row(spec.family, spec.seed, driver.name, f"{type(log).__name__}: {log}")
            row["traceback"] = "".join(traceback.format_exception(log, limit=-6))
        else:
            row = episode_metrics(log)
        rows.append(row)
    return rows


def run_suite(
    specs: Sequence,
    policy: str | Callable[..., Driver],
    workers: int = 1,
    progress: bool = True,
    driver_kwargs: dict | None = None,
    video_dir: str | None = None,
    scenario_factory: Callable[[Any], Any] | None = None,
    batch: int = 1,
) -> list[dict]:
    """Run every spec closed loop; rows in the order of ``specs``.

    ``policy`` is a registry name (``make_driver``) or a picklable driver factory. ``workers`` <= 1
    runs in this process; more uses that many worker processes. ``batch`` > 1 hands each
    worker runs of that many consecutive scenarios, driven in lock-step so that a learned planner
    plans for all of them in one batch (rule-based drivers run them one after the other). A
    scenario that raises, or a worker that dies, gives an error row for that scenario.
    ``video_dir``: GIFs of failures. ``scenario_factory(spec)`` replaces ``Scenario`` (tests; must
    be picklable with workers > 1).
    """
    specs = list(specs)
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be an int >= 1, got {batch!r}")
    _build_driver(policy, driver_kwargs)  # fail fast (bad name / kwargs) before any rollout
    name = _policy_name(policy)
    rows: list[dict | None] = [None] * len(specs)
    chunks = [list(range(i, min(i + batch, len(specs)))) for i in range(0, len(specs), batch)]
    bar = tqdm(
        total=len(specs), desc=f"eval {name}", unit="scn", disable=not progress, dynamic_ncols=True
    )

    try:
        if workers <= 1 or len(chunks) <= 1:
            for chunk in chunks:
                out = evaluate_specs(
                    [specs[i] for i in chunk], policy, driver_kwargs, video_dir, scenario_factory
                )
                for i, row in zip(chunk, out, strict=True):
                    rows[i] = row
                bar.update(len(chunk))
        else:
            ctx = worker_context()
            pool = ProcessPoolExecutor(
                max_workers=min(workers, len(chunks)), mp_context=ctx, initializer=worker_init
            )
            try:
                with children_ignore_sigint():  # the workers start on submit
                    futures = {
                        pool.submit(
                            evaluate_specs,
                            [specs[i] for i in chunk],
                            policy,
                            driver_kwargs,
                            video_dir,
                            scenario_factory,
                        ): chunk
                        for chunk in chunks
                    }
                for fut in as_completed(futures):
                    chunk = futures[fut]
                    try:
                        out = fut.result()
                    except BrokenProcessPool as exc:
                        out = [
                            error_row(specs[i].family, specs[i].seed, name, f"worker died: {exc}")
                            for i in chunk
                        ]
                    for i, row in zip(chunk, out, strict=True):
                        rows[i] = row
                    bar.update(len(chunk))
            except BaseException:  # a stop or a bug here: do not wait for the rest of the suite
                workers_now = list((pool._processes or {}).values())  # no public handle on them
                pool.shutdown(wait=False, cancel_futures=True)
                for proc in workers_now:  # a running scenario would finish first otherwise
                    proc.terminate()
                raise
            pool.shutdown()
    finally:
        bar.close()
    return rows  # type: ignore[return-value]


def evaluate_suite(
    specs: Sequence,
    policy: str | Callable[..., Driver],
    *,
    workers: int = 1,
    batch: int = 1,
    progress: bool = True,
    driver_kwargs: dict | None = None,
    video_dir: str | None = None,
) -> dict:
    """``run_suite`` and its aggregate: ``{"overall", "families", "scenarios", "wall_s"}``, the
    result every evaluation writes (the trainer's rounds, the grid's final suites, evaluate.py);
    each caller adds its own keys."""
    t0 = time.perf_counter()
    rows = run_suite(
        specs,
        policy,
        workers=workers,
        progress=progress,
        driver_kwargs=driver_kwargs,
        video_dir=video_dir,
        batch=batch,
    )
    result = aggregate(rows, family_order=FAMILIES)
    result["scenarios"] = rows
    result["wall_s"] = time.perf_counter() - t0
    return result


LIMITS = ("prefix", "per_family")  # how a limit cuts a suite (limit_specs)


def limit_specs(specs: Sequence, limit: int | None, how: str) -> list:
    """The first ``limit`` of ``specs`` (None: all): ``prefix`` in suite order (evaluate.py's
    ``limit``: ``limit=11`` of bench220 is 11 cruise scenarios), or ``per_family`` round-robin over
    the families (the trainer's and the grid's: ``limit=11`` of ``quick`` is one of every family)."""
    if how not in LIMITS:
        raise ValueError(f"limit_specs: how={how!r}; valid: {', '.join(LIMITS)}")
    specs = list(specs)
    if limit is None or limit >= len(specs):
        return specs
    if how == "prefix":
        return specs[:limit]
    by_family: dict[str, list] = {}
    for s in specs:
        by_family.setdefault(s.family, []).append(s)
    depth = max(len(v) for v in by_family.values())
    inter = [v[i] for i in range(depth) for v in by_family.values() if i < len(v)]
    return inter[:limit]


def eval_specs(suite_name: str, limit: int | None = None) -> list:
    """A training run's or a grid cell's evaluation scenarios: the suite cut ``per_family``."""
    return limit_specs(suite(suite_name), limit, "per_family")
