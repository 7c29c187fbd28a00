"""caps_rl.checkpoint: no code runs from a file, every bad file is one CheckpointError line."""

from __future__ import annotations

import pickle
import zipfile

import pytest
import torch
from code_running import RunsCode
from tensordict import NonTensorData, TensorDict

from caps_rl.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_json,
    load_tensordict,
    require_keys,
)


def _valid(path) -> None:
    torch.save({"w": torch.arange(3), "cfg": {"a": [1, 2.5, "x", None, (1, 2)]}}, path)


def _truncated(path) -> None:
    _valid(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _corrupt_middle(path) -> None:
    _valid(path)
    data = bytearray(path.read_bytes())
    data[40:200] = b"\0" * 160  # the archive's first entry (the pickle) overwritten
    path.write_bytes(bytes(data))


BAD_FILES = [
    (lambda p: None, "no such file"),
    (lambda p: p.mkdir(), "is a directory, not a file"),
    (lambda p: p.write_bytes(b""), "empty file (0 bytes)"),
    (lambda p: p.write_text("12\n"), "not a checkpoint: not a torch.save archive (3 bytes"),
    (lambda p: p.write_bytes(pickle.dumps({"a": 1})), "not a checkpoint"),
    (_truncated, "truncated or corrupt: the torch.save archive"),
    (_corrupt_middle, "truncated or corrupt"),
    (lambda p: torch.save(torch.zeros(2), p), "not a model: it holds a Tensor, expected a dict"),
]


@pytest.mark.parametrize(("make", "message"), BAD_FILES)
def test_bad_torch_files_are_one_line_naming_the_file(tmp_path, make, message):
    path = tmp_path / "model.pt"
    make(path)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, what="model")
    text = str(info.value)
    assert text.startswith(f"{path} (model): ") and message in text and "\n" not in text
    assert isinstance(info.value, ValueError) and info.value.path == str(path)


@pytest.mark.parametrize(
    ("payload", "runs_code"),
    [
        (lambda m: {"weights": RunsCode(m)}, True),  # a reduce to os.system
        (lambda m: {"cfg": {"nested": [1, RunsCode(m)]}}, True),
        (lambda m: torch.nn.Linear(2, 2), False),  # a whole module pickled: a class, not plain data
    ],
)
def test_a_pickle_that_would_run_code_is_refused_and_runs_nothing(tmp_path, payload, runs_code):
    marker = tmp_path / "MARKER"
    path = tmp_path / "evil.pt"
    torch.save(payload(marker), path)
    with pytest.raises(CheckpointError, match="refused: it holds a Python object"):
        load_checkpoint(path, what="planner checkpoint")
    assert not marker.exists()
    if runs_code:  # the file's pickle does call os.system (read as bytes, never unpickled)
        with zipfile.ZipFile(path) as archive:
            pickled = archive.read(next(n for n in archive.namelist() if n.endswith("data.pkl")))
        assert b"posix" in pickled and b"system" in pickled and str(marker).encode() in pickled


def test_plain_data_round_trips(tmp_path):
    path = tmp_path / "ok.pt"
    _valid(path)
    out = load_checkpoint(path, what="model")
    assert torch.equal(out["w"], torch.arange(3)) and out["cfg"]["a"][4] == (1, 2)
    assert torch.equal(load_checkpoint(path, what="x", kind=(dict, list))["w"], torch.arange(3))
    with pytest.raises(CheckpointError, match=r"no 'planner' entry \(its keys: cfg, w\)"):
        require_keys(out, ("w", "planner"), path, "planner checkpoint")


def test_json_errors_name_the_file(tmp_path):
    path = tmp_path / "meta.json"
    path.write_text('{"cursor": 3')
    with pytest.raises(CheckpointError, match=r"meta.json \(writer\): .*invalid JSON"):
        load_json(path, what="writer")
    path.write_text('{"cursor": 3}')
    assert load_json(path, what="writer") == {"cursor": 3}


def _memmap(tmp_path):
    folder = tmp_path / "td"
    td = TensorDict(
        {"a": torch.arange(6.0).reshape(3, 2), "meta": {"step": torch.arange(3)}}, batch_size=[3]
    )
    td.memmap(folder)
    return folder, td


def test_memmap_folder_loads_read_only_and_whole(tmp_path):
    folder, td = _memmap(tmp_path)
    out = load_tensordict(folder, what="round data")
    assert (out == td).all()
    (folder / "meta" / "step.memmap").unlink()  # a nested entry gone: tensordict would drop it
    with pytest.raises(CheckpointError, match=r"the entry 'meta.step' is missing"):
        load_tensordict(folder, what="round data")


def test_truncated_memmap_is_an_error_and_is_not_grown(tmp_path):
    folder, _ = _memmap(tmp_path)
    file = folder / "a.memmap"
    file.write_bytes(file.read_bytes()[:8])
    with pytest.raises(CheckpointError, match="truncated"):
        load_tensordict(folder, what="round data")
    assert file.stat().st_size == 8  # a writable load would have extended it with zeros


def test_memmap_with_a_pickled_entry_is_refused_and_runs_nothing(tmp_path):
    folder, td = _memmap(tmp_path)
    marker = tmp_path / "MARKER"
    td = td.clone()
    td["extra"] = NonTensorData(RunsCode(marker), batch_size=[3])
    evil = tmp_path / "evil"
    td.memmap(evil)
    with pytest.raises(CheckpointError, match="refused: it holds pickled"):
        load_tensordict(evil, what="samples")
    assert not marker.exists()


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda f: None, "no such directory"),
        (lambda f: f.write_text("x"), "not a directory"),
        (lambda f: f.mkdir(), "meta.json (round data metadata): no such file"),
    ],
)
def test_memmap_folder_that_is_not_one(tmp_path, make, message):
    folder = tmp_path / "samples"
    make(folder)
    with pytest.raises(CheckpointError) as info:
        load_tensordict(folder, what="round data")
    assert message in str(info.value) and str(folder) in str(info.value)
