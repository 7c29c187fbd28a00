"""Buffer factory, NaN/inf refusal, atomic persistence round trips, cluster rewrites."""

from __future__ import annotations

import pytest
import torch
from code_running import RunsCode
from torchrl.data import PrioritizedSampler, RandomSampler

from caps_rl.data import buffer as B
from caps_rl.data.sampler import CAPSPrioritizedSampler
from caps_rl.sim.scene import empty_scene


def scenes(n: int, start: int = 0):
    td = empty_scene().expand(n).clone()
    td["meta", "step"] = torch.arange(start, start + n)
    td["ego_past"][..., 4] = torch.arange(start, start + n).float()[:, None]
    td["cluster_id"] = (torch.arange(start, start + n) % 3).to(torch.int16)
    td.set("expert_driven", torch.ones(n, dtype=torch.bool))
    return td


def test_non_finite_samples_are_refused_and_counted(tmp_path):
    rb = B.make_buffer(32, scratch_dir=tmp_path / "s")
    td = scenes(8)
    td["ego_past"][2, 0, 0] = float("nan")
    td["map"][5, 3, 1, 2] = float("inf")
    td["agents_future"][6, 0, 0, 0] = float("-inf")
    res = B.add_samples(rb, td)
    assert (res.added, res.refused) == (5, 3)
    assert len(rb) == 5
    assert B.stored_column(rb, ("meta", "step")).tolist() == [0, 1, 3, 4, 7]
    assert bool(torch.isfinite(B.stored(rb)["ego_past"]).all())
    all_bad = scenes(2)
    all_bad["route"][:] = float("nan")
    assert B.add_samples(rb, all_bad).refused == 2 and len(rb) == 5
    empty = B.add_samples(rb, scenes(0))  # an episode that left no sample
    assert (empty.added, empty.refused, len(rb)) == (0, 0, 5)


def test_round_trip_same_sampler_keeps_data_counters_and_sampler_state(tmp_path):
    rb = B.make_buffer(20, sampler=PrioritizedSampler(20, 1.0, 0.0), scratch_dir=tmp_path / "s1")
    B.add_samples(rb, scenes(12))
    rb.update_priority(torch.tensor([3]), torch.tensor([1000.0]))
    B.add_samples(rb, scenes(12, start=12))  # wraps: 24 written into 20 slots
    path = B.save_buffer(rb, tmp_path / "buf", meta={"note": "x"})
    rb2, meta = B.load_buffer(
        path, sampler=PrioritizedSampler(20, 1.0, 0.0), batch_size=5, scratch_dir=tmp_path / "s2"
    )
    assert meta == {"note": "x"} and rb2.sample().batch_size[0] == 5
    assert len(rb2) == len(rb) == 20
    assert B.written_total(rb2) == B.written_total(rb) == 24
    assert torch.equal(B.stored(rb2)["ego_past"], B.stored(rb)["ego_past"])
    assert rb2.writer._cursor == rb.writer._cursor == 4
    assert rb2.sampler._sum_tree[3] == pytest.approx(rb.sampler._sum_tree[3])
    # the live copy is independent of the saved one
    B.add_samples(rb2, scenes(2, start=100))
    rb3, _ = B.load_buffer(path, scratch_dir=tmp_path / "s3")
    assert torch.equal(B.stored(rb3)["ego_past"], B.stored(rb)["ego_past"])


def test_loading_a_saved_buffer_unpickles_nothing(tmp_path):
    """TorchRL's rb.loads unpickles the dump's prefetch.pkl; load_buffer never reads it."""
    import pickle

    rb = B.make_buffer(10, scratch_dir=tmp_path / "s1")
    B.add_samples(rb, scenes(6))
    path = B.save_buffer(rb, tmp_path / "buf")
    prefetch = path / B.RB_DIR / "prefetch.pkl"
    assert prefetch.is_file()  # what rb.dumps writes
    marker = tmp_path / "MARKER"
    prefetch.write_bytes(pickle.dumps(RunsCode(marker)))
    rb2, _ = B.load_buffer(path, scratch_dir=tmp_path / "s2")
    assert not marker.exists()
    assert torch.equal(B.stored(rb2)["ego_past"], B.stored(rb)["ego_past"])
    assert rb2.writer._cursor == rb.writer._cursor == 6


def test_load_with_another_sampler_registers_every_item(tmp_path):
    rb = B.make_buffer(16, sampler=RandomSampler(), scratch_dir=tmp_path / "s1")
    B.add_samples(rb, scenes(9))
    B.save_buffer(rb, tmp_path / "buf")
    caps = CAPSPrioritizedSampler(16, num_clusters=3)
    rb2, _ = B.load_buffer(tmp_path / "buf", sampler=caps, scratch_dir=tmp_path / "s2")
    assert caps.stats()["num_items"] == 9
    assert caps.stats()["cluster_counts"] == [3, 3, 3]
    # bigger capacity: the next write goes after the saved items
    rb3, _ = B.load_buffer(tmp_path / "buf", capacity=40, scratch_dir=tmp_path / "s3")
    B.add_samples(rb3, scenes(2, start=9))
    assert B.stored_column(rb3, ("meta", "step")).tolist() == list(range(11))
    assert B.written_total(rb3) == 11


def test_save_is_atomic_and_recovers_from_a_crash_between_renames(tmp_path, monkeypatch):
    rb = B.make_buffer(16, scratch_dir=tmp_path / "s")
    B.add_samples(rb, scenes(4))
    target = B.save_buffer(rb, tmp_path / "buf", meta={"v": 1})
    B.add_samples(rb, scenes(4, start=4))

    def broken_dumps(path):
        raise OSError("disk full")

    monkeypatch.setattr(rb, "dumps", broken_dumps)
    with pytest.raises(OSError):
        B.save_buffer(rb, target, meta={"v": 2})
    assert B.read_manifest(target)["meta"] == {"v": 1} and B.read_manifest(target)["len"] == 4
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]  # no temp dir left behind
    # a crash after "rename old aside" and before "rename new in": the aside copy is found
    target.rename(tmp_path / ".buf.old")
    assert B.is_buffer_dir(target)
    rb2, meta = B.load_buffer(target, scratch_dir=tmp_path / "s2")
    assert meta == {"v": 1} and len(rb2) == 4


def test_reassign_clusters_rewrites_storage_and_updates_the_sampler(tmp_path):
    caps = CAPSPrioritizedSampler(32, num_clusters=4)
    rb = B.make_buffer(32, sampler=caps, scratch_dir=tmp_path / "s")
    td = scenes(10)
    td["cluster_id"][:] = -1
    B.add_samples(rb, td)
    assert caps.stats()["num_unlabelled"] == 10
    ids = B.reassign_clusters(rb, lambda items: items["meta", "step"] % 2 + 2, batch_size=3)
    assert ids.dtype == torch.int16 and ids.tolist() == [2, 3] * 5
    assert B.stored_column(rb, "cluster_id").tolist() == [2, 3] * 5
    stats = caps.stats()
    assert stats["num_unlabelled"] == 0 and stats["cluster_counts"] == [0, 0, 5, 5]


def test_bad_arguments_fail_with_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="capacity"):
        B.make_buffer(0)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(ValueError, match="not empty"):
        B.make_buffer(4, scratch_dir=tmp_path / "full")
    with pytest.raises(ValueError, match="does not exist"):
        B.load_buffer(tmp_path / "missing")
    with pytest.raises(ValueError, match="not a caps-rl buffer"):
        B.load_buffer(tmp_path / "full")
    rb = B.make_buffer(8, scratch_dir=tmp_path / "s")
    B.add_samples(rb, scenes(6))
    B.save_buffer(rb, tmp_path / "buf")
    with pytest.raises(ValueError, match="smaller"):
        B.load_buffer(tmp_path / "buf", capacity=4)
    with pytest.raises(ValueError, match="empty buffer"):
        B.restore_buffer(rb, tmp_path / "buf")
