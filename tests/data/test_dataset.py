"""Sharded datasets (caps_rl/data/dataset.py): the same command gives the same samples bit for bit
(any shard size, any worker count), a prefix is the first episodes, a cut-off build continues, and
a dataset of another config or simulation is refused naming `output`."""

from __future__ import annotations

import dataclasses
import json
import shutil

import pytest
import torch

from caps_rl.data.buffer import stored
from caps_rl.data.dataset import MANIFEST, SHARDS, dataset_info, load_dataset, read_dataset
from caps_rl.train.offline import CollectRunConfig, collect_dataset

pytestmark = pytest.mark.slow

TINY = dict(suite="train_mix", episodes=5, seed=4, max_episode_s=2.0, progress=False)


def same_samples(a, b) -> None:
    assert a.batch_size == b.batch_size
    for key in a.keys(include_nested=True, leaves_only=True):
        assert torch.equal(a[key], b[key]), key


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasets")
    a = CollectRunConfig(output=str(root / "a"), workers=0, save_every=2, **TINY)
    b = CollectRunConfig(output=str(root / "b"), workers=2, save_every=3, **TINY)
    return root, a, collect_dataset(a), b, collect_dataset(b)


def test_same_command_same_samples_any_shards_and_workers(built):
    root, a, sa, b, sb = built
    assert sa["episodes_done"] == 5 and sa["samples"] == sb["samples"] > 0
    assert [len(read_dataset(c.output)["shards"]) for c in (a, b)] == [3, 2]
    rb_a, info_a = load_dataset(a.output)
    rb_b, _ = load_dataset(b.output)
    same_samples(stored(rb_a), stored(rb_b))
    episodes = stored(rb_a)["meta", "episode"]
    assert torch.equal(episodes, torch.sort(episodes, stable=True).values)  # episode-id order
    fams = info_a["families"]
    assert sum(f["episodes"] for f in fams.values()) == 5
    assert sum(f["samples"] for f in fams.values()) == info_a["samples"] == len(rb_a)
    assert info_a["bytes"] > 0 and info_a["sim"]["sha256"]


def test_prefix_is_the_first_episodes(built):
    _, a, _, b, _ = built
    whole = stored(load_dataset(a.output)[0])
    for n in (1, 2, 3, 4):  # prefixes on a shard boundary and inside one
        for c in (a, b):
            rb, info = load_dataset(c.output, episodes=n)
            want = whole[whole["meta", "episode"] < n]
            same_samples(stored(rb), want)
            assert info["samples"] == len(rb) == dataset_info(c.output, n)["samples"]
    with pytest.raises(ValueError, match="episodes=6"):
        dataset_info(a.output, 6)


def test_cut_off_build_continues_to_the_same_samples(built, tmp_path):
    _, a, sa, _, _ = built
    out = tmp_path / "cut"
    shutil.copytree(a.output, out)
    manifest = json.loads((out / MANIFEST).read_text())
    manifest["shards"] = manifest["shards"][:1]  # killed while the second shard was being written
    (out / MANIFEST).write_text(json.dumps(manifest))
    again = collect_dataset(dataclasses.replace(a, output=str(out)))
    assert again["resumed"] and again["this_run"]["shards"] == 2
    assert again["this_run"]["episodes"] == 3 and again["samples"] == sa["samples"]
    same_samples(stored(load_dataset(out)[0]), stored(load_dataset(a.output)[0]))
    assert sorted(p.name for p in (out / SHARDS).iterdir()) == ["00000", "00001", "00002"]


def test_other_config_or_simulation_is_refused(built, tmp_path):
    _, a, _, _, _ = built
    with pytest.raises(ValueError, match=r"output: .*another config\); pass overwrite=true"):
        collect_dataset(dataclasses.replace(a, episodes=6))
    out = tmp_path / "othersim"
    shutil.copytree(a.output, out)
    manifest = json.loads((out / MANIFEST).read_text())
    manifest["sim"]["sha256"] = "0" * 16
    (out / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="output: .* another simulation"):
        collect_dataset(dataclasses.replace(a, output=str(out)))
    assert json.loads((out / MANIFEST).read_text())["sim"]["sha256"] == "0" * 16  # untouched


def test_a_view_holds_the_loaded_samples_and_writes_only_its_own_cluster_ids(built, tmp_path):
    """`load_dataset_view` (what an offline cell reads): every prefix is `load_dataset`'s buffer,
    sample for sample, through one flat copy built once beside the dataset (a second view reuses
    it); a cluster id written into one view is in that view only, never in the copy or the dataset;
    a dataset that grew gets a new flat copy; a build's leftover of a killed process is removed."""
    from caps_rl.data.buffer import stored_column, write_clusters
    from caps_rl.data.dataset import FLAT_SOURCE, flat_path, load_dataset_view

    _, a, _, _, _ = built
    src = tmp_path / "a"
    shutil.copytree(a.output, src)
    said: list[str] = []
    stale = flat_path(src).with_name(flat_path(src).name + ".tmp-999999999")
    (stale / "x").mkdir(parents=True)
    for n in (2, 5):
        view, info = load_dataset_view(src, episodes=n, log=said.append)
        same_samples(stored(view), stored(load_dataset(src, episodes=n)[0]))
        assert len(view) == info["samples"]
    assert len(said) == 1 and "flat copy" in said[0] and not stale.exists()  # built once
    one, _ = load_dataset_view(src, episodes=5, log=said.append)
    two, _ = load_dataset_view(src, episodes=5, log=said.append)
    write_clusters(one, torch.arange(3), torch.tensor([7, 8, 9]))
    assert stored_column(one, "cluster_id")[:3].tolist() == [7, 8, 9]
    assert stored_column(two, "cluster_id")[:3].tolist() != [7, 8, 9]
    assert stored_column(load_dataset(src)[0], "cluster_id")[:3].tolist() != [7, 8, 9]
    # the dataset changes (its manifest does): the flat copy is made again
    manifest = json.loads((src / MANIFEST).read_text())
    manifest["note"] = "changed"
    (src / MANIFEST).write_text(json.dumps(manifest))
    load_dataset_view(src, episodes=5, log=said.append)
    assert len(said) == 2
    assert json.loads((flat_path(src) / FLAT_SOURCE).read_text())["note"] == "changed"
