"""Output paths checked before any work (a directory for a file, a file in the way of a folder, an unwritable
folder, an input or a run's own file of the command), and atomic writes whose errors name the path given, never their temporary `.tmp` file."""

from __future__ import annotations

import errno
import os

import pytest

from stipgraph.errors import InputError
from stipgraph.io import (
    atomic_path,
    check_not_overwriting,
    check_output_file,
    check_output_folder,
    temporary_path,
    write_atomic,
    write_json_atomic,
)


def test_a_writable_file_path_passes_and_nothing_is_made(tmp_path):
    target = tmp_path / "new" / "deeper" / "m.json"
    assert check_output_file(target) == target
    assert not (tmp_path / "new").exists()
    (tmp_path / "old.json").write_text("{}")
    assert check_output_file(tmp_path / "old.json") == tmp_path / "old.json"


def test_a_directory_where_a_file_goes_is_refused_naming_it(tmp_path):
    with pytest.raises(InputError, match="is a directory, not a file") as error:
        check_output_file(tmp_path)
    assert error.value.path == str(tmp_path)


@pytest.mark.parametrize("below", ["m.json", "sub/m.json"])
def test_a_file_in_the_way_of_the_folder_is_refused_as_not_a_directory(tmp_path, below):
    (tmp_path / "afile").write_text("x")
    target = tmp_path / "afile" / below
    for check in (check_output_file, check_output_folder):
        with pytest.raises(InputError, match="is a file, not a directory") as error:
            check(target)
        assert error.value.path == str(target) and str(tmp_path / "afile") in str(error.value)
    assert (tmp_path / "afile").read_text() == "x"


def test_a_file_where_a_folder_goes_is_refused(tmp_path):
    (tmp_path / "run").write_text("x")
    with pytest.raises(InputError, match="is a file, not a directory") as error:
        check_output_folder(tmp_path / "run")
    assert error.value.path == str(tmp_path / "run")
    assert check_output_folder(tmp_path / "new_run") == tmp_path / "new_run"
    assert check_output_folder(tmp_path) == tmp_path


def test_an_unwritable_folder_is_refused(tmp_path, monkeypatch):
    """`os.access` says no, as it does for a user without write permission (tests may run as root)."""
    monkeypatch.setattr(os, "access", lambda path, mode: False)
    with pytest.raises(InputError, match="not writable") as error:
        check_output_file(tmp_path / "m.json")
    assert error.value.path == str(tmp_path / "m.json")
    with pytest.raises(InputError, match="not writable"):
        check_output_folder(tmp_path)


def test_write_json_atomic_to_a_directory_names_it_and_leaves_no_temporary(tmp_path):
    (tmp_path / "emptydir").mkdir()
    with pytest.raises(InputError, match="is a directory") as error:
        write_json_atomic(tmp_path / "emptydir", {"a": 1})
    assert ".tmp" not in str(error.value) and error.value.path == str(tmp_path / "emptydir")
    assert not temporary_path(tmp_path / "emptydir").exists() and list((tmp_path / "emptydir").iterdir()) == []


def test_write_json_atomic_below_a_file_says_it_is_not_a_directory(tmp_path):
    (tmp_path / "afile").write_text("kept")
    with pytest.raises(InputError, match="afile is a file, not a directory"):
        write_json_atomic(tmp_path / "afile" / "m.json", {"a": 1})
    assert (tmp_path / "afile").read_text() == "kept"


def test_a_failed_rename_names_the_target_not_the_temporary(tmp_path):
    """A directory appears at the target while the bytes are written: the error names the target alone."""
    target = tmp_path / "m.json"
    with pytest.raises(IsADirectoryError) as error:
        with atomic_path(target) as temporary:
            temporary.write_text("{}")
            target.mkdir()
    assert error.value.filename == str(target) and ".tmp" not in str(error.value)
    assert not temporary_path(target).exists()


def test_a_writer_error_on_the_temporary_names_the_target(tmp_path):
    target = tmp_path / "m.npz"
    target.write_bytes(b"earlier")

    def full_disk(handle):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), handle.name)

    with pytest.raises(OSError) as error:
        write_atomic(target, full_disk)
    assert error.value.filename == str(target) and ".tmp" not in str(error.value)
    assert target.read_bytes() == b"earlier" and not temporary_path(target).exists()


def test_a_library_message_holding_the_temporary_name_names_the_target(tmp_path):
    """h5py puts the file name inside its message, with no `filename`."""
    target = tmp_path / "part.h5"
    with pytest.raises(OSError) as error:
        with atomic_path(target) as temporary:
            raise OSError(f"Unable to synchronously create file (name = '{temporary}')")
    assert str(target) in str(error.value) and ".tmp" not in str(error.value)


def test_an_output_that_is_an_input_is_refused_through_links_and_dots(tmp_path):
    source = tmp_path / "a.json"
    source.write_text("{}")
    (tmp_path / "sub").mkdir()
    (tmp_path / "link.json").symlink_to(source)
    os.link(source, tmp_path / "hard.json")
    for alias in (source, tmp_path / "sub" / ".." / "a.json", tmp_path / "link.json", tmp_path / "hard.json"):
        with pytest.raises(InputError, match="is an input of this command"):
            check_not_overwriting(alias, inputs=[None, source])
    assert check_not_overwriting(tmp_path / "b.json", inputs=[source, None]) == tmp_path / "b.json"
    with pytest.raises(InputError, match=r"b.json: is a file of a run"):
        check_not_overwriting(tmp_path / "b.json", kept=[tmp_path / "b.json"])  # refused before it exists
    assert source.read_text() == "{}"

