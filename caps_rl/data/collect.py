"""DAgger episode collection with TorchRL collectors: complete, hindsight-filled episodes [T].

What is collected. Every episode runs one `ScenarioSpec` in a `DrivingEnv` (one env step = one replan
= one sample). Per episode the driver is the expert with probability `beta` and the learned planner
otherwise (DAgger); the draw is a deterministic function of (seed, episode id), made in the main
process, so a collection is reproducible whatever the number of workers. Whoever drives, every
visited state carries the expert's plan for it (`expert_plan`, the label). When an episode ends,
its hindsight futures are filled (`scene.fill_hindsight`) and it is handed out as one TensorDict [T]
of samples: the scene keys of the contract plus `expert_driven` (bool, who drove).

Jobs and workers. A job is `(episode id, spec, expert drives?, policy version)`. `EpisodeCollector`
keeps one TorchRL collector alive across calls (`MultiAsyncCollector`, see below, or `MultiSyncCollector` over
worker processes; the single `Collector` in this process for `workers=0`) and feeds it jobs through
a queue: each worker's env (`CollectEnv`) takes the next job at every reset, and idles on cheap
"drain" frames (episode id -1, discarded) while the queue is empty, so workers balance themselves and
survive between rounds (process start-up costs seconds of imports). Planner weights travel the same
way: `collect(..., planner=...)` publishes a new version in a shared dict, and a worker's policy
loads it the first time a frame of that version reaches it. `backend="ray"` runs the same envs and
policy through TorchRL's `RayCollector` on a local Ray instance (or `ray_address`), fed the same way:
the job queue is a Ray queue and the weights live in a Ray actor (`RayWeights`), so the remote
collectors, like the worker processes, are started once and kept across rounds.

Episode assembly. The collector yields fixed-size batches in which frames of several episodes and
workers interleave. `EpisodeAssembler` groups frames by episode id (unique by construction: the
job's id is written into every frame's `meta.episode`); an episode is complete when its frame with
`("next", "done")` arrives. Its frames are ordered by `meta.step`, the observation after the last step
is appended so the last sample gets one more hindsight step, `fill_hindsight` runs on that [T + 1]
stack, and the extra frame is dropped again.

Failures. `CollectEnv` lets no exception out of the simulator: a reset or step that raises ends the
episode on an error frame (`info.error`), and the next reset builds a fresh `Scenario`, expert and
tracker (the env restarts in place); the assembler drops that episode and counts it. If a worker
process dies anyway, the collector is shut down, episodes in flight are dropped and counted, jobs
still queued are kept, and a new collector runs them (at most `max_worker_restarts` times per call).

Lost frames. TorchRL 0.15's `MultiAsyncCollector` keeps a queue of one batch; a worker that cannot
put its batch within 1 s (main process busy) collects again and that batch is gone. Measured here:
5 of 340 episodes lost frames, and 3 episodes never finished (the collection hung). Hence
`LosslessAsyncCollector` (a queue of one batch per worker, so a put never waits), and, as a safety
net, every frame carries its worker id: a worker's episode that is still open when the worker
shows frames of another episode is dropped as "frames lost", and once the job queue is empty and
every worker idled for two whole batches, jobs never seen are dropped too: a collection always ends.
"""

from __future__ import annotations

import functools
import queue as queue_lib
import sys
import time
import traceback
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields
from multiprocessing.managers import SyncManager
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.collectors.distributed import RayCollector
from torchrl.data import Categorical, Unbounded
from torchrl.envs import SerialEnv
from tqdm import tqdm

from caps_rl.device import DEVICES, is_device
from caps_rl.errors import ConfigError, check_int
from caps_rl.models.planner import PLANNER_IN_KEYS, Planner
from caps_rl.sim.contract import HINDSIGHT_KEY, SCENE_KEYS
from caps_rl.sim.env import DrivingEnv
from caps_rl.sim.scene import fill_hindsight
from caps_rl.workers import children_ignore_sigint, die_with_parent, worker_context, worker_init

BACKENDS = ("process", "ray")  # how the collection workers run: processes or Ray actors
DRAIN_EPISODE = -1  # meta.episode of the frames an idle worker produces (discarded)
DRAIN_SLEEP_S = 0.05  # [s] an idle worker sleeps this long per frame instead of spinning
EXPERT_KEY = "expert_driven"  # per-sample flag: the expert drove this episode (DAgger draw)
VERSION_KEY = "policy_version"  # per-frame: version of the planner weights driving (0 = none)
WORKER_KEY = "collect_worker"  # per-frame: index of the worker (env) that produced it
SAMPLE_KEYS = (*SCENE_KEYS, EXPERT_KEY)
FRAMES_PER_BATCH = 16  # [frames per worker] polling granularity of the collector
RAY_ENDLESS_BATCHES = 2**40  # RayCollector has no endless mode: a number of batches never reached


def expert_drives(episode: int, beta: float, seed: int = 0) -> bool:
    """Whether the expert drives episode `episode`: probability beta, deterministic in (seed, episode)."""
    if beta >= 1.0:
        return True
    if beta <= 0.0:
        return False
    return bool(np.random.default_rng((int(seed), int(episode))).random() < beta)


# --- policy ----------------------------------------------------------------------------------------


class MixedPolicy(TensorDictModuleBase):
    """Writes `action`: the expert's plan on expert-driven frames, the planner's plan otherwise.

    The planner's weights come from `weights[version]` (a dict shared with the main process, or a
    plain dict) and are loaded when a learner frame of a new version arrives. Drain and error frames
    replay the (zero) expert plan and never reach the planner.
    """

    def __init__(
        self, planner_cfg: Any | None = None, weights: Any | None = None, device: str = "cpu"
    ) -> None:
        super().__init__()
        self.planner_cfg = planner_cfg
        self.device = torch.device(device)  # where the planner runs; frames stay on the CPU
        self.weights = weights if weights is not None else {}
        self.version = 0
        self.planner: Planner | None = None  # built at the first learner frame
        self.in_keys = [
            "expert_plan",
            EXPERT_KEY,
            VERSION_KEY,
            ("meta", "episode"),
            ("info", "error"),
        ]
        self.out_keys = ["action"]

    def _planner(self, version: int) -> Planner:
        if self.planner_cfg is None:
            raise RuntimeError(
                "a learner-driven episode reached a collector built without planner_cfg"
            )
        if self.planner is None:
            self.planner = Planner(self.planner_cfg).eval().to(self.device)
        if version != self.version:
            try:
                state = self.weights[version]
            except KeyError as exc:
                raise RuntimeError(f"planner weights version {version} not published") from exc
            self.planner.load_state_dict(state)
            self.version = version
        return self.planner

    @torch.inference_mode()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1)
        action = flat.get("expert_plan").clone()
        learner = (
            ~flat.get(EXPERT_KEY).reshape(-1).bool()
            & (flat.get(("meta", "episode")).reshape(-1) >= 0)
            & ~flat.get(("info", "error")).reshape(-1).bool()
        )
        if bool(learner.any()):
            scene = flat.select(
                *PLANNER_IN_KEYS
            )  # only what the planner reads: no copy of the rest
            versions = flat.get(VERSION_KEY).reshape(-1)
            for version in torch.unique(versions[learner]).tolist():
                idx = (learner & (versions == version)).nonzero().squeeze(-1)
                plan = self._planner(int(version)).plan(scene[idx].to(self.device))
                action[idx] = plan.to(action)
        tensordict.set("action", action.reshape(*batch, *action.shape[1:]))
        return tensordict


def make_policy(
    planner_cfg: Any | None = None, weights: Any | None = None, device: str = "cpu"
) -> MixedPolicy:
    """Policy factory of a worker (picklable through `functools.partial`)."""
    worker_init()
    return MixedPolicy(planner_cfg, weights, device)


class RayWeights:
    """The planner weights by version, held by a Ray actor: the dict the policies of remote
    collectors read (`weights[version]`) and `EpisodeCollector.publish` writes, on any node."""

    def __init__(self, store) -> None:
        self.store = store  # the actor handle (picklable)

    @classmethod
    def create(cls) -> RayWeights:
        import ray

        @ray.remote(num_cpus=0)
        class _WeightStore:
            def __init__(self) -> None:
                self.weights: dict[int, Any] = {}

            def set(self, version: int, state) -> None:
                self.weights[version] = state

            def get(self, version: int):
                return self.weights.get(version)

            def delete(self, version: int) -> None:
                self.weights.pop(version, None)

            def versions(self) -> list[int]:
                return list(self.weights)

        return cls(_WeightStore.remote())

    def __getitem__(self, version: int):
        import ray

        state = ray.get(self.store.get.remote(version))
        if state is None:
            raise KeyError(version)
        return state

    def __setitem__(self, version: int, state) -> None:
        import ray

        ray.get(self.store.set.remote(version, state))

    def __delitem__(self, version: int) -> None:
        import ray

        ray.get(self.store.delete.remote(version))

    def keys(self) -> list[int]:
        import ray

        return ray.get(self.store.versions.remote())


# --- the env of a collection worker --------------------------------------------------------------


@dataclass(frozen=True)
class Job:
    episode: int
    spec: Any
    expert: bool = True
    version: int = 0


class _JobList:
    """A fixed list of jobs with the queue interface the env uses (tests, one-off envs)."""

    def __init__(self, jobs: Sequence[Job]) -> None:
        self._jobs = list(jobs)

    def get_nowait(self) -> Job:
        if not self._jobs:
            raise queue_lib.Empty
        return self._jobs.pop(0)


class CollectEnv(DrivingEnv):
    """A `DrivingEnv` that takes a `Job` from `jobs.get_nowait()` at every reset, idles when none.

    Exceptions of the simulator, expert or tracker end the episode on an error frame (`info.error`
    True, done) instead of killing the worker; the next reset starts afresh.
    """

    def __init__(
        self,
        jobs: Any,
        *,
        drain_sleep_s: float = DRAIN_SLEEP_S,
        worker: int = 0,
        max_episode_s: float | None = None,
        **kwargs: Any,
    ):
        super().__init__(self._job_spec, **kwargs)
        self.max_episode_s = max_episode_s
        self.jobs = _JobList(jobs) if isinstance(jobs, (list, tuple)) else jobs
        obs = self.observation_spec
        obs["info", "error"] = Categorical(2, shape=(), dtype=torch.bool, device=self.device)
        obs[EXPERT_KEY] = Categorical(2, shape=(), dtype=torch.bool, device=self.device)
        obs[VERSION_KEY] = Unbounded(shape=(), dtype=torch.int64, device=self.device)
        obs[WORKER_KEY] = Unbounded(shape=(), dtype=torch.int64, device=self.device)
        self.drain_sleep_s = float(drain_sleep_s)
        self.worker = int(worker)
        self.job: Job | None = None
        self._failed = False

    def _idle_sleep(self) -> None:
        if self.drain_sleep_s > 0:  # 0 in a worker's batch of envs (`WorkerEnvs` sleeps for all)
            time.sleep(self.drain_sleep_s)

    def _job_spec(self, rng):
        return self.job.spec

    def _mark(self, td: TensorDictBase, episode: int, error: bool) -> TensorDictBase:
        job = self.job
        td["meta", "episode"] = torch.tensor(episode)
        td["info", "error"] = torch.tensor(error)
        td[EXPERT_KEY] = torch.tensor(True if job is None else job.expert)
        td[VERSION_KEY] = torch.tensor(0 if job is None else job.version)
        td[WORKER_KEY] = torch.tensor(self.worker)
        return td

    def _blank(self, episode: int, error: bool, done: bool, step: bool) -> TensorDict:
        td = self._mark(self.observation_spec.zero(), episode, error)
        flag = torch.tensor([done], device=self.device)
        td.update({"done": flag, "terminated": flag.clone(), "truncated": torch.zeros_like(flag)})
        if step:
            td["reward"] = torch.zeros(1, device=self.device)
        return td

    def _report(self, what: str, exc: BaseException) -> None:
        job = self.job
        print(
            f"collect: worker {self.worker} episode {job.episode} ({getattr(job.spec, 'family', '?')}, "
            f"seed {getattr(job.spec, 'seed', '?')}) {what} raised {type(exc).__name__}: {exc}; "
            f"episode dropped\n{traceback.format_exc(limit=-4)}",
            file=sys.stderr,
            flush=True,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        try:
            self.job = self.jobs.get_nowait()
        except queue_lib.Empty:
            self.job = None
            self._idle_sleep()
            return self._blank(DRAIN_EPISODE, error=False, done=False, step=False)
        self._failed = False
        try:
            out = super()._reset(tensordict, **kwargs)
        except Exception as exc:  # noqa: BLE001 - reported, counted, the worker goes on
            self._report("reset", exc)
            self._failed = True
            return self._blank(self.job.episode, error=True, done=False, step=False)
        self.episode = self.job.episode
        if (
            self.max_episode_s is not None
        ):  # shorter episodes (smoke runs): the time limit truncates
            self.scenario.time_limit_s = min(float(self.scenario.time_limit_s), self.max_episode_s)
        return self._mark(out, self.job.episode, error=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.job is None:
            self._idle_sleep()
            return self._blank(DRAIN_EPISODE, error=False, done=True, step=True)
        if self._failed:
            return self._blank(self.job.episode, error=True, done=True, step=True)
        try:
            out = super()._step(tensordict)
        except Exception as exc:  # noqa: BLE001 - reported, counted, the worker goes on
            self._report("step", exc)
            self._failed = True
            return self._blank(self.job.episode, error=True, done=True, step=True)
        return self._mark(out, self.job.episode, error=False)


def make_collect_env(jobs: Any, worker: int = 0, **env_kwargs: Any) -> CollectEnv:
    """Env factory of one worker (picklable through `functools.partial`)."""
    worker_init()
    return CollectEnv(jobs, worker=worker, **env_kwargs)


def make_worker_env(jobs: Any, worker: int = 0, envs: int = 1, **env_kwargs: Any):
    """The env(s) of worker `worker`: one `CollectEnv`, or `envs` of them stepped together in a
    `WorkerEnvs` (a TorchRL `SerialEnv`, batch [envs]), so the learner's plans run as one batch.
    Each env takes its own jobs from the queue and carries its own id (`worker * envs + e`) in
    `WORKER_KEY`."""
    if envs == 1:
        return make_collect_env(jobs, worker=worker, **env_kwargs)
    worker_init()
    sleep_s = float(env_kwargs.pop("drain_sleep_s", DRAIN_SLEEP_S))
    fns = [
        functools.partial(
            CollectEnv, jobs, worker=worker * envs + e, drain_sleep_s=0.0, **env_kwargs
        )
        for e in range(envs)
    ]
    return WorkerEnvs(envs, fns, drain_sleep_s=sleep_s)


class WorkerEnvs(SerialEnv):
    """The `CollectEnv`s of one worker, stepped in lock-step. An env with no job left must not sleep
    on its own: the others of the batch still drive their episodes and would wait for it at every
    step (the end of a round ran several times slower). So the envs never sleep and the batch
    sleeps `drain_sleep_s` per step (not again in the resets of its idle envs) only once all of them
    are idle."""

    def __init__(self, *args: Any, drain_sleep_s: float = DRAIN_SLEEP_S, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.__dict__["_drain_sleep_s"] = float(drain_sleep_s)

    def _idle(self) -> bool:
        return all(env.job is None for env in self._envs)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super()._step(tensordict)
        if self._idle():
            time.sleep(self._drain_sleep_s)
        return out


# --- episode assembly ------------------------------------------------------------------------------


@dataclass
class EpisodeResult:
    """One finished job: its samples [T] (None when dropped) and its outcome."""

    episode: int
    samples: TensorDict | None
    family: int = -1
    seed: int = -1
    steps: int = 0
    expert_driven: bool = True
    completed: bool = False
    collided: bool = False
    offroad: bool = False
    critical: int = 0  # samples whose expert plan is critical
    error: str | None = None


class EpisodeAssembler:
    """Groups collector frames by `meta.episode`; finishes an episode when its done frame arrives.

    Frames also say which worker made them: a worker runs one episode at a time, so when a worker's
    newest frame belongs to another episode (or is a drain frame), any unfinished episode of that
    worker has lost frames (a collector dropped a batch) and is dropped ("frames lost") instead of
    waiting forever. `idle_batches[w]` counts the consecutive all-drain batches of worker w.
    """

    def __init__(self) -> None:
        self._parts: dict[int, list[TensorDict]] = {}
        self._worker_of: dict[int, int] = {}
        self.idle_batches: dict[int, int] = {}

    @property
    def in_flight(self) -> list[int]:
        return sorted(self._parts)

    def add(self, batch: TensorDictBase) -> list[EpisodeResult]:
        flat = batch.reshape(-1)
        episodes = flat.get(("meta", "episode")).reshape(-1)
        done = flat.get(("next", "done")).reshape(-1)
        workers = (
            flat.get(WORKER_KEY).reshape(-1)
            if WORKER_KEY in flat.keys()
            else torch.zeros_like(episodes)
        )
        finished = []
        for ep in torch.unique(episodes).tolist():
            if ep < 0:
                continue
            rows = (episodes == ep).nonzero().squeeze(-1)
            self._parts.setdefault(ep, []).append(flat[rows].clone())
            self._worker_of[ep] = int(workers[rows[-1]])
            if bool(done[rows].any()):
                finished.append(self._finish(ep))
        for w in torch.unique(workers).tolist():
            rows = (workers == w).nonzero().squeeze(-1)
            newest = int(episodes[rows[-1]])
            idle = bool((episodes[rows] < 0).all())
            self.idle_batches[w] = self.idle_batches.get(w, 0) + 1 if idle else 0
            for ep in [e for e in self._parts if self._worker_of.get(e) == w and e != newest]:
                del self._parts[ep]
                finished.append(
                    EpisodeResult(ep, None, error="frames lost (the collector dropped a batch)")
                )
        return finished

    def drop_in_flight(self, reason: str) -> list[EpisodeResult]:
        out = [EpisodeResult(ep, None, error=reason) for ep in self.in_flight]
        self._parts.clear()
        return out

    def _finish(self, ep: int) -> EpisodeResult:
        self._worker_of.pop(ep, None)
        frames = torch.cat(self._parts.pop(ep))
        frames = frames[torch.argsort(frames.get(("meta", "step")))]
        steps = frames.get(("meta", "step"))
        done = frames.get(("next", "done")).reshape(-1)
        result = EpisodeResult(
            ep,
            None,
            family=int(frames.get(("meta", "family"))[0]),
            seed=int(frames.get(("meta", "seed"))[0]),
            steps=len(frames),
            expert_driven=bool(frames.get(EXPERT_KEY)[0]),
        )
        if bool(frames.get(("info", "error")).any() | frames.get(("next", "info", "error")).any()):
            result.error = "env raised (see the worker's stderr)"
            return result
        if not torch.equal(steps, torch.arange(len(frames))) or bool(done[:-1].any()):
            result.error = f"incomplete episode: steps {steps.tolist()}"
            return result
        info = frames[-1].get(("next", "info"))
        result.completed = bool(info["completed"])
        result.collided = bool(info["collided"])
        result.offroad = bool(info["offroad"])
        # a perception model's frames carry the truth of their hindsight futures: used, then dropped
        extra = (HINDSIGHT_KEY,) if HINDSIGHT_KEY in frames.keys() else ()
        samples = frames.select(*SAMPLE_KEYS, *extra)
        final = frames[-1:].get("next").select(*SCENE_KEYS, *extra)
        final.set(EXPERT_KEY, samples.get(EXPERT_KEY)[-1:])
        chain = fill_hindsight(torch.cat([samples, final]))
        result.samples = chain[:-1].exclude(*extra).clone()
        result.critical = int(result.samples.get(("meta", "critical")).sum())
        return result


# --- counters and config -------------------------------------------------------------------------


@dataclass
class CollectStats:
    """Counters of one collection call (`as_dict()` is ready for `collect/` logging)."""

    episodes: int = 0  # finished and kept
    samples: int = 0
    dropped: int = 0  # episodes dropped (env raised, worker died)
    expert_episodes: int = 0
    learner_episodes: int = 0
    completed: int = 0
    collisions: int = 0
    offroad: int = 0
    critical_frames: int = 0
    restarts: int = 0  # collectors rebuilt after a worker died
    wall_s: float = 0.0
    errors: list[str] = field(default_factory=list)

    def add(self, r: EpisodeResult) -> None:
        if r.samples is None:
            self.dropped += 1
            self.errors.append(f"episode {r.episode}: {r.error}")
            return
        self.episodes += 1
        self.samples += r.steps
        self.expert_episodes += int(r.expert_driven)
        self.learner_episodes += int(not r.expert_driven)
        self.completed += int(r.completed)
        self.collisions += int(r.collided)
        self.offroad += int(r.offroad)
        self.critical_frames += r.critical

    @property
    def samples_per_s(self) -> float:
        return self.samples / self.wall_s if self.wall_s > 0 else 0.0

    def as_dict(self) -> dict[str, float]:
        d = {k: v for k, v in asdict(self).items() if k != "errors"}
        d["samples_per_s"] = self.samples_per_s
        d["expert_share"] = self.expert_episodes / max(self.episodes, 1)
        return d


@dataclass
class WorkerSettings:
    """Where and how collection runs: the fields every collection's schema shares (a continual
    run's ``collect`` group, ``caps_rl.config.CollectConfig``; scripts/collect.py's top level,
    ``caps_rl.train.offline.CollectRunConfig``) and the collector reads. One default each."""

    workers: int = 2  # collector worker processes (or Ray actors); 0 = in this process
    backend: str = "process"  # process | ray
    # null: start a local Ray instance; e.g. "auto", "ray://host:10001" (backend=ray only)
    ray_address: str | None = None
    envs_per_worker: int = 1  # envs each worker steps together (the learner plans them as a batch)
    # collectors rebuilt after a worker process died, per call (a continual run's round), at most
    max_worker_restarts: int = 4
    max_episode_s: float | None = (
        None  # cap on the scenarios' time limits [s] (smoke runs); null: theirs
    )

    def check_workers(self, prefix: str) -> None:
        """ConfigError naming ``prefix`` + the key of the first bad field (``prefix`` is where the
        fields sit in the caller's schema: "collect." or "")."""
        check_int(f"{prefix}workers", self.workers, 0)
        if self.backend not in BACKENDS:
            raise ConfigError(
                f"{prefix}backend",
                f"unknown backend {self.backend!r}; valid: {', '.join(BACKENDS)}",
            )
        if self.backend == "ray" and self.workers < 1:
            raise ConfigError(f"{prefix}workers", f"{prefix}backend=ray needs {prefix}workers >= 1")
        if self.ray_address is not None and self.backend != "ray":
            raise ConfigError(
                f"{prefix}ray_address",
                f"only applies to {prefix}backend=ray, not {self.backend!r}",
            )
        check_int(f"{prefix}envs_per_worker", self.envs_per_worker, 1)
        check_int(f"{prefix}max_worker_restarts", self.max_worker_restarts, 0)
        m = self.max_episode_s
        if m is not None and (
            isinstance(m, bool) or not isinstance(m, (int, float)) or not m > 0 or m == float("inf")
        ):
            raise ConfigError(f"{prefix}max_episode_s", f"must be > 0 (or null), got {m!r}")


def worker_settings(cfg: WorkerSettings) -> dict[str, Any]:
    """The ``WorkerSettings`` fields of a schema, as keyword arguments of a ``CollectorConfig``."""
    return {f.name: getattr(cfg, f.name) for f in fields(WorkerSettings)}


@dataclass
class CollectorConfig(WorkerSettings):
    """How an `EpisodeCollector` collects: its workers, and what a call of it draws (a continual
    run fills it from its ``collect`` group and the round's beta)."""

    sync: bool = False  # process backend: MultiSyncCollector (True) or MultiAsyncCollector
    beta: float = 1.0  # probability that the expert drives an episode
    seed: int = 0  # seed of the per-episode driver draw
    frames_per_batch: int = FRAMES_PER_BATCH  # per env
    progress: bool = True
    # where the learner's plans are computed in the workers (cpu, cuda[:n], mps); the env, the
    # expert and the frames stay on the CPU. Ray's remote collectors are given no GPU: cpu only.
    device: str = "cpu"

    def __post_init__(self) -> None:
        if not is_device(self.device):
            raise ValueError(f"collect.device={self.device!r}; valid: {DEVICES}")
        if self.backend == "ray" and self.device != "cpu":
            raise ValueError(
                f"collect.device={self.device!r} needs collect.backend=process: Ray's remote "
                "collectors are given no GPU"
            )
        self.check_workers("collect.")
        if not 0.0 <= self.beta <= 1.0:
            raise ConfigError("collect.beta", f"must be in [0, 1], got {self.beta}")
        check_int("collect.frames_per_batch", self.frames_per_batch, 1)


# --- the collector -------------------------------------------------------------------------------


class LosslessAsyncCollector(MultiAsyncCollector):
    """`MultiAsyncCollector` whose output queue holds one batch per worker.

    TorchRL's async collector has a queue of one batch: a worker that cannot put its batch within
    1 s (the main process is busy, e.g. saving the buffer) collects again, and its batch is lost
    (frames of an episode missing). Each worker has at most one batch outstanding (it waits for
    "continue"), so a queue of `num_workers` batches never blocks a put.
    """

    @property
    def _queue_len(self) -> int:
        return self.num_workers


class EpisodeCollector:
    """A TorchRL collector kept alive across `collect` calls (one per round of the trainer).

    planner_cfg: the `PlannerConfig` of the learned planner (None: only the expert can drive).
    env_kwargs: extra `CollectEnv` arguments (e.g. `scenario_factory`), picklable.
    """

    def __init__(
        self,
        cfg: CollectorConfig | None = None,
        planner_cfg: Any | None = None,
        env_kwargs: dict | None = None,
    ):
        self.cfg = cfg or CollectorConfig()
        self.planner_cfg = planner_cfg
        self.env_kwargs = dict(env_kwargs or {})
        if self.cfg.max_episode_s is not None:
            self.env_kwargs.setdefault("max_episode_s", self.cfg.max_episode_s)
        self.version = 0
        self._collector = None
        self._iter = None
        self._manager = None
        self._owns_ray = False  # this collector started the Ray connection (and ends it)
        self._jobs = None
        self._weights: Any = {}

    # lifecycle
    def __enter__(self) -> EpisodeCollector:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the workers, the job-queue manager and the Ray connection this collector opened (a
        local Ray instance started for the collection ends with it; a cluster's nodes keep running,
        and a connection the caller opened before is left to the caller)."""
        self._stop_collector()
        if self._manager is not None:
            self._manager.shutdown()
            self._manager = None
        if self.cfg.backend == "ray":
            import ray

            self._jobs, self._weights = None, {}
            if self._owns_ray and ray.is_initialized():
                ray.shutdown()
            self._owns_ray = False

    def _stop_collector(self) -> None:
        if self._collector is not None:
            try:
                self._collector.shutdown()
            except Exception as exc:  # noqa: BLE001 - a dead worker may fail its own shutdown
                print(f"collect: collector shutdown: {type(exc).__name__}: {exc}", file=sys.stderr)
        self._collector = self._iter = None

    def _shared(self):
        """(job queue, weights dict) shared with the workers: a Ray queue and weight store on the
        Ray backend, a multiprocessing manager's otherwise, plain objects in this process."""
        if self._jobs is None:
            if self.cfg.backend == "ray":
                self._ray_init()
                from ray.util.queue import Queue

                self._jobs = Queue(actor_options={"num_cpus": 0})  # no CPU slot of the workers
                self._weights = RayWeights.create()
            elif self.cfg.workers == 0:
                self._jobs, self._weights = queue_lib.Queue(), {}
            else:
                with children_ignore_sigint():  # the trainer decides how a Ctrl-C stops
                    manager = SyncManager(ctx=worker_context())
                    # kept only once started: a manager that failed to start has no shutdown(),
                    # and close() must not hide the start's own error behind an AttributeError
                    manager.start(die_with_parent)
                self._manager = manager
                self._jobs, self._weights = self._manager.Queue(), self._manager.dict()
        return self._jobs, self._weights

    def _ray_init(self) -> None:
        """Connect to Ray (a local instance with one CPU per worker unless `ray_address`). This
        process owns the connection, so TorchRL's collector does not shut Ray down with itself
        and the queue, the weight store and the remote collectors live across rounds."""
        import ray

        if not ray.is_initialized():
            self._owns_ray = True
            cfg = self.cfg
            init = (
                {"address": cfg.ray_address}
                if cfg.ray_address
                else {"num_cpus": max(cfg.workers, 1), "include_dashboard": False}
            )
            with children_ignore_sigint():  # Ray's daemons leave Ctrl-C to this process
                ray.init(**init, log_to_driver=True)

    def _start(self) -> None:
        with children_ignore_sigint():  # workers leave Ctrl-C to the process that owns them
            self._build_collector()
        self._iter = iter(self._collector)

    def _build_collector(self) -> None:
        cfg = self.cfg
        n = max(cfg.workers, 1)
        k = cfg.envs_per_worker
        opts = dict(total_frames=-1, auto_register_policy_transforms=False)
        if cfg.backend == "ray":
            jobs, weights = self._shared()
            env_fns = [
                functools.partial(make_worker_env, jobs, worker=w, envs=k, **self.env_kwargs)
                for w in range(n)
            ]
            warnings.filterwarnings(
                "ignore", message="The policy is not an nn.Module"
            )  # factory policies
            warnings.filterwarnings(
                "ignore", message="RayCollector iteration started before weight"
            )
            self._collector = RayCollector(
                env_fns,
                policy_factory=functools.partial(
                    make_policy, self.planner_cfg, weights, cfg.device
                ),
                collector_class=Collector,
                collector_kwargs={"auto_register_policy_transforms": False},
                frames_per_batch=cfg.frames_per_batch * n * k,
                total_frames=cfg.frames_per_batch
                * n
                * k
                * RAY_ENDLESS_BATCHES,  # -1 means 0 batches there
                sync=False,
                remote_configs={"num_cpus": 1},
            )
        else:
            jobs, weights = self._shared()
            kwargs = dict(self.env_kwargs)
            if cfg.workers == 0:  # the env runs in this thread: idling would only stall the caller
                kwargs.setdefault("drain_sleep_s", 0.0)
            env_fns = [
                functools.partial(make_worker_env, jobs, worker=w, envs=k, **kwargs)
                for w in range(n)
            ]
            factory = functools.partial(make_policy, self.planner_cfg, weights, cfg.device)
            per_worker = cfg.frames_per_batch * k  # a multiple of the worker's env batch
            if cfg.workers == 0:
                self._collector = Collector(
                    env_fns[0], policy=factory(), frames_per_batch=per_worker, **opts
                )
            elif cfg.sync:
                self._collector = MultiSyncCollector(
                    env_fns,
                    policy_factory=[factory] * n,
                    frames_per_batch=per_worker * n,
                    **opts,
                )
            else:
                self._collector = LosslessAsyncCollector(
                    env_fns,
                    policy_factory=[factory] * n,
                    frames_per_batch=per_worker,
                    **opts,
                )

    def publish(self, planner) -> int:
        """Make `planner`'s current weights the next version; returns the version number."""
        if self.planner_cfg is None:
            raise ValueError(
                "EpisodeCollector was built without planner_cfg: it cannot run a planner"
            )
        self._shared()
        self.version += 1
        state = {k: v.detach().cpu().clone() for k, v in planner.state_dict().items()}
        for old in [v for v in list(self._weights.keys()) if v < self.version - 1]:
            del self._weights[old]  # keep the previous one: a worker may still finish on it
        self._weights[self.version] = state
        return self.version

    def collect(
        self,
        specs: Sequence[Any],
        *,
        episode_ids: Sequence[int] | None = None,
        beta: float | None = None,
        planner=None,
        stats: CollectStats | None = None,
    ) -> Iterator[EpisodeResult]:
        """Run every spec once; yield each job's `EpisodeResult` as it finishes (dropped ones too).

        episode_ids: unique ids >= 0 of the specs (default 0..n-1); they seed the DAgger draw.
        beta: probability that the expert drives (default cfg.beta); < 1 needs `planner` (a
            `Planner`, whose weights are published to the workers for this call).
        stats: counters, filled in place.
        """
        cfg = self.cfg
        beta = cfg.beta if beta is None else float(beta)
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {beta}")
        stats = stats if stats is not None else CollectStats()
        specs = list(specs)
        ids = list(range(len(specs))) if episode_ids is None else [int(e) for e in episode_ids]
        if len(ids) != len(specs):
            raise ValueError(f"episode_ids has {len(ids)} entries for {len(specs)} specs")
        if len(set(ids)) != len(ids) or any(e < 0 for e in ids):
            raise ValueError("episode_ids must be unique and >= 0")
        if beta < 1.0 and planner is None:
            raise ValueError(f"beta={beta} < 1 needs a learned planner to drive (got planner=None)")
        version = self.publish(planner) if planner is not None else 0
        todo = {
            e: Job(e, s, expert_drives(e, beta, cfg.seed), version)
            for e, s in zip(ids, specs, strict=True)
        }

        bar = tqdm(
            total=len(todo), desc="collect", unit="ep", disable=not cfg.progress, dynamic_ncols=True
        )
        t0 = time.perf_counter()
        restarts = 0
        n_envs = max(cfg.workers, 1) * cfg.envs_per_worker  # the env ids frames carry
        try:
            pending = sorted(todo.values(), key=lambda j: j.episode)
            while todo:
                jobs, _ = self._shared()
                for job in pending:
                    jobs.put(job)
                if self._collector is None:
                    self._start()
                assembler = EpisodeAssembler()
                queue_empty = False
                try:
                    while todo:
                        results = assembler.add(next(self._iter))
                        if not queue_empty and self._jobs.empty():
                            queue_empty = True
                            assembler.idle_batches.clear()  # count idle batches from now on
                        if queue_empty and all(
                            assembler.idle_batches.get(w, 0) >= 2 for w in range(n_envs)
                        ):
                            # every worker idled twice since the queue emptied: what is left was lost
                            results += [
                                EpisodeResult(e, None, error="frames lost (never seen)")
                                for e in todo
                            ]
                        for result in results:
                            if result.episode not in todo:
                                continue
                            del todo[result.episode]
                            stats.add(result)
                            stats.wall_s = time.perf_counter() - t0
                            bar.set_postfix(
                                samples=stats.samples,
                                sps=f"{stats.samples_per_s:.1f}",
                                dropped=stats.dropped,
                                refresh=False,
                            )
                            bar.update(1)
                            yield result
                except Exception as exc:  # a worker died: drop what was in flight, rebuild, go on
                    if restarts >= cfg.max_worker_restarts:
                        raise RuntimeError(
                            f"collection failed {restarts + 1} times (max_worker_restarts={cfg.max_worker_restarts});"
                            f" last error: {type(exc).__name__}: {exc}"
                        ) from exc
                    restarts += 1
                    stats.restarts += 1
                    print(
                        f"collect: collector failed ({type(exc).__name__}: {exc}); restarting",
                        file=sys.stderr,
                        flush=True,
                    )
                    self._stop_collector()
                    queued = self._drain_queue()
                    for job in list(todo.values()):
                        if job.episode not in queued:  # taken by a worker: in flight, lost
                            del todo[job.episode]
                            result = EpisodeResult(
                                job.episode, None, error=f"worker died: {type(exc).__name__}"
                            )
                            stats.add(result)
                            bar.update(1)
                            yield result
                    pending = sorted(todo.values(), key=lambda j: j.episode)
                    continue
        finally:
            if todo:  # the caller stopped early: unstarted jobs leave the queue, in-flight ones are ignored
                self._drain_queue()
            stats.wall_s = time.perf_counter() - t0
            bar.close()

    def _drain_queue(self) -> set[int]:
        """Episode ids of the jobs still queued (removed from the queue)."""
        if self._jobs is None:
            return set()
        out = set()
        while True:
            try:
                out.add(self._jobs.get_nowait().episode)
            except queue_lib.Empty:
                return out


def in_episode_order(
    results: Iterator[EpisodeResult], episode_ids: Sequence[int]
) -> Iterator[EpisodeResult]:
    """Re-yield `results` (one per id of `episode_ids`, in any order) in the order of `episode_ids`.

    Each result is held only until every earlier id has been yielded, so a consumer can still work
    while later episodes run, and what it builds (buffer slots) does not depend on worker timing.
    """
    order = list(episode_ids)
    held: dict[int, EpisodeResult] = {}
    nxt = 0
    for result in results:
        held[result.episode] = result
        while nxt < len(order) and order[nxt] in held:
            yield held.pop(order[nxt])
            nxt += 1
    if held:  # ids the caller did not list: after the listed ones, in id order
        yield from (held[e] for e in sorted(held))


def iter_episodes(
    specs: Sequence[Any],
    *,
    planner=None,
    cfg: CollectorConfig | None = None,
    episode_ids: Sequence[int] | None = None,
    stats: CollectStats | None = None,
    env_kwargs: dict | None = None,
) -> Iterator[EpisodeResult]:
    """One-shot `EpisodeCollector(cfg).collect(...)`: workers start and stop with the iteration.

    Round after round, keep one `EpisodeCollector` instead: it saves the worker start-up.
    """
    with EpisodeCollector(cfg, getattr(planner, "cfg", None), env_kwargs) as collector:
        yield from collector.collect(specs, episode_ids=episode_ids, planner=planner, stats=stats)


def collect_episodes(
    specs: Sequence[Any],
    *,
    cfg: CollectorConfig | None = None,
    planner=None,
    episode_ids: Sequence[int] | None = None,
    env_kwargs: dict | None = None,
) -> tuple[list[TensorDict], CollectStats]:
    """One-shot collection: the kept episodes (in episode-id order) and the counters."""
    stats = CollectStats()
    planner_cfg = getattr(planner, "cfg", None)
    with EpisodeCollector(cfg, planner_cfg, env_kwargs) as collector:
        results = list(
            collector.collect(specs, episode_ids=episode_ids, planner=planner, stats=stats)
        )
    kept = sorted((r for r in results if r.samples is not None), key=lambda r: r.episode)
    return [r.samples for r in kept], stats


__all__ = [
    "BACKENDS",
    "CollectorConfig",
    "CollectEnv",
    "CollectStats",
    "EXPERT_KEY",
    "EpisodeAssembler",
    "EpisodeCollector",
    "EpisodeResult",
    "in_episode_order",
    "Job",
    "MixedPolicy",
    "SAMPLE_KEYS",
    "VERSION_KEY",
    "collect_episodes",
    "expert_drives",
    "iter_episodes",
    "make_collect_env",
    "make_worker_env",
    "WorkerEnvs",
    "make_policy",
]
