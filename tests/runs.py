"""Shared by the end-to-end tests (tests/e2e, and the grid tests of tests/experiments): how a
script is run, and what two runs are compared on."""

from __future__ import annotations

import atexit
import concurrent.futures
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import torch

from caps_rl.checkpoint import load_tensordict
from caps_rl.run.state import STATE_FILE

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "continual_train.py"
# a continual run of a few episodes and a handful of optimiser steps (the machine has 2 shared cores)
TINY = [
    "progress=false",
    "collect.episodes_per_round=2",
    "collect.max_episode_s=6",
    "buffer.capacity=2000",
    "sampler.num_clusters=8",
    "model.encoder.d_model=16",
    "model.encoder.n_heads=2",
    "model.encoder.n_layers=1",
    "model.encoder.subgraph_layers=1",
    "model.encoder.dim_feedforward=32",
    "model.decoder.hidden=16",
    "model.decoder.target_hidden=16",
    "model.decoder.n_top_targets=4",
    "model.vq.restart_buffer=512",
    "model.vq.n_codes=8",
    "stage1.steps=2",
    "stage1.batch_size=8",
    "stage2.steps=2",
    "stage2.batch_size=8",
    "logger.cluster_examples=1",
    "logger.table_clusters=4",
    "eval.final=false",  # the default's final pass over all of val is minutes
    # a failure video re-drives the episode with rendering, a probe PNG on top: twice the cost of a
    # TINY round's evaluation; what a video holds and that it resumes are checked where it is on
    # (test_continual_train.py's tiny run, test_exact_resume.py's SMALL runs at the default)
    "eval.videos=0",
]
# the offline pipeline's tiny budget (train_offline) and collection (collect)
OFFLINE_TINY = [
    "model.encoder.d_model=32",
    "model.encoder.n_heads=2",
    "model.encoder.n_layers=1",
    "model.encoder.subgraph_layers=2",
    "model.encoder.dim_feedforward=64",
    "model.decoder.hidden=32",
    "model.decoder.target_hidden=32",
    "model.decoder.n_top_targets=4",
    "model.vq.recon_hidden=32",
    "sampler.num_clusters=4",
    "stage1.steps=3",
    "stage1.batch_size=8",
    "stage2.batch_size=8",
    "threads=1",
    "progress=false",
]
COLLECT = [
    "suite=train_mix",
    "episodes=2",
    "seed=3",
    "workers=0",
    "max_episode_s=3.0",
    "progress=false",
]
# wall-clock figures: the only fields two equal runs may differ in
WALL_KEYS = {
    "collect_s",
    "stage1_s",
    "sampler_log_s",
    "stage2_s",
    "eval_s",
    "checkpoint_s",
    "wall_s",
    "collect_sps",
}


def script_env(**extra: str) -> dict:
    """The environment of a script run: unbuffered, W&B quiet and offline by default; ``extra`` adds
    variables."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", WANDB_SILENT="true")
    env.pop("WANDB_MODE", None)  # the default must be offline without it
    # a wandb service started by this pytest process (tests/test_logging.py) would be shared with the
    # children through WANDB_SERVICE; a SIGKILLed child then leaves its run "in use" in that service
    env.pop("WANDB_SERVICE", None)
    env.update(extra)
    return env


def run_script(run_dir: Path, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """scripts/continual_train.py on the TINY budget, to its end (forked from this test process's
    warm interpreter, `shared_scripts`)."""
    return shared_scripts().run(
        SCRIPT, f"run_dir={run_dir}", *TINY, *args, cwd=run_dir.parent, timeout=timeout
    )


def run_tool(
    script: str, *args: str, cwd: Path = ROOT, timeout: float = 600, **env: str
) -> subprocess.CompletedProcess:
    """``python scripts/<script> args...`` to its end, output captured; ``env`` adds variables."""
    return shared_scripts().run(script, *args, cwd=cwd, timeout=timeout, **env)


def _strip_wall(obj):
    if isinstance(obj, dict):
        return {k: _strip_wall(v) for k, v in obj.items() if k not in WALL_KEYS}
    if isinstance(obj, list):
        return [_strip_wall(v) for v in obj]
    return obj


def fingerprint(run_dir: Path) -> dict:
    """Everything two equal runs must share, as tensors and plain values."""
    out: dict = {}
    ckpts = sorted((run_dir / "checkpoints").glob("round_*"))
    st = torch.load(ckpts[-1] / STATE_FILE, weights_only=True)
    n = st["buffer_len"]
    buffer = load_tensordict(run_dir / "buffer", what="live buffer")[:n]
    for key, value in buffer.items(include_nested=True, leaves_only=True):
        out[("buffer", key)] = value.clone()
    out["cluster_ids"] = st["cluster_ids"]
    for name in ("planner", "planner_opt", "stage1", "stage1_opt", "counters", "history"):
        out[("state", name)] = _strip_wall(st[name])
    for folder in sorted((run_dir / "models").glob("round_*")):
        for f in sorted(folder.glob("*.pt")):
            out[("models", folder.name, f.name)] = torch.load(f, weights_only=True)
    for f in sorted((run_dir / "eval").glob("*.json")):
        result = _strip_wall(json.loads(f.read_text()))
        # video and probe paths relative to the run dir (a run dir may have been moved since)
        for key in ("videos", "probes"):
            result[key] = ["eval/" + v.rsplit("/eval/", 1)[-1] for v in result.get(key, [])]
        out[("eval", f.name)] = result
    return out


def differences(a, b, where: str = "") -> list[str]:
    """Paths at which two nested structures of tensors / dicts / lists / numbers differ."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        if not (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)):
            return [f"{where}: tensor against {type(b).__name__}"]
        if a.shape != b.shape or a.dtype != b.dtype:
            return [f"{where}: {a.dtype}{list(a.shape)} against {b.dtype}{list(b.shape)}"]
        same = torch.equal(a, b) or (
            a.is_floating_point() and bool(((a == b) | (a.isnan() & b.isnan())).all())
        )
        return [] if same else [f"{where}: {int((a != b).sum())} of {a.numel()} values differ"]
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{where}: key {k!r} in one only" for k in sorted(set(a) ^ set(b), key=str)]
        for k in sorted(set(a) & set(b), key=str):
            out += differences(a[k], b[k], f"{where}/{k}")
        return out
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return [f"{where}: length {len(a)} against {len(b)}"]
        return [
            d
            for i, (x, y) in enumerate(zip(a, b, strict=True))
            for d in differences(x, y, f"{where}[{i}]")
        ]
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return []
    return [] if a == b else [f"{where}: {a!r} against {b!r}"]


def start_script(args: list[str], cwd: Path, *, merge_stderr: bool = True) -> WarmProcess:
    """``python *args``: a script in a session of its own (its process group: trainer, workers),
    stdout as text while it runs (forked from `shared_scripts`)."""
    return shared_scripts().start(*args, cwd=cwd, merge_stderr=merge_stderr)


def read_until(proc: subprocess.Popen, prefix: str, timeout: float = 600) -> list[str]:
    """The lines `proc` printed up to and including the first that starts with `prefix`."""
    seen: list[str] = []
    deadline = time.monotonic() + timeout
    for line in proc.stdout:
        seen.append(line)
        if line.startswith(prefix):
            return seen
        assert time.monotonic() < deadline, "".join(seen[-30:])
    raise AssertionError(f"the run ended before {prefix!r}:\n" + "".join(seen[-30:]))


# --- many script runs: forked from one warm interpreter -------------------------------------------

_WARM = r"""
import atexit, json, os, runpy, signal, sys, threading, traceback
import hydra, numpy, omegaconf, tensordict, torch, torchrl  # what every script start pays (about 6 s)
import caps_rl.eval.report, caps_rl.sim.scenarios, caps_rl.train.offline, caps_rl.train.trainer
print(json.dumps({"ready": True}), flush=True)


def child(req):
    # `python SCRIPT ARGS` from here on; a started run ("start") gets a session of its own (its
    # process group: the script, its workers) and writes to the caller's FIFOs, opened first
    if req["start"]:
        os.setsid()
    signal.alarm(req["timeout"])  # a run that hangs is killed (SIGALRM)
    out = os.open(req["stdout"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    err = out if req["stderr"] is None else os.open(req["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    os.dup2(out, 1)
    os.dup2(err, 2)
    os.dup2(os.open(os.devnull, os.O_RDONLY), 0)
    os.chdir(req["cwd"])
    os.environ.clear()
    os.environ.update(req["env"])
    numpy.random.seed()  # a fresh interpreter's global numpy state is its own, not the server's
    sys.argv = [req["script"], *req["args"]]
    sys.path[0] = os.path.dirname(req["script"])
    code, interrupted = 0, False
    try:
        runpy.run_path(req["script"], run_name="__main__")
    except SystemExit as exc:  # as the interpreter does at exit
        if exc.code is None or isinstance(exc.code, int):
            code = exc.code or 0
        else:
            print(exc.code, file=sys.stderr)
            code = 1
    except KeyboardInterrupt:
        traceback.print_exc()
        interrupted = True
    except BaseException:
        traceback.print_exc()
        code = 1
    try:  # what the interpreter runs at exit: join the threads left, then the exit functions
        threading._shutdown()
        atexit._run_exitfuncs()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        if interrupted:  # an uncaught KeyboardInterrupt ends the interpreter by SIGINT itself
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGINT)
        os._exit(code)


for line in sys.stdin:
    req = json.loads(line)
    pid = os.fork()
    if pid == 0:
        try:
            child(req)  # ends the process itself
        except BaseException:  # its set-up failed (a missing cwd): never back into this loop
            traceback.print_exc()
        os._exit(1)
    if req["start"]:
        print(json.dumps({"pid": pid}), flush=True)
    _, status = os.waitpid(pid, 0)
    print(json.dumps({"returncode": os.waitstatus_to_exitcode(status)}), flush=True)
"""


class WarmScripts:
    """Runs scripts like `run_script` / `start_script`, each in a process of its own forked from one
    interpreter that has already imported torch, tensordict, TorchRL, Hydra and caps_rl: the script
    file runs as ``__main__`` with its own argv, cwd, environment, stdout/stderr, global numpy
    state and exit status (an uncaught KeyboardInterrupt and a signal end it as they end an
    interpreter), without paying the imports again. Runs are one at a time. Runs of one server
    share its string-hash seed: two runs a test compares for equality come from two servers, as two
    fresh interpreters would differ in it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _WARM],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=script_env(),
            cwd=ROOT,
        )
        self._ready = False  # read at the first request: servers made together import together

    def _request(self, script: str | Path, args, cwd: Path, timeout: float, env: dict, io: dict):
        """Send one run: ``io`` says how ("start") and where its output goes."""
        if not self._ready:
            ready = self._proc.stdout.readline()
            if '"ready"' not in ready:
                self.close()
                raise RuntimeError(f"the warm interpreter did not start: {ready!r}")
            self._ready = True
        path = Path(script) if Path(script).is_absolute() else ROOT / "scripts" / script
        req = {
            "script": str(path),
            "args": [str(a) for a in args],
            "cwd": str(cwd),
            "env": script_env(**env),
            "timeout": int(timeout),
            **io,
        }
        self._proc.stdin.write(json.dumps(req) + "\n")
        self._proc.stdin.flush()
        return req

    def _reply(self) -> dict:
        line = self._proc.stdout.readline()
        if not line:
            raise RuntimeError("the warm interpreter ended")
        return json.loads(line)

    def run(
        self,
        script: str | Path,
        *args: str,
        cwd: Path,
        logs: Path | None = None,
        timeout: float = 600,
        **env: str,
    ) -> subprocess.CompletedProcess:
        """`python scripts/<script> args` (or an absolute script path) in ``cwd``, to its end; its
        output files go to ``logs`` (a folder; a temporary one when None)."""
        folder = Path(tempfile.mkdtemp(prefix="warm-run-")) if logs is None else logs
        folder.mkdir(parents=True, exist_ok=True)
        try:
            with self._lock:
                io = {
                    "start": False,
                    "stdout": str(folder / "stdout"),
                    "stderr": str(folder / "stderr"),
                }
                req = self._request(script, args, cwd, timeout, env, io)
                reply = self._reply()
            return subprocess.CompletedProcess(
                [sys.executable, req["script"], *args],
                reply["returncode"],
                (folder / "stdout").read_text(),
                (folder / "stderr").read_text(),
            )
        finally:
            if logs is None:
                shutil.rmtree(folder, ignore_errors=True)

    def start(
        self,
        script: str | Path,
        *args: str,
        cwd: Path,
        merge_stderr: bool = True,
        timeout: float = 900,
        **env: str,
    ) -> WarmProcess:
        """Like `subprocess.Popen` in `start_new_session`: the script in a session of its own, its
        stdout (and stderr) read as text while it runs, through FIFOs (gone once both ends are
        open). The server is this run's until it has ended."""
        folder = Path(tempfile.mkdtemp(prefix="warm-start-"))
        names = [folder / "stdout"] + ([] if merge_stderr else [folder / "stderr"])
        for f in names:
            os.mkfifo(f)
        self._lock.acquire()
        try:
            err = None if merge_stderr else str(names[1])
            io = {"start": True, "stdout": str(names[0]), "stderr": err}
            req = self._request(script, args, cwd, timeout, env, io)
            pid = self._reply()["pid"]
            streams = [open(f) for f in names]  # the child opens them for writing in this order
        except BaseException:
            self._lock.release()
            raise
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        return WarmProcess(self, [sys.executable, req["script"], *args], pid, streams)

    def _ended(self) -> int:
        """The exit status of the started run (blocks until it ends); the server is free again."""
        try:
            return self._reply()["returncode"]
        finally:
            self._lock.release()

    def close(self) -> None:
        if self._proc.poll() is None:
            self._proc.stdin.close()
            self._proc.wait(timeout=60)


_SHARED: list[WarmScripts] = []


def shared_scripts() -> WarmScripts:
    """This test process's warm interpreter, made at its first use and ended with the process:
    `run_script`, `run_tool` and `start_script` fork their runs from it."""
    if not _SHARED:
        _SHARED.append(WarmScripts())
        atexit.register(_SHARED[0].close)
    return _SHARED[0]


class WarmProcess:
    """The `subprocess.Popen` face of a run `WarmScripts.start` began: ``pid`` (its process group),
    ``stdout`` / ``stderr`` text streams, ``poll``, ``wait`` and ``communicate``."""

    def __init__(self, server: WarmScripts, args: list[str], pid: int, streams: list) -> None:
        self.args = args
        self.pid = pid
        self.stdout = streams[0]
        self.stderr = streams[1] if len(streams) > 1 else None
        self.returncode: int | None = None
        self._done = threading.Event()

        def watch() -> None:
            self.returncode = server._ended()
            self._done.set()

        threading.Thread(target=watch, daemon=True).start()

    def poll(self) -> int | None:
        return self.returncode if self._done.is_set() else None

    def wait(self, timeout: float | None = None) -> int:
        if not self._done.wait(timeout):
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode

    def communicate(self, timeout: float | None = None) -> tuple[str, str | None]:
        """The rest of stdout and stderr, read together (neither pipe can fill and stall the run),
        once the run has ended."""
        streams = [s for s in (self.stdout, self.stderr) if s is not None]
        with concurrent.futures.ThreadPoolExecutor(len(streams)) as pool:
            texts = [pool.submit(s.read) for s in streams]
            self.wait(timeout)
            out = [t.result(timeout=timeout) for t in texts]
        for s in streams:
            s.close()
        return out[0], (out[1] if self.stderr is not None else None)
