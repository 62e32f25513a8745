"""The cache writer: layout and dtypes of docs/cache.md, the index, the parts folder and the lock."""

from __future__ import annotations

import hashlib
import json
import os
import socket
import subprocess
import sys

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from stipgraph.cache import writer as cache_writer
from stipgraph.cache.lock import extraction_lock
from stipgraph.cache.schema import index_path
from stipgraph.cache.writer import open_parts, parts_dir, write_video_part
from stipgraph.datasets import jaad
from stipgraph.errors import InputError
from stipgraph.extract import geometry
from stipgraph.extract.config import FeaturesConfig, config_json
from stipgraph.extract.run import feature_mode, run_features, video_part
from stipgraph.protocols import targets_from_track

DOCUMENTED_ROOT_ATTRIBUTES = {
    "schema", "schema_version", "dataset", "mode", "encoder", "weights", "preprocessing", "spatial_fields",
    "pedestrian_fields", "context_fields", "object_fields", "object_classes", "config_json", "config_hash",
    "fps", "complete", "stipgraph_version", "index_sha256", "videos", "n_videos", "n_tracks", "shard",
    "attributes_sha256", "appearance_groups", "orientation_fields", "appearance_fields",
}  # fmt: skip
TRACK_DTYPES = {
    "frames": np.int32, "boxes": np.float32, "pedestrian": np.float32, "object_offsets": np.int64,
    "object_features": np.float32, "object_spatial": np.float32, "object_class": np.int16,
}  # fmt: skip


def split_of(root, video_id):
    """The split named by the split files, read independently of the reader."""
    for split in ("train", "val", "test"):
        path = root / "split_ids" / "default" / f"{split}.txt"
        if path.exists() and video_id in path.read_text().split():
            return split
    return "none"


def test_root_attributes(tiny_cache, small_jaad_root):
    with h5py.File(tiny_cache, "r") as cache:
        attrs = dict(cache.attrs)
    assert set(attrs) == DOCUMENTED_ROOT_ATTRIBUTES
    assert attrs["schema"] == "stipgraph-cache" and attrs["schema_version"] == 3
    identity = (attrs["dataset"], attrs["mode"], attrs["encoder"], attrs["weights"])
    assert identity == ("jaad", "geometry", "geometry-v1", "none")
    assert attrs["preprocessing"] == "{}" and bool(attrs["complete"]) is True and attrs["fps"] == 30.0
    spatial = ["dx_min", "dy_min", "dx_max", "dy_max", "dx_c", "dy_c", "union_w", "union_h"]
    assert json.loads(attrs["spatial_fields"]) == spatial
    assert json.loads(attrs["pedestrian_fields"]) == list(geometry.PEDESTRIAN_FIELDS)
    assert json.loads(attrs["object_fields"]) == list(geometry.OBJECT_FIELDS)
    assert json.loads(attrs["context_fields"]) == list(geometry.context_spec("jaad").fields)
    assert attrs["config_hash"] == hashlib.sha256(attrs["config_json"].encode()).hexdigest()[:16]
    config = json.loads(attrs["config_json"])
    assert config["max_objects"] == 10 and config["root"] == str(small_jaad_root.resolve()) and config["videos"] is None
    assert attrs["index_sha256"] == hashlib.sha256(index_path(tiny_cache).read_bytes()).hexdigest()


def test_layout_and_dtypes(tiny_cache, small_jaad_root):
    n_context = len(geometry.context_spec("jaad").fields)
    with h5py.File(tiny_cache, "r") as cache:
        assert sorted(cache["videos"]) == jaad.list_videos(small_jaad_root)
        for video_id, group in cache["videos"].items():
            video = jaad.read_video(small_jaad_root, video_id)
            size = (group.attrs["width"], group.attrs["height"], group.attrs["n_frames"])
            assert size == (video.width, video.height, video.n_frames)
            assert bool(group.attrs["complete"]) and group.attrs["fps"] == 30.0
            assert h5py.h5o.get_info(group.id).ctime == 0
            assert group["context"].shape == (video.n_frames, n_context) and group["context"].dtype == np.float32
            assert sorted(group["tracks"]) == sorted(t.track_id for t in video.tracks)
            for track in video.tracks:
                node = group["tracks"][track.track_id]
                for name, dtype in TRACK_DTYPES.items():
                    assert node[name].dtype == dtype, f"{video_id}/{track.track_id}/{name}"
                    assert h5py.h5o.get_info(node[name].id).ctime == 0  # no creation timestamps
                length, count = track.n_frames, node["object_class"].shape[0]
                assert node["pedestrian"].shape == (length, len(geometry.PEDESTRIAN_FIELDS))
                assert node["object_offsets"].shape == (length + 1,) and node["object_offsets"][-1] == count
                assert node["object_spatial"].shape == (count, 8)
                labels = node["labels"]
                expected = set(track.behaviour) if track.kind == "beh" else set()
                assert set(labels) == expected and all(labels[n].dtype == np.int8 for n in labels)


def test_index_rows_match_the_reader(tiny_cache, small_jaad_root):
    rows = pq.read_table(index_path(tiny_cache)).to_pylist()
    expected_rows = []
    for video_id in jaad.list_videos(small_jaad_root):
        video = jaad.read_video(small_jaad_root, video_id)
        assert sum(r["video"] == video_id for r in rows) == len(video.tracks)
        for track in video.tracks:
            target = targets_from_track(video_id, track)
            cross = track.behaviour.get("cross") if track.kind == "beh" else None
            onset = int(track.frames[np.argmax(cross == 1)]) if cross is not None and (cross == 1).any() else None
            expected_rows.append(
                (video_id, track.track_id, track.kind, split_of(small_jaad_root, video_id), int(track.frames[0]),
                 int(track.frames[-1]), track.n_frames, onset is not None, onset, target.crossing,
                 target.crossing_point_index, track.old_id)
            )  # fmt: skip
    got = [
        (r["video"], r["track"], r["kind"], r["split"], r["first_frame"], r["last_frame"], r["n_frames"], r["crosses"],
         r["crossing_onset"], r["crossing"], r["crossing_point_index"], r["old_id"])
        for r in rows
    ]  # fmt: skip
    assert got == expected_rows
    assert {r["split"] for r in rows} == {"train", "val"}
    assert any(r["crosses"] for r in rows) and any(r["crossing_onset"] is None for r in rows)


def test_index_schema_is_documented(tiny_cache):
    schema = pq.read_schema(index_path(tiny_cache))
    assert schema.names == [
        "video", "track", "kind", "split", "first_frame", "last_frame", "n_frames", "crosses", "crossing_onset",
        "crossing", "crossing_point", "crossing_point_index", "decision_point", "old_id",
    ]  # fmt: skip
    assert schema.field("crossing").type == pa.int8() and schema.field("crossing_onset").type == pa.int32()
    assert schema.field("crosses").type == pa.bool_() and schema.field("n_frames").type == pa.int32()


def test_finished_extraction_leaves_no_parts_lock_or_temp_files(tiny_cache):
    assert sorted(p.name for p in tiny_cache.parent.iterdir()) == ["jaad.h5", "jaad.parquet"]


def test_video_without_tracks_and_video_in_no_split(make_jaad_root, tmp_path):
    root = make_jaad_root(train=["video_0181"], unsplit=["video_0343", "video_0073"])
    out = run_features(FeaturesConfig("jaad", root, tmp_path / "c.h5", progress=False))
    rows = pq.read_table(index_path(out)).to_pylist()
    assert {r["video"]: r["split"] for r in rows} == {"video_0181": "train", "video_0073": "none"}
    with h5py.File(out, "r") as cache:
        empty = cache["videos/video_0343"]
        assert len(empty["tracks"]) == 0 and empty["context"].shape[0] == empty.attrs["n_frames"] > 0


def test_lock_of_a_live_process_is_refused(tmp_path):
    lock = tmp_path / "c.h5.lock"
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock.write_text(json.dumps({"host": socket.gethostname(), "pid": sleeper.pid}))
        with pytest.raises(InputError, match=f"pid {sleeper.pid}") as error:
            with extraction_lock(lock):
                pass
        assert str(lock) in str(error.value)
        assert lock.exists()
    finally:
        sleeper.kill()
        sleeper.wait()


def test_lock_of_another_host_is_refused(tmp_path):
    lock = tmp_path / "c.h5.lock"
    lock.write_text(json.dumps({"host": "elsewhere.invalid", "pid": 1}))
    with pytest.raises(InputError, match="elsewhere.invalid"):
        with extraction_lock(lock):
            pass


@pytest.mark.parametrize("content", ["dead", "garbage"])
def test_stale_lock_is_taken_over_and_released(tmp_path, content):
    lock = tmp_path / "c.h5.lock"
    if content == "dead":
        finished = subprocess.Popen([sys.executable, "-c", "pass"])
        finished.wait()
        lock.write_text(json.dumps({"host": socket.gethostname(), "pid": finished.pid}))
    else:
        lock.write_text("not json")
    with extraction_lock(lock):
        assert json.loads(lock.read_text())["pid"] == os.getpid()
    assert not lock.exists()


def test_lock_is_released_when_the_body_fails(tmp_path):
    lock = tmp_path / "c.h5.lock"
    with pytest.raises(RuntimeError):
        with extraction_lock(lock):
            raise RuntimeError("boom")
    assert not lock.exists()


def test_parts_folder_of_another_configuration_is_refused(tmp_path):
    folder = tmp_path / "c.h5.parts"
    open_parts(folder, '{"max_objects":10}')
    (folder / "video_0001.h5.tmp").write_bytes(b"half")
    assert open_parts(folder, '{"max_objects":10}') == folder  # same configuration: resumed
    assert not (folder / "video_0001.h5.tmp").exists()  # half-written parts are dropped
    with pytest.raises(InputError, match="another configuration") as error:
        open_parts(folder, '{"max_objects":5}')
    assert str(folder) in str(error.value)


def test_parts_without_manifest_are_refused(tmp_path):
    folder = tmp_path / "c.h5.parts"
    folder.mkdir()
    (folder / "video_0001.h5").write_bytes(b"")
    with pytest.raises(InputError, match="no manifest"):
        open_parts(folder, "{}")


def _cfg(root, out):
    return FeaturesConfig("jaad", root, out, progress=False)


def test_part_of_another_configuration_is_refused_at_assembly(small_jaad_root, tmp_path):
    out = tmp_path / "c.h5"
    cfg = _cfg(small_jaad_root, out)
    mode = feature_mode(cfg)
    content = config_json(cfg, mode)
    folder = open_parts(parts_dir(out), content)
    video = jaad.read_video(small_jaad_root, "video_0198")
    write_video_part(folder, video_part(video), mode.extract_video(video), mode, "0000000000000000")
    attributes = cache_writer.root_attributes(mode, "jaad", content, 30.0)
    with pytest.raises(InputError, match="another configuration"):
        cache_writer.assemble_cache(folder, out, ["video_0198"], {}, attributes)
    assert not out.exists()


def test_write_part_rejects_arrays_that_break_the_layout(small_jaad_root, tmp_path):
    cfg = _cfg(small_jaad_root, tmp_path / "c.h5")
    mode = feature_mode(cfg)
    video = jaad.read_video(small_jaad_root, "video_0198")
    features = mode.extract_video(video)
    track_id = video.tracks[0].track_id
    features["tracks"][track_id]["pedestrian"] = features["tracks"][track_id]["pedestrian"][:, :-1]
    with pytest.raises(ValueError, match="pedestrian"):
        write_video_part(tmp_path, video_part(video), features, mode, "0" * 16)
    assert not (tmp_path / "video_0198.h5").exists()
