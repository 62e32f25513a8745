"""Sharded extraction and `merge_caches`: 3 shards merged equal the unsharded cache; refusals."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest

from stipgraph.cache.check import check_cache
from stipgraph.cache.lock import lock_path
from stipgraph.cache.merge import merge_caches
from stipgraph.cache.reader import open_cache
from stipgraph.cache.schema import index_path
from stipgraph.datasets import jaad
from stipgraph.errors import InputError
from stipgraph.extract.config import FeaturesConfig, parse_shard, shard_videos
from stipgraph.extract.run import run_features


def cfg(root, out, **options) -> FeaturesConfig:
    options.setdefault("progress", False)
    return FeaturesConfig(dataset="jaad", root=root, out=out, **options)


def h5_contents(path) -> dict:
    """Every attribute and array of an HDF5 file, keyed by object path."""
    contents = {}
    with h5py.File(path, "r") as handle:
        contents["/"] = {k: np.asarray(v).tolist() for k, v in handle.attrs.items()}

        def visit(name, node):
            contents[name + "@attrs"] = {k: np.asarray(v).tolist() for k, v in node.attrs.items()}
            if isinstance(node, h5py.Dataset):
                contents[name] = (str(node.dtype), node.shape, node[()].tobytes())

        handle.visititems(visit)
    return contents


def copy_cache(source, target):
    shutil.copyfile(source, target)
    shutil.copyfile(index_path(source), index_path(target))
    return target


@pytest.fixture(scope="module")
def runs(small_jaad_root, tmp_path_factory):
    """The unsharded cache of `small_jaad_root` and its three shards (1/3, 2/3, 3/3)."""
    folder = tmp_path_factory.mktemp("shards")
    full = run_features(cfg(small_jaad_root, folder / "full.h5"))
    shards = [run_features(cfg(small_jaad_root, folder / f"shard{i}.h5", shard=(i, 3))) for i in (1, 2, 3)]
    return full, shards


def test_three_shards_merged_equal_the_unsharded_cache(runs, tmp_path):
    full, shards = runs
    merged = merge_caches([shards[2], shards[0], shards[1]], tmp_path / "merged.h5")
    assert merged == tmp_path / "merged.h5"
    contents = h5_contents(merged)
    assert contents == h5_contents(full)
    assert contents["/"]["appearance_groups"] == '["orientation","appearance"]'
    carried = [name for name in contents if name.endswith(("/orientation", "/appearance"))]
    assert len(carried) == 2 * sum(1 for name in contents if name.endswith("/frames")) > 0
    assert pq.read_table(index_path(merged)).equals(pq.read_table(index_path(full)))
    assert index_path(merged).read_bytes() == index_path(full).read_bytes()
    assert merged.read_bytes() == full.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["merged.h5", "merged.parquet"]
    assert check_cache(merged).ok


def test_shards_split_the_sorted_videos_every_nth(runs, small_jaad_root):
    full, shards = runs
    videos = jaad.list_videos(small_jaad_root)
    with h5py.File(full, "r") as handle:
        full_attrs = dict(handle.attrs)
    assert json.loads(full_attrs["shard"]) is None
    seen = []
    for i, path in enumerate(shards, start=1):
        assert shard_videos(videos, (i, 3)) == sorted(videos)[i - 1 :: 3]
        with open_cache(path) as cache:
            assert cache.videos() == sorted(videos)[i - 1 :: 3]
            assert cache.attrs["videos"] == cache.videos() and cache.attrs["n_videos"] == len(cache.videos())
            shard = cache.attrs["shard"]
            assert (shard["index"], shard["count"], shard["n_videos_total"]) == (i, 3, len(videos))
            assert cache.attrs["config_hash"] == full_attrs["config_hash"]
            assert cache.attrs["config_json"] == json.loads(full_attrs["config_json"])
            assert {row["video"] for row in cache.index} <= set(cache.videos())
            seen += cache.videos()
        assert check_cache(path).ok
    assert sorted(seen) == sorted(videos)


@pytest.mark.parametrize("text, expected", [("1/3", (1, 3)), ("3/3", (3, 3)), (" 2/4", (2, 4)), ("1/1", (1, 1))])
def test_parse_shard(text, expected):
    assert parse_shard(text) == expected


@pytest.mark.parametrize("text", ["0/3", "4/3", "3", "a/b", "1/3/5", "-1/3", ""])
def test_bad_shard_text_is_an_input_error(text):
    with pytest.raises(InputError, match="shard"):
        parse_shard(text)


@pytest.mark.parametrize("shard", [(0, 3), (4, 3), (1, 0), ("1", "3"), (1.0, 3)])
def test_bad_shard_option_is_refused_before_any_output(small_jaad_root, tmp_path, shard):
    with pytest.raises(InputError, match="shard"):
        run_features(cfg(small_jaad_root, tmp_path / "c.h5", shard=shard))
    assert list(tmp_path.iterdir()) == []


def test_shard_without_videos_is_refused(small_jaad_root, tmp_path):
    with pytest.raises(InputError, match="shard 3/3 has no videos: only 2"):
        run_features(cfg(small_jaad_root, tmp_path / "c.h5", videos=["video_0198", "video_0073"], shard=(3, 3)))
    assert list(tmp_path.iterdir()) == []


def test_missing_shard_is_refused_naming_the_files(runs, tmp_path):
    _, shards = runs
    with pytest.raises(InputError, match="missing shard") as error:
        merge_caches(shards[:2], tmp_path / "m.h5")
    assert "3/3" in str(error.value) and str(shards[0]) in str(error.value) and str(shards[1]) in str(error.value)
    assert list(tmp_path.iterdir()) == []


def test_overlapping_shards_are_refused(runs, tmp_path):
    _, shards = runs
    twin = copy_cache(shards[1], tmp_path / "again.h5")
    with pytest.raises(InputError, match="overlapping shards") as error:
        merge_caches([*shards, twin], tmp_path / "m.h5")
    assert str(shards[1]) in str(error.value) and str(twin) in str(error.value)
    with pytest.raises(InputError, match="given twice"):
        merge_caches([*shards, shards[0]], tmp_path / "m.h5")
    assert not (tmp_path / "m.h5").exists()


def test_shards_of_another_configuration_are_refused(runs, small_jaad_root, tmp_path):
    _, shards = runs
    other = run_features(cfg(small_jaad_root, tmp_path / "other.h5", shard=(3, 3), max_objects=5))
    with pytest.raises(InputError, match="different configurations") as error:
        merge_caches([shards[0], shards[1], other], tmp_path / "m.h5")
    assert str(shards[0]) in str(error.value) and str(other) in str(error.value)


def test_shards_of_another_count_are_refused(runs, small_jaad_root, tmp_path):
    _, shards = runs
    half = run_features(cfg(small_jaad_root, tmp_path / "half.h5", shard=(2, 2)))
    with pytest.raises(InputError, match="different splits") as error:
        merge_caches([shards[0], half], tmp_path / "m.h5")
    assert "1/3" in str(error.value) and "2/2" in str(error.value)


def test_unsharded_cache_and_bad_outputs_are_refused(runs, tmp_path):
    full, shards = runs
    with pytest.raises(InputError, match="not a shard cache") as error:
        merge_caches([full], tmp_path / "m.h5")
    assert str(full) in str(error.value)
    with pytest.raises(InputError, match="overwrite one of its shards"):
        merge_caches(shards, shards[0])
    with pytest.raises(InputError, match="HDF5 file path"):
        merge_caches(shards, tmp_path / "m.parquet")
    with pytest.raises(InputError, match="no shard caches"):
        merge_caches([], tmp_path / "m.h5")


def test_damaged_shard_is_refused_naming_the_video(runs, tmp_path):
    _, shards = runs
    damaged = copy_cache(shards[1], tmp_path / "damaged.h5")
    with h5py.File(damaged, "r+") as handle:
        video = sorted(handle["videos"])[0]
        track = sorted(handle[f"videos/{video}/tracks"])[0]
        boxes = handle[f"videos/{video}/tracks/{track}/boxes"]
        boxes[0, 0] += 1.0
    with pytest.raises(InputError, match=f"videos/{video}/tracks/{track}: checksum mismatch"):
        merge_caches([shards[0], damaged, shards[2]], tmp_path / "m.h5")
    assert not (tmp_path / "m.h5").exists()


def test_merge_replaces_an_old_output_and_leaves_no_lock(runs, tmp_path):
    _, shards = runs
    out = tmp_path / "m.h5"
    out.write_bytes(b"old")
    merge_caches(shards, out)
    assert check_cache(out).ok and not lock_path(out).exists()
