"""The cache reader: round trip with the extractor, protocol targets, and every refusal."""

from __future__ import annotations

import hashlib
import json
import shutil

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from stipgraph.cache.reader import FeatureCache, TrackArrays, open_cache
from stipgraph.cache.schema import attributes_digest, index_path
from stipgraph.datasets import jaad
from stipgraph.errors import InputError
from stipgraph.extract.config import FeaturesConfig
from stipgraph.extract.geometry import extract_video
from stipgraph.extract.run import run_features
from stipgraph.protocols import benchmark_windows, paper_windows, targets_from_track

ARRAY_NAMES = ("frames", "boxes", "pedestrian", "object_offsets", "object_features", "object_spatial", "object_class")


def copy_cache(source, folder):
    target = folder / source.name
    shutil.copyfile(source, target)
    shutil.copyfile(index_path(source), index_path(target))
    return target


def test_round_trip_equals_what_extraction_produced(tiny_cache, small_jaad_root):
    config = FeaturesConfig("jaad", small_jaad_root, tiny_cache, progress=False)
    with open_cache(tiny_cache) as cache:
        assert cache.videos() == jaad.list_videos(small_jaad_root)
        for video_id in cache.videos():
            video = jaad.read_video(small_jaad_root, video_id)
            expected = extract_video(video, config)
            np.testing.assert_array_equal(cache.load_context(video_id), expected["context"])
            assert cache.video_size(video_id) == (video.width, video.height)
            for track_id, arrays in expected["tracks"].items():
                loaded = cache.load_track(video_id, track_id)
                assert isinstance(loaded, TrackArrays)
                for name in ARRAY_NAMES:
                    got, want = getattr(loaded, name), arrays[name]
                    assert got.dtype == want.dtype and got.tobytes() == want.tobytes(), f"{video_id}/{track_id}/{name}"
                assert loaded.labels.keys() == arrays["labels"].keys()
                for name, values in arrays["labels"].items():
                    np.testing.assert_array_equal(loaded.labels[name], values)


def test_attributes_and_dimensions(tiny_cache):
    with open_cache(tiny_cache) as cache:
        assert cache.pedestrian_dim == len(cache.attrs["pedestrian_fields"]) == 21
        assert cache.object_dim == len(cache.attrs["object_fields"]) == 26
        assert cache.context_dim == len(cache.attrs["context_fields"]) == 17
        assert cache.fps == 30.0
        assert cache.attrs["complete"] is True and cache.attrs["preprocessing"] == {}
        assert cache.attrs["config_json"]["dataset"] == "jaad" and len(cache.attrs["spatial_fields"]) == 8
        first = cache.index[0]
        track = cache.load_track(first["video"], first["track"])
        assert track.pedestrian.shape[1] == cache.pedestrian_dim and track.object_features.shape[1] == cache.object_dim
        assert cache.load_context(first["video"]).shape[1] == cache.context_dim


def test_track_targets_equal_those_built_from_records(tiny_cache, small_jaad_root):
    expected = {}
    for video_id in jaad.list_videos(small_jaad_root):
        for track in jaad.read_video(small_jaad_root, video_id).tracks:
            expected[(video_id, track.track_id)] = targets_from_track(video_id, track)
    with open_cache(tiny_cache) as cache:
        targets = cache.track_targets()
        assert len(targets) == len(expected)
        for target in targets:
            reference = expected[(target.video, target.track)]
            assert (target.kind, target.n_frames, target.crossing, target.crossing_point_index) == (
                reference.kind, reference.n_frames, reference.crossing, reference.crossing_point_index,
            )  # fmt: skip
            if reference.cross is None:
                assert target.cross is None
            else:
                np.testing.assert_array_equal(target.cross, reference.cross)
        train = cache.track_targets("train")
        val_beh = cache.track_targets("val", kinds=["beh"])
        assert {t.video for t in train} <= set(jaad.read_splits(small_jaad_root)) and train
        assert val_beh and all(t.kind == "beh" for t in val_beh)
        assert len(train) + len(cache.track_targets("val")) == len(targets)
        assert cache.track_targets("test") == []


def test_targets_feed_both_protocols(tiny_cache):
    with open_cache(tiny_cache) as cache:
        for split in ("train", "val"):
            targets = cache.track_targets(split)
            assert paper_windows(targets, 30, 30)
            windows = benchmark_windows(targets, "beh")
            assert {w.label for w in windows} == {0, 1}, f"{split} needs both benchmark classes"
            assert len(benchmark_windows(targets, "all")) > len(windows)


def test_context_manager_closes_the_file(tiny_cache):
    with open_cache(tiny_cache) as cache:
        video = cache.videos()[0]
    with pytest.raises(InputError, match="unreadable group"):
        cache.load_context(video)


def test_unknown_track_or_video_is_an_input_error(tiny_cache):
    with open_cache(tiny_cache) as cache:
        with pytest.raises(InputError, match="no track"):
            cache.load_track(cache.videos()[0], "nobody")
        with pytest.raises(InputError, match="no video"):
            cache.load_context("video_9999")


def test_missing_cache_is_refused(tmp_path):
    with pytest.raises(InputError, match="does not exist") as error:
        open_cache(tmp_path / "nothing.h5")
    assert str(tmp_path / "nothing.h5") in str(error.value)


def test_missing_index_is_refused(tiny_cache, tmp_path):
    path = copy_cache(tiny_cache, tmp_path)
    index_path(path).unlink()
    with pytest.raises(InputError, match="Parquet index is missing") as error:
        open_cache(path)
    assert str(index_path(path)) in str(error.value)


def test_file_that_is_not_hdf5_is_refused(tmp_path):
    path = tmp_path / "cache.h5"
    path.write_text("video,track\n")
    with pytest.raises(InputError, match="not an HDF5 file") as error:
        open_cache(path)
    assert str(path) in str(error.value)


def _edit_root(path, **attributes):
    with h5py.File(path, "r+") as cache:
        for name, value in attributes.items():
            if value is None:
                del cache.attrs[name]
            else:
                cache.attrs[name] = value


@pytest.mark.parametrize(
    "attributes, message",
    [
        ({"schema": "someone-elses-cache"}, "not a stipgraph feature cache"),
        ({"schema": None}, "not a stipgraph feature cache"),
        ({"schema_version": 1}, "schema version 1, this stipgraph reads 3"),
        ({"schema_version": 2}, "cache schema version 2, this stipgraph reads 3; re-extract it with `stipgraph features`"),
        ({"complete": False}, "incomplete cache"),
        ({"pedestrian_fields": "not json ["}, "pedestrian_fields"),
        ({"index_sha256": "0" * 64}, "does not belong"),
    ],
)
def test_foreign_or_incomplete_cache_is_refused(tiny_cache, tmp_path, attributes, message):
    path = copy_cache(tiny_cache, tmp_path)
    _edit_root(path, **attributes)
    with pytest.raises(InputError, match=message) as error:
        open_cache(path)
    assert str(path.parent) in str(error.value)


def test_incomplete_video_group_is_refused(tiny_cache, tmp_path):
    path = copy_cache(tiny_cache, tmp_path)
    with h5py.File(path, "r+") as cache:
        video_id = sorted(cache["videos"])[1]
        cache[f"videos/{video_id}"].attrs["complete"] = False
    with pytest.raises(InputError, match=f"videos/{video_id}: video group is incomplete"):
        open_cache(path)


def test_index_of_another_cache_is_refused(tiny_cache, small_jaad_root, tmp_path):
    config = FeaturesConfig("jaad", small_jaad_root, tmp_path / "other" / "c.h5", videos=["video_0198"], progress=False)
    other = run_features(config)
    path = copy_cache(tiny_cache, tmp_path)
    shutil.copyfile(index_path(other), index_path(path))
    with pytest.raises(InputError, match="does not belong"):
        open_cache(path)


@pytest.mark.parametrize("change", ["drop_row", "rename_track", "wrong_length"])
def test_index_rows_that_do_not_match_the_tracks_are_refused(tiny_cache, tmp_path, change):
    path = copy_cache(tiny_cache, tmp_path)
    rows = pq.read_table(index_path(path)).to_pylist()
    if change == "drop_row":
        rows = rows[1:]
    elif change == "rename_track":
        rows[0]["track"] = "ghost"
    else:
        rows[0]["n_frames"] += 1
    pq.write_table(pa.Table.from_pylist(rows, schema=pq.read_schema(index_path(path))), index_path(path))
    _edit_root(path, index_sha256=hashlib.sha256(index_path(path).read_bytes()).hexdigest())
    with pytest.raises(InputError, match="do not match") as error:
        open_cache(path)
    assert str(index_path(path)) in str(error.value)


def test_open_cache_returns_a_feature_cache(tiny_cache):
    cache = open_cache(tiny_cache)
    try:
        assert isinstance(cache, FeatureCache) and len(cache.index) == len(cache.track_targets())
    finally:
        cache.close()


def _edit_and_restamp(path, **attributes):
    """Edit root attributes and rewrite `attributes_sha256`, as a writer with that bug would."""
    _edit_root(path, **attributes)
    with h5py.File(path, "r+") as cache:
        cache.attrs["attributes_sha256"] = attributes_digest(cache.attrs)


def test_root_attributes_under_their_checksum_are_refused(tiny_cache, tmp_path):
    path = copy_cache(tiny_cache, tmp_path)
    _edit_root(path, fps=25.0)
    with pytest.raises(InputError, match="root attributes differ from what was written"):
        open_cache(path)


@pytest.mark.parametrize(
    "change, message",
    [
        ("drop_video", "video groups differ from the videos attribute"),
        ("n_videos", "videos / n_videos"),
        ("n_tracks", "the cache says n_tracks"),
        ("config_hash", "config_hash is not the hash of config_json"),
        ("shard", "is not a shard description"),
    ],
)
def test_inconsistent_root_attributes_are_refused(tiny_cache, tmp_path, change, message):
    path = copy_cache(tiny_cache, tmp_path)
    with open_cache(path) as cache:
        videos, n_tracks = cache.videos(), len(cache.index)
    edits = {
        "drop_video": {"videos": json.dumps(videos[1:]), "n_videos": len(videos) - 1},
        "n_videos": {"n_videos": len(videos) + 1},
        "n_tracks": {"n_tracks": n_tracks + 1},
        "config_hash": {"config_hash": "0" * 16},
        "shard": {"shard": json.dumps({"index": 4, "count": 3, "n_videos_total": 9, "videos_sha256": ""})},
    }[change]
    _edit_and_restamp(path, **edits)
    with pytest.raises(InputError, match=message):
        open_cache(path)


def test_arrays_are_checked_when_read_not_on_open(tiny_cache, tmp_path):
    path = copy_cache(tiny_cache, tmp_path)
    with h5py.File(path, "r+") as cache:
        video = sorted(cache["videos"])[0]
        context = cache[f"videos/{video}/context"]
        context[0, 0] += 1.0
    with open_cache(path) as cache:
        with pytest.raises(InputError, match=f"videos/{video}: checksum mismatch in array 'context'"):
            cache.load_context(video)
        assert cache.load_context(cache.videos()[1]).shape[1] == cache.context_dim
    with pytest.raises(InputError, match=f"videos/{video}: checksum mismatch in array 'context'"):
        open_cache(path, verify="full")
