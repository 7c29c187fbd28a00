"""Bad files at every entry point that reads them, through the real scripts (subprocesses).

One tiny real continual run and one tiny real collection are made once; every case damages a copy
of one file (or names a path that is not what it should be) and runs the script on it. Each case
must exit with status 2 and print one line on stderr that names the file and what is wrong with it,
with no traceback; nothing of what the pickles hold may run (they would create a marker file); and
nothing already saved may change (the run dir or data dir is the same, file by file, afterwards).

Every script start imports torch, tensordict, TorchRL and highway-env (about 6 s of CPU, most of
what a case costs), so the cases run in processes forked from one interpreter that has imported them
(`WarmScripts`): each is still the real script file run as ``__main__`` in a process of its own,
with its own arguments, working directory, environment, output and exit status.
"""

from __future__ import annotations

import hashlib
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from code_running import RunsCode
from runs import COLLECT, OFFLINE_TINY, TINY, WarmScripts, run_script, run_tool

from caps_rl.checkpoint import load_tensordict

pytestmark = pytest.mark.slow
ROUND = "round_0001"  # the last round of the source run: what a resume reads
CKPT = f"checkpoints/{ROUND}"
DATA = f"data/{ROUND}"
EVAL_ARGS = ["suite=quick", "limit=1", "workers=0", "progress=false"]
# a small buffer, so that the copies of the run dir keep its live storage (run_dir/buffer) cheaply:
# a failed resume must not delete that either
RUN_ARGS = ["collect.workers=0", "eval.every=0", "logger.mode=disabled", "buffer.capacity=200"]
RESUME_ARGS = ["rounds=3", *RUN_ARGS]


# --- ways to damage a file (each gets the file and the case's marker path) ------------------------


def remove(path: Path, marker: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    else:
        path.unlink()


def make_dir(path: Path, marker: Path) -> None:
    remove(path, marker)
    path.mkdir()


def empty(path: Path, marker: Path) -> None:
    path.write_bytes(b"")


def truncate(path: Path, marker: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def text(path: Path, marker: Path) -> None:
    path.write_text("hello, this is not a checkpoint\n")


def passwd(path: Path, marker: Path) -> None:
    shutil.copyfile("/etc/passwd", path)


def malicious_planner(path: Path, marker: Path) -> None:
    torch.save(
        {"format": "caps-rl-planner/1", "planner_cfg": {}, "planner": RunsCode(marker)}, path
    )


def malicious_state(path: Path, marker: Path) -> None:
    torch.save({"version": 2, "round": 2, "config": RunsCode(marker)}, path)


def stage1_file(path: Path, marker: Path) -> None:
    shutil.copyfile(path.parent / "stage1.pt", path)


def trainer_state_is_a_planner(path: Path, marker: Path) -> None:
    shutil.copyfile(path.parents[2] / "models" / ROUND / "planner.pt", path)


def _planner_variant(path: Path, edit: Callable[[dict], None]) -> None:
    ckpt = torch.load(path, weights_only=True)
    edit(ckpt)
    torch.save(ckpt, path)


def plans_of_another_length(path: Path, marker: Path) -> None:
    """A planner (weights and config consistent) for 10-step plans: the scene contract has 15."""
    from caps_rl.models.files import planner_config_from_dict
    from caps_rl.models.planner import Planner

    def edit(ckpt: dict) -> None:
        dec = ckpt["planner_cfg"]["decoder"]
        dec.update(future_steps=10, offroad_check_steps=[4, 9])
        ckpt["planner"] = Planner(planner_config_from_dict(ckpt["planner_cfg"])).state_dict()

    _planner_variant(path, edit)


def map_points_of_another_size(path: Path, marker: Path) -> None:
    """A planner trained on map points with one feature more than the scene contract's."""

    def edit(ckpt: dict) -> None:
        key = "encoder.map_subgraph.point_proj.0.weight"
        w = ckpt["planner"][key]
        ckpt["planner"][key] = torch.zeros(w.shape[0], w.shape[1] + 1)

    _planner_variant(path, edit)


def pickled_storage_entry(path: Path, marker: Path) -> None:
    """A saved buffer storage with one more entry, a pickled object that runs code when loaded."""
    from tensordict import NonTensorData

    td = load_tensordict(path, what="storage").clone()
    td["extra"] = NonTensorData(RunsCode(marker), batch_size=td.batch_size)
    torchrl_meta = (path / "storage_metadata.json").read_bytes()  # TorchRL's, beside tensordict's
    shutil.rmtree(path)
    td.memmap(path)
    (path / "storage_metadata.json").write_bytes(torchrl_meta)


def malicious_prefetch(path: Path, marker: Path) -> None:
    """TorchRL's rb.dumps writes prefetch.pkl, which its rb.loads unpickles."""
    import pickle

    path.write_bytes(pickle.dumps(RunsCode(marker)))


# --- the table -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    entry: str  # evaluate | continual | train_offline | collect
    target: str  # the damaged file, relative to the copy of the source (evaluate: of the models)
    damage: Callable[[Path, Path], None] | None  # None: the path is used as it is (or absent)
    expect: str  # in the one-line message, besides the file's path
    ok: bool = False  # the script succeeds (the damaged file is never read)

    @property
    def id(self) -> str:
        name = self.damage.__name__ if self.damage else "as_is"
        return f"{self.entry}-{self.target.replace('/', '.') or 'run_dir'}-{name}"


PLANNER = "planner.pt"
SHARD = "shards/00000"  # the first shard of a dataset directory (scripts/collect.py)
CASES = [
    Case("evaluate", "nothing_here.pt", None, "no such file"),
    Case("evaluate", "a_folder", make_dir, "is a directory, not a file"),
    Case("evaluate", PLANNER, empty, "empty file (0 bytes)"),
    Case("evaluate", PLANNER, truncate, "truncated or corrupt"),
    Case("evaluate", PLANNER, text, "not a checkpoint: not a torch.save archive"),
    Case(
        "evaluate", PLANNER, malicious_planner, "refused: it holds a Python object (posix.system)"
    ),
    Case("evaluate", PLANNER, stage1_file, "a stage I checkpoint"),
    Case("evaluate", PLANNER, plans_of_another_length, "decoder.future_steps=10"),
    Case("evaluate", PLANNER, map_points_of_another_size, "map_subgraph.point_proj.0.weight"),
    Case("continual", "", None, "", ok=True),  # the control: the undamaged copy resumes
    Case("continual", f"{CKPT}/state.pt", remove, "no such file"),
    Case("continual", f"{CKPT}/state.pt", make_dir, "is a directory, not a file"),
    Case("continual", f"{CKPT}/state.pt", empty, "empty file (0 bytes)"),
    Case("continual", f"{CKPT}/state.pt", truncate, "truncated or corrupt"),
    Case("continual", f"{CKPT}/state.pt", passwd, "not a checkpoint: not a torch.save archive"),
    Case("continual", f"{CKPT}/state.pt", malicious_state, "refused: it holds a Python object"),
    Case("continual", f"{CKPT}/state.pt", trainer_state_is_a_planner, "no 'version' entry"),
    Case("continual", DATA, remove, "missing: samples of round 1 are in the buffer"),
    Case("continual", f"{DATA}/slots.pt", remove, "no such file"),
    Case("continual", f"{DATA}/slots.pt", truncate, "truncated or corrupt"),
    Case("continual", f"{DATA}/samples/map.memmap", truncate, "truncated"),
    Case("continual", f"{DATA}/samples/route.memmap", remove, "the entry 'route' is missing"),
    Case("continual", f"{DATA}/samples/meta.json", truncate, "invalid JSON"),
    Case("continual", f"{CKPT}/writer/metadata.json", remove, "no such file"),
    Case("continual", f"{CKPT}/writer/metadata.json", truncate, "invalid JSON"),
    Case("continual", f"{CKPT}/sampler/perm.npy", remove, "a file it needs is missing"),
    Case("continual", f"{CKPT}/sampler/codes.npy", truncate, "cannot be restored"),
    Case("train_offline", "no_such_dir", None, "is not a dataset directory"),
    Case("train_offline", "dataset.json", None, "is not a dataset directory"),
    Case("train_offline", "dataset.json", empty, "empty file (0 bytes)"),
    Case("train_offline", "dataset.json", truncate, "invalid JSON"),
    Case("train_offline", f"{SHARD}/manifest.json", truncate, "invalid JSON"),
    Case("train_offline", f"{SHARD}/rb/storage/meta.json", remove, "no such file"),
    Case("train_offline", f"{SHARD}/rb/storage/map.memmap", truncate, "truncated"),
    Case(
        "train_offline", f"{SHARD}/rb/storage/route.memmap", remove, "the entry 'route' is missing"
    ),
    Case(
        "train_offline", f"{SHARD}/rb/storage", pickled_storage_entry, "refused: it holds pickled"
    ),
    Case("collect", "dataset.json", truncate, "invalid JSON"),
    Case("collect", f"{SHARD}/manifest.json", truncate, "invalid JSON"),
    Case("collect", f"{SHARD}/rb/storage/map.memmap", truncate, "truncated"),
    Case("collect", f"{SHARD}/rb/storage/route.memmap", remove, "the entry 'route' is missing"),
    Case("collect", f"{SHARD}/rb/storage", pickled_storage_entry, "refused: it holds pickled"),
    Case("collect", f"{SHARD}/rb/prefetch.pkl", malicious_prefetch, "", ok=True),
]
SCRIPT = {
    "evaluate": "evaluate.py",
    "continual": "continual_train.py",
    "train_offline": "train_offline.py",
    "collect": "collect.py",
}


def file_digests(root: Path) -> dict[str, str]:
    """Every file below ``root`` (relative path -> sha256): what "nothing changed" compares."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> dict[str, Path]:
    """One tiny real continual run (2 rounds, caps) and one tiny real collection."""
    root = tmp_path_factory.mktemp("sources")
    run = root / "run"
    res = run_script(run, "rounds=2", *RUN_ARGS)
    assert res.returncode == 0, res.stderr[-3000:]
    assert (run / "buffer").is_dir() and (run / "data" / ROUND / "slots.pt").is_file()
    data = root / "data"
    res = run_tool("collect.py", *COLLECT, f"output={data}", WANDB_MODE="disabled")
    assert res.returncode == 0, res.stderr[-3000:]
    return {"run": run, "data": data}


def _prepare(case: Case, sources: dict[str, Path], work: Path) -> tuple[list[str], Path, Path]:
    """(script args, the folder that must not change, the damaged path) of one case, in ``work``."""
    if case.entry == "evaluate":
        watched = work / "models"
        shutil.copytree(sources["run"] / "models" / ROUND, watched)
        target = watched / case.target
        if case.target == "a_folder":
            target.mkdir()
        args = ["policy=checkpoint", f"checkpoint={target}", *EVAL_ARGS]
    elif case.entry == "continual":
        watched = work / "run"
        shutil.copytree(sources["run"], watched)
        target = watched / case.target
        args = [f"run_dir={watched}", *TINY, *RESUME_ARGS]
    else:
        watched = work / "data"
        shutil.copytree(sources["data"], watched)
        target = watched / case.target
        if case.entry == "collect":
            args = [*COLLECT, f"output={watched}"]
        else:
            data = target if case.damage is None else watched
            args = [f"data={data}", "sampler=uniform", "steps=1", f"output={work / 'out'}"]
            args += OFFLINE_TINY
    if case.damage is not None:
        case.damage(target, work / "MARKER")
    return args, watched, target


def _run_case(case: Case, sources: dict[str, Path], work: Path, warm: WarmScripts) -> dict:
    work.mkdir()
    args, watched, target = _prepare(case, sources, work)
    before = file_digests(watched)
    res = warm.run(SCRIPT[case.entry], *args, cwd=work, logs=work / "logs", WANDB_MODE="disabled")
    return {
        "res": res,
        "target": str(target),
        "ran_code": (work / "MARKER").exists(),
        "unchanged": before == file_digests(watched),
        "wrote_output": (work / "out").exists(),
    }


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_file_is_one_clear_line_and_changes_nothing(case, sources, scripts, tmp_path):
    out = _run_case(case, sources, tmp_path / "case", scripts)
    res = out["res"]
    assert not out["ran_code"], "unpickling the file ran code"
    assert "Traceback" not in res.stderr + res.stdout, res.stderr[-3000:]
    assert not out["wrote_output"], "train_offline wrote its output from bad data"
    if case.ok:  # the control, or a malicious file that is never read: the script does its work
        assert res.returncode == 0, res.stderr[-3000:]
        assert case.entry != "continual" or "resuming" in res.stdout, res.stdout[-3000:]
        return
    assert out["unchanged"], "a failed run changed what was saved"
    assert res.returncode == 2, res.stderr[-3000:]
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, res.stderr[-3000:]
    assert lines[0].startswith(f"{SCRIPT[case.entry]}: error: "), lines[0]
    assert out["target"] in lines[0], lines[0]  # it names the file
    assert case.expect in lines[0], lines[0]  # and says what is wrong with it
