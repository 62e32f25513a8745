"""End-to-end tests of the command line: help texts, bad input, and a short train/eval run."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from stipgraph.cli import main

TWO_VIDEOS = {"train": "video_0157", "val": "video_0273"}
FOLDERS = {
    "annotations": "{}.xml",
    "annotations_attributes": "{}_attributes.xml",
    "annotations_traffic": "{}_traffic.xml",
    "annotations_vehicle": "{}_vehicle.xml",
}


@pytest.fixture
def two_video_root(tmp_path: Path, jaad_root: Path) -> Path:
    """A writable JAAD root with one train and one val video copied from the real data."""
    root = tmp_path / "jaad"
    (root / "split_ids" / "default").mkdir(parents=True)
    for split, video in TWO_VIDEOS.items():
        for folder, pattern in FOLDERS.items():
            (root / folder).mkdir(exist_ok=True)
            shutil.copy(jaad_root / folder / pattern.format(video), root / folder)
        (root / "split_ids" / "default" / f"{split}.txt").write_text(video + "\n")
    return root


def invoke(*args: str):
    return CliRunner().invoke(main, [str(a) for a in args])


def assert_clean_failure(result, *needles: str) -> None:
    """Exit code 2, exactly one line on stderr naming what is wrong, no traceback."""
    assert result.exit_code == 2, result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in lines[0], lines[0]


@pytest.mark.parametrize(
    "command",
    [[], ["features"], ["train"], ["eval"], ["demo"], ["synth"], ["pretrain"], ["check-cache"], ["merge-cache"]],
)
def test_every_command_has_help(command):
    result = invoke(*command, "--help")
    assert result.exit_code == 0
    assert "Usage:" in result.output


def features(root: Path, out: Path):
    return invoke("features", "--dataset", "jaad", "--root", root, "--out", out, "--no-progress")


def test_missing_root(tmp_path):
    result = features(tmp_path / "nowhere", tmp_path / "c.h5")
    assert_clean_failure(result, "nowhere", "does not exist")
    assert not (tmp_path / "c.h5").exists()


def test_malformed_xml(two_video_root, tmp_path):
    path = two_video_root / "annotations" / "video_0273.xml"
    path.write_text(path.read_text().replace("<track", "<track <", 1))
    result = features(two_video_root, tmp_path / "c.h5")
    assert_clean_failure(result, "video_0273.xml", "malformed XML")
    assert not (tmp_path / "c.h5").exists()


def test_truncated_xml(two_video_root, tmp_path):
    path = two_video_root / "annotations" / "video_0157.xml"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    result = features(two_video_root, tmp_path / "c.h5")
    assert_clean_failure(result, "video_0157.xml")
    assert not (tmp_path / "c.h5").exists()


def test_missing_annotation_file(two_video_root, tmp_path):
    (two_video_root / "annotations_vehicle" / "video_0157_vehicle.xml").unlink()
    result = features(two_video_root, tmp_path / "c.h5")
    assert_clean_failure(result, "video_0157_vehicle.xml", "missing")


def test_split_file_naming_missing_video(two_video_root, tmp_path):
    (two_video_root / "split_ids" / "default" / "test.txt").write_text("video_0999\n")
    result = features(two_video_root, tmp_path / "c.h5")
    assert_clean_failure(result, "test.txt", "video_0999")


def test_missing_and_foreign_cache(tmp_path):
    result = invoke("train", "--cache", tmp_path / "none.h5", "--out", tmp_path / "run")
    assert_clean_failure(result, "none.h5")
    foreign = tmp_path / "foreign.h5"
    foreign.write_bytes(b"this is not an HDF5 file")
    (tmp_path / "foreign.parquet").write_bytes(b"nor is this parquet")
    result = invoke("train", "--cache", foreign, "--out", tmp_path / "run")
    assert_clean_failure(result, "foreign.h5")


@pytest.mark.slow
def test_features_train_eval_round_trip(two_video_root, tmp_path):
    cache = tmp_path / "c.h5"
    assert features(two_video_root, cache).exit_code == 0
    assert cache.exists() and cache.with_suffix(".parquet").exists()
    run = tmp_path / "run"
    result = invoke("train", "--cache", cache, "--out", run, "--epochs", "2", "--stride", "15")
    assert result.exit_code == 0, result.output
    out = tmp_path / "val.json"
    result = invoke("eval", "--cache", cache, "--checkpoint", run, "--split", "val", "--json", out)
    assert result.exit_code == 0, result.output
    metrics = json.loads(out.read_text())
    for key in ("protocol", "split", "horizon", "samples", "accuracy_mean", "accuracy_last", "auc",
                "auc_benchmark", "f1", "precision", "recall", "ece", "onset"):
        assert key in metrics
    assert "accuracy_mean" in result.output

    longer = invoke("eval", "--cache", cache, "--checkpoint", run, "--horizon", "90")
    assert_clean_failure(longer, "horizon")

    other = tmp_path / "other.h5"
    assert invoke("features", "--dataset", "jaad", "--root", two_video_root, "--out", other,
                  "--max-objects", "3", "--no-progress").exit_code == 0
    mismatch = invoke("eval", "--cache", other, "--checkpoint", run)
    assert_clean_failure(mismatch)


@pytest.mark.parametrize("dataset", ["stip", "pie"])
@pytest.mark.slow
def test_sample_features_are_synthetic_and_say_so_first(tmp_path, dataset):
    out = tmp_path / "out" / f"{dataset}.h5"
    result = invoke("features", "--dataset", dataset, "--sample", "--out", out, "--no-progress")
    assert result.exit_code == 0, result.output
    first = result.output.splitlines()[0]
    assert "SYNTHETIC" in first and "ROOT=" in first and "--root" in first
    assert out.exists() and out.with_suffix(".parquet").exists()
    assert (tmp_path / "out" / f"synthetic_{dataset}" / "synthetic_report.json").exists()


@pytest.mark.slow
def test_sample_jaad_features_read_the_bundled_annotations(jaad_root, tmp_path):
    """`--sample` reads the 206 bundled videos; one shard of them keeps the test short."""
    out = tmp_path / "jaad.h5"
    result = invoke("features", "--dataset", "jaad", "--sample", "--shard", "3/20", "--out", out, "--no-progress")
    assert result.exit_code == 0, result.output
    assert "bundled" in result.output.splitlines()[0]
    from stipgraph.cache.reader import open_cache
    from stipgraph.datasets.jaad import list_videos
    from stipgraph.extract.config import shard_videos

    bundled = list_videos(jaad_root)
    assert len(bundled) == 206
    with open_cache(out) as cache:
        assert sorted(cache.videos()) == shard_videos(bundled, (3, 20))


def test_root_or_sample_and_a_root_of_another_dataset(two_video_root, tmp_path):
    assert_clean_failure(invoke("features", "--dataset", "jaad", "--out", tmp_path / "x.h5"), "--root", "--sample")
    assert_clean_failure(invoke("features", "--dataset", "jaad", "--root", two_video_root, "--sample",
                                "--out", tmp_path / "x.h5"), "not both")
    for dataset in ("stip", "pie"):
        assert_clean_failure(invoke("features", "--dataset", dataset, "--root", two_video_root,
                                    "--out", tmp_path / "x.h5"), f"not a {dataset} root", str(two_video_root))
