"""Cache paths that are not what they should be: a directory given as the cache, a directory where the index
goes, and an output that is not X.h5 (whose index would replace another cache's) are each named as such."""

from __future__ import annotations

import shutil

import pytest

from stipgraph.cache.check import check_cache
from stipgraph.cache.merge import merge_caches
from stipgraph.cache.reader import open_cache
from stipgraph.cache.schema import index_path
from stipgraph.cache.writer import check_cache_out, write_cache
from stipgraph.errors import InputError


def test_a_directory_given_as_the_cache_is_named_a_directory(tmp_path):
    report = check_cache(tmp_path)
    assert not report.ok and len(report.problems) == 1
    assert "is a directory, not a feature cache file" in str(report.problems[0])
    assert "does not exist" not in str(report.problems[0])
    with pytest.raises(InputError, match="is a directory, not a feature cache file") as error:
        open_cache(tmp_path)
    assert error.value.path == str(tmp_path)


def test_a_missing_cache_still_says_it_does_not_exist(tmp_path):
    assert "does not exist" in str(check_cache(tmp_path / "none.h5").problems[0])


def test_an_index_path_that_is_a_directory_is_named_a_directory(tiny_cache, tmp_path):
    cache = tmp_path / tiny_cache.name
    shutil.copyfile(tiny_cache, cache)
    index_path(cache).mkdir()
    problems = [str(problem) for problem in check_cache(cache).problems]
    assert len(problems) == 1 and str(index_path(cache)) in problems[0] and "is a directory" in problems[0]
    with pytest.raises(InputError, match="index path is a directory") as error:
        open_cache(cache)
    assert error.value.path == str(index_path(cache)) and "damaged" not in str(error.value)


@pytest.mark.parametrize("name", ["base.txt", "base", "base.H5", "base.hdf5", "base.parquet"])
def test_a_cache_output_that_is_not_h5_is_refused(tmp_path, name):
    with pytest.raises(InputError, match="HDF5 file path ending in .h5"):
        check_cache_out(tmp_path / name)
    with pytest.raises(InputError, match="ending in .h5"):
        write_cache(tmp_path / name, {}, [], iter(()))
    assert list(tmp_path.iterdir()) == []
    assert check_cache_out(tmp_path / "base.h5") == tmp_path / "base.h5"


def test_a_directory_as_the_cache_output_is_refused(tmp_path):
    (tmp_path / "c.h5").mkdir()
    with pytest.raises(InputError, match="is a directory"):
        check_cache_out(tmp_path / "c.h5")


def test_merge_refuses_an_output_that_is_not_h5_before_reading_the_shards(tiny_cache, tmp_path):
    existing = tmp_path / "base.h5"
    shutil.copyfile(tiny_cache, existing)
    shutil.copyfile(index_path(tiny_cache), index_path(existing))
    with pytest.raises(InputError, match="ending in .h5") as error:
        merge_caches([tmp_path / "absent1.h5", tmp_path / "absent2.h5"], tmp_path / "base.txt")
    assert error.value.path == str(tmp_path / "base.txt")
    assert check_cache(existing).ok
