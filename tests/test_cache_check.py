"""Self-checking caches: `check_cache` and `open_cache` find flipped bytes, cuts and edits, naming the video."""

from __future__ import annotations

import hashlib
import shutil

import h5py
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from stipgraph.cache.check import CacheProblem, CheckReport, check_cache
from stipgraph.cache.reader import open_cache
from stipgraph.cache.schema import array_digest, index_path
from stipgraph.errors import InputError


def copy_cache(source, folder):
    target = folder / source.name
    shutil.copyfile(source, target)
    shutil.copyfile(index_path(source), index_path(target))
    return target


def largest_track(path) -> tuple[str, str]:
    """(video, track) of the track with the most object rows: its object arrays are compressed."""
    with h5py.File(path, "r") as handle:
        sizes = {
            (video, track): node["object_features"].size
            for video, group in handle["videos"].items()
            for track, node in group["tracks"].items()
        }
    return max(sizes, key=sizes.get)


def storage_extent(path, name: str) -> tuple[int, int, bool]:
    """(file offset, byte size, compressed) of a dataset's data (its first chunk if chunked)."""
    with h5py.File(path, "r") as handle:
        dataset = handle[name]
        if dataset.chunks is None:
            return dataset.id.get_offset(), dataset.id.get_storage_size(), False
        info = dataset.id.get_chunk_info(0)
        return info.byte_offset, info.size, True


def flip_byte(path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x5A
    path.write_bytes(bytes(data))


def test_clean_cache_is_ok(tiny_cache):
    report = check_cache(tiny_cache)
    rows = pq.read_table(index_path(tiny_cache)).num_rows
    assert isinstance(report, CheckReport) and report.ok and report.problems == []
    assert report.videos_checked == report.videos_expected == 9 and report.tracks_checked == rows
    assert report.lines() == [f"{tiny_cache}: ok (9 of 9 videos, {rows} tracks checked)"]
    with open_cache(tiny_cache, verify="full") as cache:
        assert len(cache.index) == rows


@pytest.mark.parametrize("array", ["object_features", "frames", "context"])
def test_flipped_byte_inside_a_dataset_is_found_and_refused_by_name(tiny_cache, tmp_path, array):
    path = copy_cache(tiny_cache, tmp_path)
    video, track = largest_track(path)
    name = f"videos/{video}/context" if array == "context" else f"videos/{video}/tracks/{track}/{array}"
    offset, size, compressed = storage_extent(path, name)
    if array != "context":
        assert compressed == (array == "object_features")
    flip_byte(path, offset + size // 2)

    report = check_cache(path)
    assert not report.ok and report.bad_videos == [video]
    assert all(problem.video == video for problem in report.problems)
    assert f"videos/{video}" in report.lines()[1]
    with open_cache(path) as cache:  # metadata is intact: opening works, reading the array does not
        other = next(row for row in cache.index if row["video"] != video)
        cache.load_track(other["video"], other["track"])
        with pytest.raises(InputError, match=f"videos/{video}") as error:
            if array == "context":
                cache.load_context(video)
            else:
                cache.load_track(video, track)
        assert str(path) in str(error.value) and array in str(error.value)
    with pytest.raises(InputError, match=f"videos/{video}"):
        open_cache(path, verify="full")


@pytest.mark.parametrize("fraction", [0.0, 0.001, 0.25, 0.5, 0.75, 0.999, 1.0])
def test_truncated_cache_is_refused_never_read_short(tiny_cache, tmp_path, fraction):
    path = copy_cache(tiny_cache, tmp_path)
    data = path.read_bytes()
    cut = min(len(data) - 1, int(len(data) * fraction))
    path.write_bytes(data[:cut])
    with pytest.raises(InputError) as error:
        with open_cache(path) as cache:
            for row in cache.index:
                cache.load_track(row["video"], row["track"])
    assert str(path) in str(error.value)
    assert not check_cache(path).ok


def test_truncated_index_is_refused(tiny_cache, tmp_path):
    path = copy_cache(tiny_cache, tmp_path)
    index_path(path).write_bytes(index_path(tiny_cache).read_bytes()[:-10])
    with pytest.raises(InputError, match="does not belong"):
        open_cache(path)
    assert [problem.path for problem in check_cache(path).problems] == [str(index_path(path))]


def test_edited_video_attribute_is_refused_on_open_naming_the_video(tiny_cache, tmp_path):
    path = copy_cache(tiny_cache, tmp_path)
    with h5py.File(path, "r+") as handle:
        video = sorted(handle["videos"])[2]
        handle[f"videos/{video}"].attrs["width"] += 1
    with pytest.raises(InputError, match=f"videos/{video}: checksum mismatch"):
        open_cache(path)
    assert check_cache(path).bad_videos == [video]


def test_edited_label_is_refused_by_track_targets(tiny_cache, tmp_path):
    path = copy_cache(tiny_cache, tmp_path)
    with open_cache(path) as cache:
        row = next(row for row in cache.index if row["kind"] == "beh")
    with h5py.File(path, "r+") as handle:
        cross = handle[f"videos/{row['video']}/tracks/{row['track']}/labels/cross"]
        cross[0] = 1 - cross[0]
    with open_cache(path) as cache:
        with pytest.raises(InputError, match=f"videos/{row['video']}/tracks/{row['track']}: checksum mismatch"):
            cache.track_targets()


def test_array_whose_digest_is_rewritten_too_is_refused(tiny_cache, tmp_path):
    """Rewriting an array and its digest still breaks the video's sha256, which covers the digests."""
    path = copy_cache(tiny_cache, tmp_path)
    video, track = largest_track(path)
    with h5py.File(path, "r+") as handle:
        node = handle[f"videos/{video}/tracks/{track}"]
        boxes = node["boxes"][()] + 1
        node["boxes"][...] = boxes
        digests = node.attrs["array_sha256"].replace(array_digest(boxes - 1), array_digest(boxes))
        node.attrs["array_sha256"] = digests
    with pytest.raises(InputError, match=f"videos/{video}: checksum mismatch"):
        open_cache(path)


def test_deleted_track_is_refused_naming_the_video(tiny_cache, tmp_path):
    path = copy_cache(tiny_cache, tmp_path)
    video, track = largest_track(path)
    with h5py.File(path, "r+") as handle:
        del handle[f"videos/{video}/tracks/{track}"]
    with pytest.raises(InputError, match=f"videos/{video}: checksum mismatch"):
        open_cache(path)
    report = check_cache(path)
    assert video in report.bad_videos and any("do not match" in problem.message for problem in report.problems)


def test_every_damaged_video_is_reported(tiny_cache, tmp_path):
    path = copy_cache(tiny_cache, tmp_path)
    with h5py.File(path, "r+") as handle:
        videos = sorted(handle["videos"])[:2]
    for video in videos:
        offset, size, _ = storage_extent(path, f"videos/{video}/context")
        flip_byte(path, offset + size // 3)
    report = check_cache(path)
    assert report.bad_videos == videos
    assert report.summary().startswith(f"{path}: {len(report.problems)} problem(s) in 2 video(s)")


def test_edited_root_attribute_is_refused(tiny_cache, tmp_path):
    path = copy_cache(tiny_cache, tmp_path)
    with h5py.File(path, "r+") as handle:
        handle.attrs["object_classes"] = handle.attrs["object_classes"].replace("person", "persen")
    with pytest.raises(InputError, match="root attributes differ"):
        open_cache(path)
    assert [problem.message for problem in check_cache(path).problems] == [
        "root attributes differ from what was written (checksum mismatch)"
    ]


def test_index_that_disagrees_with_the_frames_is_reported(tiny_cache, tmp_path):
    path = copy_cache(tiny_cache, tmp_path)
    rows = pq.read_table(index_path(path)).to_pylist()
    rows[3]["first_frame"] += 1
    pq.write_table(pa.Table.from_pylist(rows, schema=pq.read_schema(index_path(path))), index_path(path))
    with h5py.File(path, "r+") as handle:  # index_sha256 is checked on its own, not by attributes_sha256
        handle.attrs["index_sha256"] = hashlib.sha256(index_path(path).read_bytes()).hexdigest()
    report = check_cache(path)
    assert report.bad_videos == [rows[3]["video"]]
    assert "index row says frames" in report.problems[0].message
    assert report.problems[0].record == f"videos/{rows[3]['video']}/tracks/{rows[3]['track']}"


def test_missing_foreign_and_old_files_are_reported(tiny_cache, tmp_path):
    assert not check_cache(tmp_path / "none.h5").ok
    (tmp_path / "text.h5").write_text("not hdf5")
    assert check_cache(tmp_path / "text.h5").problems[0].message == "not an HDF5 file"
    path = copy_cache(tiny_cache, tmp_path)
    with h5py.File(path, "r+") as handle:
        handle.attrs["schema_version"] = 2
    (problem,) = check_cache(path).problems
    assert "schema version 2, this stipgraph reads 3" in problem.message and problem.video is None
    with pytest.raises(InputError, match="schema version 2"):
        open_cache(path)


def test_unknown_verify_mode_is_refused(tiny_cache):
    with pytest.raises(InputError, match="verify"):
        open_cache(tiny_cache, verify="never")


def test_problem_names_its_video():
    problem = CacheProblem(path="c.h5", record="videos/video_0001/tracks/0_1/boxes", message="bad")
    assert problem.video == "video_0001" and str(problem) == "c.h5: videos/video_0001/tracks/0_1/boxes: bad"
    assert CacheProblem(path="c.parquet", record=None, message="bad").video is None


def test_verification_reads_every_array(tiny_cache, monkeypatch):
    """`verify="full"` digests exactly the arrays `load_track`/`load_context` would return."""
    from stipgraph.cache import schema

    seen = []
    real = schema.array_digest
    monkeypatch.setattr(schema, "array_digest", lambda values: seen.append(values.nbytes) or real(values))
    open_cache(tiny_cache, verify="full").close()
    with h5py.File(tiny_cache, "r") as handle:
        total = []
        handle.visititems(lambda name, node: total.append(node.nbytes) if isinstance(node, h5py.Dataset) else None)
    assert sum(seen) == sum(total) and len(seen) == len(total)
