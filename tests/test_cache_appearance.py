"""The cache's optional orientation and appearance groups: written from the reader's flags, read back,
verified by check-cache, absent (not zero) where the dataset has none, and as present for bystanders
as for behaviour pedestrians, so their presence tells nothing of a track's kind."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from stipgraph.cache.check import check_cache
from stipgraph.cache.reader import open_cache
from stipgraph.cache.schema import (
    APPEARANCE_FIELDS,
    ARRAY_DIGESTS,
    ORIENTATION_FIELDS,
    VIDEO_DIGEST,
    array_digest,
    video_digest,
)
from stipgraph.cache.writer import open_parts
from stipgraph.datasets import jaad
from stipgraph.datasets.synth import generate
from stipgraph.errors import InputError
from stipgraph.extract.config import FeaturesConfig
from stipgraph.extract.run import run_features
from stipgraph.io import canonical_json

GROUPS = ["orientation", "appearance"]
OLD_ARRAYS = ("frames", "boxes", "pedestrian", "object_offsets", "object_features", "object_spatial", "object_class")


def extract(root: Path, out: Path, dataset: str = "jaad", **options) -> Path:
    return run_features(FeaturesConfig(dataset=dataset, root=root, out=out, progress=False, **options))


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate("jaad", tmp_path_factory.mktemp("synth") / "jaad", videos=3, frames=60, write_videos=False)


@pytest.fixture(scope="module")
def synthetic_cache(synthetic_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return extract(synthetic_root, tmp_path_factory.mktemp("cache") / "synth.h5")


def test_the_groups_hold_the_readers_flags(synthetic_root: Path, synthetic_cache: Path) -> None:
    with open_cache(synthetic_cache, verify="full") as cache:
        assert cache.appearance_groups == ("orientation", "appearance")
        assert cache.attrs["orientation_fields"] == list(ORIENTATION_FIELDS)
        assert cache.attrs["appearance_fields"] == list(APPEARANCE_FIELDS)
        kinds = set()
        for video_id in cache.videos():
            video = jaad.read_video(synthetic_root, video_id)
            for track in video.tracks:
                arrays = cache.load_track(video_id, track.track_id)
                assert arrays.orientation.dtype == np.int8 and arrays.orientation.shape == (track.n_frames, 4)
                assert arrays.appearance.dtype == np.int8 and arrays.appearance.shape == (track.n_frames, 20)
                for group, names in (("orientation", ORIENTATION_FIELDS), ("appearance", APPEARANCE_FIELDS)):
                    expected = (np.stack([track.appearance[n] for n in names], axis=1) if track.appearance
                                else np.full((track.n_frames, len(names)), -1))
                    np.testing.assert_array_equal(getattr(arrays, group), expected)
                kinds.add((track.kind, bool(track.appearance)))
    assert ("beh", True) in kinds and ("people", True) not in kinds
    assert check_cache(synthetic_cache).ok


def test_a_root_without_the_folder_gives_no_groups_and_says_so_first(synthetic_root: Path, tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture) -> None:
    root = tmp_path / "old_copy"
    shutil.copytree(synthetic_root, root, ignore=shutil.ignore_patterns("annotations_appearance"))
    out = extract(root, tmp_path / "old.h5")
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith(f"note: {root} has no annotations_appearance/ folder") and "appearance_groups = []" in first
    with open_cache(out) as cache:
        assert cache.appearance_groups == ()
        row = cache.rows()[0]
        arrays = cache.load_track(row["video"], row["track"])
        assert arrays.orientation is None and arrays.appearance is None
    with h5py.File(out, "r") as handle:
        assert json.loads(handle.attrs["appearance_groups"]) == []
        assert not any("orientation" in node for node in _track_groups(handle))
    assert check_cache(out).ok


def _track_groups(handle: h5py.File) -> list[h5py.Group]:
    return [node for video in handle["videos"].values() for node in video["tracks"].values()]


def test_features_are_the_same_with_and_without_the_groups(synthetic_root: Path, synthetic_cache: Path,
                                                           tmp_path: Path) -> None:
    root = tmp_path / "old_copy"
    shutil.copytree(synthetic_root, root, ignore=shutil.ignore_patterns("annotations_appearance"))
    out = extract(root, tmp_path / "old.h5")
    with h5py.File(out, "r") as old, h5py.File(synthetic_cache, "r") as new:
        for video_id in old["videos"]:
            assert old[f"videos/{video_id}/context"][()].tobytes() == new[f"videos/{video_id}/context"][()].tobytes()
            for track_id, node in old[f"videos/{video_id}/tracks"].items():
                other = new[f"videos/{video_id}/tracks/{track_id}"]
                for name in (*OLD_ARRAYS, *(f"labels/{label}" for label in node["labels"])):
                    assert node[name][()].tobytes() == other[name][()].tobytes(), (video_id, track_id, name)
                old_digests, new_digests = (json.loads(n.attrs[ARRAY_DIGESTS]) for n in (node, other))
                assert {k: v for k, v in new_digests.items() if k not in GROUPS} == old_digests


def test_a_missing_file_leaves_that_videos_tracks_unknown_said_once(synthetic_root: Path, tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture) -> None:
    root = tmp_path / "partial"
    shutil.copytree(synthetic_root, root)
    (root / "annotations_appearance" / "video_0002_appearance.xml").unlink()
    out = extract(root, tmp_path / "partial.h5")
    lines = [line for line in capsys.readouterr().out.splitlines() if "annotations_appearance" in line]
    assert lines == [(f"note: 1 of 3 videos have no file in {root / 'annotations_appearance'} (the first: "
                      "video_0002): their tracks' orientation and appearance are unknown")]
    with open_cache(out) as cache:
        for row in cache.rows():
            arrays = cache.load_track(row["video"], row["track"])
            if row["video"] == "video_0002":
                assert (arrays.orientation == -1).all() and (arrays.appearance == -1).all()
            elif row["kind"] != "people":
                assert (arrays.orientation >= 0).all() and (arrays.appearance >= 0).all()


def test_pie_and_stip_caches_hold_no_groups(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    for dataset in ("pie", "stip"):
        root = generate(dataset, tmp_path / dataset, videos=1, frames=20, write_videos=False)
        with open_cache(extract(root, tmp_path / f"{dataset}.h5", dataset=dataset)) as cache:
            assert cache.appearance_groups == ()
    assert "annotations_appearance" not in str(capsys.readouterr())


def test_resuming_with_the_folder_added_or_removed_is_refused(tmp_path: Path) -> None:
    folder = tmp_path / "x.h5.parts"
    open_parts(folder, '{"max_objects":10}')
    assert open_parts(folder, '{"max_objects":10}') == folder
    with pytest.raises(InputError, match=r"appearance groups \[\], this run has \['orientation', 'appearance'\]"):
        open_parts(folder, '{"max_objects":10}', ("orientation", "appearance"))


def _rewrite(path: Path, video_id: str, track_id: str, name: str, values: np.ndarray) -> None:
    """Replace one array with consistent digests, as a writer bug would leave it."""
    with h5py.File(path, "r+") as handle:
        node = handle[f"videos/{video_id}/tracks/{track_id}"]
        del node[name]
        node.create_dataset(name, data=values)
        digests = json.loads(node.attrs[ARRAY_DIGESTS])
        digests[name] = array_digest(values)
        node.attrs[ARRAY_DIGESTS] = canonical_json(digests)
        group = handle[f"videos/{video_id}"]
        group.attrs[VIDEO_DIGEST] = video_digest(group, video_id)


@pytest.mark.parametrize(
    "change, needle",
    [
        (lambda a: np.where(a == 1, 2, a).astype(np.int8), "orientation holds values other than 1, 0 and -1"),
        (lambda a: np.concatenate([a[:, :1] * 0 - 1, a[:, 1:]], axis=1).astype(np.int8), "a row partly unknown"),
        (lambda a: a.astype(np.int16), "orientation is int16"),
        (lambda a: a[:, :3].copy(), "orientation is int8"),
    ],
    ids=["value-2", "partly-unknown", "dtype", "shape"],
)
def test_check_cache_verifies_the_group_arrays(synthetic_cache: Path, tmp_path: Path, change, needle: str) -> None:
    path = tmp_path / "x.h5"
    shutil.copyfile(synthetic_cache, path)
    shutil.copyfile(synthetic_cache.with_suffix(".parquet"), path.with_suffix(".parquet"))
    with open_cache(path) as cache:
        row = next(row for row in cache.rows() if row["kind"] == "beh")
        values = cache.load_track(row["video"], row["track"]).orientation
    _rewrite(path, row["video"], row["track"], "orientation", change(values))
    report = check_cache(path)
    assert not report.ok and report.bad_videos == [row["video"]]
    assert any(needle in problem.message for problem in report.problems), report.lines()


def test_check_cache_reports_a_missing_group_array(synthetic_cache: Path, tmp_path: Path) -> None:
    path = tmp_path / "x.h5"
    shutil.copyfile(synthetic_cache, path)
    shutil.copyfile(synthetic_cache.with_suffix(".parquet"), path.with_suffix(".parquet"))
    with h5py.File(path, "r+") as handle:
        video_id = min(handle["videos"])
        track_id = min(handle[f"videos/{video_id}/tracks"])
        node = handle[f"videos/{video_id}/tracks/{track_id}"]
        del node["appearance"]
        digests = json.loads(node.attrs[ARRAY_DIGESTS])
        del digests["appearance"]
        node.attrs[ARRAY_DIGESTS] = canonical_json(digests)
        group = handle[f"videos/{video_id}"]
        group.attrs[VIDEO_DIGEST] = video_digest(group, video_id)
    report = check_cache(path)
    assert not report.ok and any("appearance" in problem.message for problem in report.problems), report.lines()


@pytest.mark.slow
def test_coverage_is_the_same_for_behaviour_pedestrians_and_bystanders(jaad_root: Path, tmp_path: Path) -> None:
    """On the bundled train and val videos every box of both kinds has its flags, so a known row says
    nothing about whether a track is a behaviour track (JAAD_all mixes the two)."""
    out = extract(jaad_root, tmp_path / "bundled.h5")
    known: dict[tuple[str, str], list[int]] = {}
    with open_cache(out) as cache:
        assert cache.appearance_groups == ("orientation", "appearance")
        for row in cache.rows(split=["train", "val"]):
            arrays = cache.load_track(row["video"], row["track"])
            counts = known.setdefault((row["kind"], row["split"]), [0, 0])
            counts[0] += int((arrays.orientation >= 0).all(axis=1).sum())
            counts[1] += row["n_frames"]
            assert np.array_equal((arrays.orientation >= 0).all(axis=1), (arrays.appearance >= 0).all(axis=1))
    for split in ("train", "val"):
        beh, ped = known[("beh", split)], known[("ped", split)]
        assert beh[0] == beh[1] > 0 and ped[0] == ped[1] > 0, known
        assert known[("people", split)][0] == 0
