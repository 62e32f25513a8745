"""The command line's outputs and usage: an output path that cannot be written is one line before any work
(naming the path given, never a `.tmp` file), a cache path that is not X.h5 never replaces another cache's
index, and a usage error is one line `error: ...` with exit code 2 while --help stays as it is."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner, Result

from stipgraph.cache.check import check_cache
from stipgraph.cache.schema import index_path
from stipgraph.cli import main
from stipgraph.extract.config import FeaturesConfig
from stipgraph.extract.run import run_features


def invoke(*args: object) -> Result:
    return CliRunner().invoke(main, [str(a) for a in args])


def one_line_failure(result: Result, *needles: str) -> str:
    """Exit code 2 and exactly one stderr line `error: ...` holding every needle; no traceback, no `.tmp`."""
    assert result.exit_code == 2, (result.output, result.exception)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ") and "Traceback" not in result.output and ".tmp" not in lines[0]
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def blocked(tmp_path: Path) -> dict[str, Path]:
    """An empty folder (where a file is expected) and a regular file (where a folder is expected)."""
    (tmp_path / "emptydir").mkdir()
    (tmp_path / "afile").write_text("kept\n")
    return {"dir": tmp_path / "emptydir", "file": tmp_path / "afile"}


def copied_cache(source: Path, folder: Path, name: str = "base.h5") -> Path:
    """A copy of the cache `source` (+ its index) at `folder/name`."""
    target = folder / name
    shutil.copyfile(source, target)
    shutil.copyfile(index_path(source), index_path(target))
    return target


def test_cv_json_that_is_a_directory_is_refused_before_any_fold_runs(tiny_cache, blocked):
    result = invoke("cv", "--cache", tiny_cache, "--json", blocked["dir"], "--folds", 2, "--epochs", 1,
                    "--no-progress")
    one_line_failure(result, str(blocked["dir"]), "is a directory")
    assert not Path(f"{blocked['dir']}.folds").exists() and list(blocked["dir"].iterdir()) == []


@pytest.mark.parametrize("command", [
    ["eval", "--cache", "{cache}", "--checkpoint", "{nowhere}", "--json", "{target}"],
    ["export", "--checkpoint", "{nowhere}", "--format", "onnx", "--out", "{target}"],
    ["compare", "{nowhere}/a.json", "{nowhere}/b.json", "--json", "{target}"],
    ["ensemble", "--cache", "{cache}", "--checkpoint", "{nowhere}", "--checkpoint", "{nowhere}", "--json", "{target}"],
    ["predict", "--checkpoint", "{nowhere}", "--out", "{target}", "--annotations", "{nowhere}/a.xml"],
])
def test_an_output_file_that_is_a_directory_is_refused_first(tiny_cache, blocked, tmp_path, command):
    """The checkpoint does not exist: only a check of the output before anything else names the output."""
    fill = {"cache": tiny_cache, "nowhere": tmp_path / "nowhere", "target": blocked["dir"]}
    one_line_failure(invoke(*(part.format(**fill) for part in command)), str(blocked["dir"]), "is a directory")


@pytest.mark.parametrize("command", [
    ["cv", "--cache", "{cache}", "--json", "{target}/m.json", "--folds", "2", "--epochs", "1"],
    ["eval", "--cache", "{cache}", "--checkpoint", "{nowhere}", "--json", "{target}/m.json"],
    ["ensemble", "--cache", "{cache}", "--checkpoint", "{nowhere}", "--checkpoint", "{nowhere}",
     "--json", "{target}/m.json"],
    ["predict", "--checkpoint", "{nowhere}", "--out", "{target}/v.mp4", "--annotations", "{nowhere}/a.xml"],
    ["export", "--checkpoint", "{nowhere}", "--format", "onnx", "--out", "{target}/m.onnx"],
    ["demo", "--out", "{target}/demo", "--epochs", "1"],
    ["train", "--cache", "{cache}", "--out", "{target}/run", "--epochs", "1"],
    ["features", "--dataset", "jaad", "--sample", "--out", "{target}/c.h5", "--no-progress"],
])
def test_an_output_below_a_file_is_refused_as_not_a_directory(tiny_cache, blocked, tmp_path, command):
    fill = {"cache": tiny_cache, "nowhere": tmp_path / "nowhere", "target": blocked["file"]}
    args = [part.format(**fill) for part in command]
    given = next(arg for arg in args if arg.startswith(str(blocked["file"])))
    one_line_failure(invoke(*args), given, f"{blocked['file']} is a file, not a directory")
    assert blocked["file"].read_text() == "kept\n"


def test_a_run_folder_that_is_a_file_is_refused(tiny_cache, blocked):
    one_line_failure(invoke("train", "--cache", tiny_cache, "--out", blocked["file"], "--epochs", 1),
                     str(blocked["file"]), "is a file, not a directory")
    one_line_failure(invoke("demo", "--out", blocked["file"]), str(blocked["file"]), "is a file, not a directory")
    assert blocked["file"].read_text() == "kept\n"


@pytest.fixture(scope="module")
def other_root(make_jaad_root) -> Path:
    """Three real JAAD videos, fewer than `tiny_cache` holds: their index differs from its index."""
    return make_jaad_root(train=["video_0012", "video_0157"], val=["video_0073"])


def test_features_out_without_h5_never_replaces_the_index_of_an_existing_cache(tiny_cache, other_root, tmp_path):
    existing = copied_cache(tiny_cache, tmp_path)
    before = index_path(existing).read_bytes()
    for name in ("base.txt", "base", "base.H5"):
        result = invoke("features", "--dataset", "jaad", "--root", other_root, "--out", tmp_path / name,
                        "--no-progress")
        one_line_failure(result, str(tmp_path / name), "ending in .h5", "base.parquet")
        assert not (tmp_path / name).exists() and not Path(f"{tmp_path / name}.parts").exists()
    assert index_path(existing).read_bytes() == before and check_cache(existing).ok


def test_merge_cache_out_without_h5_never_replaces_the_index_of_an_existing_cache(tiny_cache, other_root, tmp_path):
    shards = [run_features(FeaturesConfig(dataset="jaad", root=other_root, out=tmp_path / f"s{i}.h5", shard=(i, 2),
                                          progress=False)) for i in (1, 2)]
    existing = copied_cache(tiny_cache, tmp_path)
    before = index_path(existing).read_bytes()
    result = invoke("merge-cache", "--out", tmp_path / "base.txt", *shards)
    one_line_failure(result, str(tmp_path / "base.txt"), "ending in .h5")
    assert not (tmp_path / "base.txt").exists()
    assert index_path(existing).read_bytes() == before and check_cache(existing).ok
    assert invoke("merge-cache", "--out", tmp_path / "merged.h5", *shards).exit_code == 0
    assert check_cache(tmp_path / "merged.h5").ok and check_cache(existing).ok


@pytest.mark.parametrize("args, needles", [
    (["cv", "--cache", "c.h5", "--json", "m.json", "--folds", "1"], ["'--folds'", "1 is not in the range"]),
    (["check-cache"], ["Missing argument 'CACHE'"]),
    (["eval", "--cache", "c.h5", "--checkpoint", "r", "--bogus"], ["--bogus", "eval --help"]),
    (["train", "--out", "r"], ["Missing option '--cache'"]),
    (["features", "--dataset", "nope", "--out", "c.h5"], ["'--dataset'", "nope"]),
    (["no-such-command"], ["no-such-command"]),
    (["--bogus", "features"], ["--bogus"]),
])
def test_usage_errors_are_one_line_naming_the_option(args, needles):
    one_line_failure(invoke(*args), *needles)


def test_help_is_still_the_full_help():
    for args in (["--help"], ["cv", "--help"], ["check-cache", "-h"]):
        result = invoke(*args)
        assert result.exit_code == 0 and result.output.startswith("Usage: ") and "Options:" in result.output
    bare = invoke()
    assert "Usage: " in bare.output and "Commands:" in bare.output and "error:" not in bare.output
