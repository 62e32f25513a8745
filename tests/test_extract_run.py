"""`run_features`: crash safety, resume, refusals, options, progress and warnings."""

from __future__ import annotations

import errno
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest

from stipgraph.cache import lock as cache_lock
from stipgraph.cache import writer as cache_writer
from stipgraph.cache.lock import lock_path
from stipgraph.cache.reader import open_cache
from stipgraph.cache.schema import index_path
from stipgraph.cache.writer import parts_dir
from stipgraph.datasets import jaad
from stipgraph.errors import InputError
from stipgraph.extract.config import FeaturesConfig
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


@pytest.fixture(scope="module")
def clean_cache(small_jaad_root, tmp_path_factory):
    """An uninterrupted extraction of `small_jaad_root` to compare resumed runs against."""
    return run_features(cfg(small_jaad_root, tmp_path_factory.mktemp("clean") / "c.h5"))


def fail_on_call(monkeypatch, number: int) -> list[str]:
    """Make the reader raise on its `number`-th video; returns the list of videos it was asked for."""
    real = jaad.read_video
    calls: list[str] = []

    def read_video(root, video_id):
        calls.append(video_id)
        if len(calls) == number:
            raise RuntimeError("simulated crash")
        return real(root, video_id)

    monkeypatch.setattr(jaad, "read_video", read_video)
    return calls


def count_calls(monkeypatch) -> list[str]:
    real = jaad.read_video
    calls: list[str] = []

    def read_video(root, video_id):
        calls.append(video_id)
        return real(root, video_id)

    monkeypatch.setattr(jaad, "read_video", read_video)
    return calls


@pytest.mark.slow
def test_interrupted_run_keeps_finished_videos_and_resumes_to_the_clean_result(
    small_jaad_root, tmp_path, clean_cache, monkeypatch
):
    out = tmp_path / "c.h5"
    fail_on_call(monkeypatch, 3)
    with pytest.raises(RuntimeError, match="simulated crash"):
        run_features(cfg(small_jaad_root, out))
    assert not out.exists() and not index_path(out).exists()
    assert not lock_path(out).exists()
    videos = jaad.list_videos(small_jaad_root)
    assert sorted(p.name for p in parts_dir(out).glob("*.h5")) == [f"{v}.h5" for v in videos[:2]]
    monkeypatch.undo()

    calls = count_calls(monkeypatch)
    assert run_features(cfg(small_jaad_root, out)) == out
    assert calls == videos[2:], "finished videos are not extracted again"
    assert not parts_dir(out).exists()
    assert h5_contents(out) == h5_contents(clean_cache)
    assert out.read_bytes() == clean_cache.read_bytes()
    assert index_path(out).read_bytes() == index_path(clean_cache).read_bytes()


def test_bad_input_halfway_leaves_no_complete_file_and_keeps_done_videos(make_jaad_root, tmp_path, jaad_root):
    root = make_jaad_root(train=["video_0198", "video_0325", "video_0342"])
    broken = jaad.annotation_path(root, "annotations", "video_0325")
    broken.write_bytes(broken.read_bytes()[:5000])
    out = tmp_path / "c.h5"
    with pytest.raises(InputError, match="malformed XML") as error:
        run_features(cfg(root, out))
    assert str(broken) in str(error.value)
    assert not out.exists() and not index_path(out).exists() and not lock_path(out).exists()
    assert [p.name for p in parts_dir(out).glob("*.h5")] == ["video_0198.h5"]
    shutil.copyfile(jaad.annotation_path(jaad_root, "annotations", "video_0325"), broken)
    run_features(cfg(root, out))
    n_tracks = sum(len(jaad.read_video(root, v).tracks) for v in jaad.list_videos(root))
    assert len(pq.read_table(index_path(out))) == n_tracks


def test_crash_during_assembly_is_resumed(small_jaad_root, tmp_path, clean_cache, monkeypatch):
    out = tmp_path / "c.h5"

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(cache_writer.pq, "write_table", crash)
    with pytest.raises(InputError, match="disk full") as error:
        run_features(cfg(small_jaad_root, out))
    assert str(out) in str(error.value)
    assert not out.exists() and not Path(f"{out}.tmp").exists() and parts_dir(out).is_dir()
    monkeypatch.undo()
    calls = count_calls(monkeypatch)
    run_features(cfg(small_jaad_root, out))
    assert calls == []
    assert not Path(f"{out}.tmp").exists() and not Path(f"{index_path(out)}.tmp").exists()
    assert out.read_bytes() == clean_cache.read_bytes()


def test_resume_with_another_configuration_is_refused(small_jaad_root, tmp_path, monkeypatch):
    out = tmp_path / "c.h5"
    fail_on_call(monkeypatch, 2)
    with pytest.raises(RuntimeError):
        run_features(cfg(small_jaad_root, out))
    monkeypatch.undo()
    parts_before = sorted(parts_dir(out).iterdir())
    with pytest.raises(InputError, match="another configuration") as error:
        run_features(cfg(small_jaad_root, out, max_objects=5))
    assert str(parts_dir(out)) in str(error.value)
    assert sorted(parts_dir(out).iterdir()) == parts_before
    assert not lock_path(out).exists()
    run_features(cfg(small_jaad_root, out, progress=True, split_type="default"))  # same content config resumes
    assert out.exists()


def test_damaged_part_is_refused_by_name(small_jaad_root, tmp_path, monkeypatch):
    out = tmp_path / "c.h5"
    fail_on_call(monkeypatch, 3)
    with pytest.raises(RuntimeError):
        run_features(cfg(small_jaad_root, out))
    monkeypatch.undo()
    damaged = sorted(parts_dir(out).glob("*.h5"))[0]
    damaged.write_bytes(b"truncated")
    with pytest.raises(InputError, match="unreadable part file") as error:
        run_features(cfg(small_jaad_root, out))
    assert str(damaged) in str(error.value) and not out.exists()
    damaged.unlink()
    run_features(cfg(small_jaad_root, out))
    assert out.exists()


@pytest.mark.parametrize("name", ["c.parquet", "folder"])
def test_output_that_cannot_be_a_cache_is_refused(small_jaad_root, tmp_path, name):
    (tmp_path / "folder").mkdir()
    with pytest.raises(InputError, match="HDF5 file path"):
        run_features(cfg(small_jaad_root, tmp_path / name))


def test_extraction_locked_by_a_live_process_is_refused(small_jaad_root, tmp_path):
    out = tmp_path / "c.h5"
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock_path(out).write_text(json.dumps({"host": socket.gethostname(), "pid": sleeper.pid}))
        with pytest.raises(InputError, match="another extraction") as error:
            run_features(cfg(small_jaad_root, out))
        assert str(lock_path(out)) in str(error.value)
        assert not parts_dir(out).exists() and not out.exists()
    finally:
        sleeper.kill()
        sleeper.wait()
    lock_path(out).write_text(json.dumps({"host": socket.gethostname(), "pid": sleeper.pid}))  # now stale
    run_features(cfg(small_jaad_root, out, videos=["video_0198"]))
    assert out.exists() and not lock_path(out).exists()


def test_rerun_over_a_complete_cache_gives_the_same_bytes(small_jaad_root, tmp_path):
    out = tmp_path / "c.h5"
    options = {"videos": ["video_0198", "video_0073"]}
    run_features(cfg(small_jaad_root, out, **options))
    first = out.read_bytes()
    run_features(cfg(small_jaad_root, out, **options))
    assert out.read_bytes() == first


def test_videos_option_restricts_and_checks(small_jaad_root, tmp_path):
    out = run_features(cfg(small_jaad_root, tmp_path / "c.h5", videos=["video_0198", "video_0073", "video_0198"]))
    rows = pq.read_table(index_path(out)).to_pylist()
    assert sorted({r["video"] for r in rows}) == ["video_0073", "video_0198"]
    with h5py.File(out, "r") as cache:
        assert json.loads(cache.attrs["config_json"])["videos"] == ["video_0073", "video_0198"]
    with pytest.raises(InputError, match="video_0999"):
        run_features(cfg(small_jaad_root, tmp_path / "d.h5", videos=["video_0999"]))


def test_max_objects_caps_the_objects_of_every_box(small_jaad_root, tmp_path):
    out = run_features(cfg(small_jaad_root, tmp_path / "c.h5", max_objects=2, videos=["video_0012", "video_0157"]))
    with h5py.File(out, "r") as cache:
        counts = [
            np.diff(track["object_offsets"][()]).max(initial=0)
            for video in cache["videos"].values()
            for track in video["tracks"].values()
        ]
        assert max(counts) == 2
        assert json.loads(cache.attrs["config_json"])["max_objects"] == 2


@pytest.mark.parametrize(
    "options, message",
    [
        ({"mode": "visual", "segmenter": "stip"}, "segmenter 'stip'"),
        ({"mode": "pixels"}, "unknown mode"),
        ({"dataset": "nuscenes"}, "unknown dataset"),
        ({"max_objects": -1}, "max_objects"),
        ({"split_type": "nonsense"}, "split type"),
    ],
)
def test_bad_options_are_input_errors(small_jaad_root, tmp_path, options, message):
    config = cfg(small_jaad_root, tmp_path / "c.h5")
    for name, value in options.items():
        setattr(config, name, value)
    with pytest.raises(InputError, match=message):
        run_features(config)
    assert not (tmp_path / "c.h5").exists()


def test_progress_bar_on_stderr_only_when_asked(small_jaad_root, tmp_path, capsys):
    run_features(cfg(small_jaad_root, tmp_path / "a.h5", videos=["video_0198"], progress=True))
    captured = capsys.readouterr()
    assert captured.out == "" and "features jaad" in captured.err
    run_features(cfg(small_jaad_root, tmp_path / "b.h5", videos=["video_0198"]))
    assert capsys.readouterr() == ("", "")


def test_clipped_boxes_are_reported_in_one_warning_line(make_jaad_root, tmp_path, capsys):
    root = make_jaad_root(train=["video_0198"])
    path = jaad.annotation_path(root, "annotations", "video_0198")
    text = path.read_text()
    path.write_text(text.replace('xbr="1468.0"', 'xbr="5000.0"', 1).replace('xbr="1452.0"', 'xbr="4000.0"', 1))
    run_features(cfg(root, tmp_path / "c.h5"))
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["warning: 2 boxes extended past the image and were clipped to it"]


def _no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_output_under_a_file_is_one_input_error(small_jaad_root, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("in the way")
    for out in (blocker / "c.h5", blocker / "deeper" / "c.h5"):
        with pytest.raises(InputError) as error:
            run_features(cfg(small_jaad_root, out, videos=["video_0198"]))
        assert str(blocker) in str(error.value) and "\n" not in str(error.value)
    assert sorted(tmp_path.iterdir()) == [blocker] and blocker.read_text() == "in the way"


def test_cli_reports_an_unwritable_output_in_one_line(small_jaad_root, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    command = [sys.executable, "-m", "stipgraph.cli", "features", "--dataset", "jaad", "--root", str(small_jaad_root),
               "--out", str(blocker / "c.h5"), "--no-progress"]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.count("\n") == 1 and str(blocker) in result.stderr


def permissions_enforced(folder: Path) -> bool:
    """False where a read-only folder can still be written to (root, CAP_DAC_OVERRIDE)."""
    probe = folder / "probe"
    probe.mkdir()
    probe.chmod(0o555)
    try:
        (probe / "file").touch()
    except PermissionError:
        return True
    finally:
        probe.chmod(0o755)
        shutil.rmtree(probe)
    return False


def test_read_only_folder_is_one_input_error_and_keeps_the_cache(small_jaad_root, tmp_path):
    if not permissions_enforced(tmp_path):
        pytest.skip("this user ignores file permissions (root); the test under a file covers it")
    folder = tmp_path / "ro"
    out = run_features(cfg(small_jaad_root, folder / "c.h5", videos=["video_0198"]))
    before = out.read_bytes(), index_path(out).read_bytes()
    folder.chmod(0o555)
    try:
        with pytest.raises(InputError, match="cannot write the feature cache") as error:
            run_features(cfg(small_jaad_root, out, videos=["video_0198"]))
        assert str(folder) in str(error.value)
    finally:
        folder.chmod(0o755)
    assert (out.read_bytes(), index_path(out).read_bytes()) == before
    assert sorted(p.name for p in folder.iterdir()) == ["c.h5", "c.parquet"]


def test_full_disk_while_writing_a_part_keeps_finished_parts_and_the_old_cache(
    small_jaad_root, tmp_path, clean_cache, monkeypatch
):
    out = tmp_path / "c.h5"
    shutil.copyfile(clean_cache, out)
    shutil.copyfile(index_path(clean_cache), index_path(out))
    videos = jaad.list_videos(small_jaad_root)
    real = cache_writer._write_array

    def write_array(group, name, values, dtype):
        if group.name.startswith(f"/videos/{videos[2]}"):
            _no_space()
        return real(group, name, values, dtype)

    monkeypatch.setattr(cache_writer, "_write_array", write_array)
    with pytest.raises(InputError, match="No space left on device") as error:
        run_features(cfg(small_jaad_root, out))
    assert str(cache_writer.part_path(parts_dir(out), videos[2])) in str(error.value)
    assert out.read_bytes() == clean_cache.read_bytes()  # the complete cache is untouched
    assert index_path(out).read_bytes() == index_path(clean_cache).read_bytes()
    assert sorted(p.name for p in parts_dir(out).iterdir()) == ["manifest.json", *(f"{v}.h5" for v in videos[:2])]
    assert not lock_path(out).exists()
    monkeypatch.undo()
    calls = count_calls(monkeypatch)
    run_features(cfg(small_jaad_root, out))
    assert calls == videos[2:] and out.read_bytes() == clean_cache.read_bytes()


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_real_full_disk_at_assembly_keeps_the_old_cache_and_every_part(
    small_jaad_root, tmp_path, clean_cache, monkeypatch
):
    """`X.h5.tmp` is made a link to /dev/full, where every write fails with ENOSPC."""
    out = tmp_path / "c.h5"
    old = run_features(cfg(small_jaad_root, out, videos=["video_0198"]))
    before = old.read_bytes(), index_path(old).read_bytes()
    Path(f"{out}.tmp").symlink_to("/dev/full")
    with pytest.raises(InputError, match="No space left on device") as error:
        run_features(cfg(small_jaad_root, out, overwrite=True))
    assert str(out) in str(error.value) and "\n" not in str(error.value)
    assert (out.read_bytes(), index_path(out).read_bytes()) == before
    with open_cache(out) as cache:
        assert cache.videos() == ["video_0198"]
    assert not os.path.lexists(f"{out}.tmp") and Path("/dev/full").exists()
    assert len(list(parts_dir(out).glob("*.h5"))) == len(jaad.list_videos(small_jaad_root))
    calls = count_calls(monkeypatch)
    run_features(cfg(small_jaad_root, out, overwrite=True))
    assert calls == [] and out.read_bytes() == clean_cache.read_bytes()


def test_full_disk_for_the_lock_or_the_manifest_is_one_input_error(small_jaad_root, tmp_path, monkeypatch):
    out = tmp_path / "c.h5"
    monkeypatch.setattr(cache_writer, "write_bytes_atomic", _no_space)
    with pytest.raises(InputError, match="No space left on device") as error:
        run_features(cfg(small_jaad_root, out))
    assert str(parts_dir(out)) in str(error.value) and not lock_path(out).exists()
    monkeypatch.undo()
    monkeypatch.setattr(cache_lock.os, "open", _no_space)
    with pytest.raises(InputError, match="No space left on device") as error:
        run_features(cfg(small_jaad_root, out))
    assert str(lock_path(out)) in str(error.value)


def test_a_finished_cache_of_another_configuration_is_kept_unless_overwrite(small_jaad_root, tmp_path, capsys):
    out = tmp_path / "c.h5"
    run_features(cfg(small_jaad_root, out))
    before = (out.read_bytes(), index_path(out).read_bytes())
    with pytest.raises(InputError, match=r"c\.h5: holds a finished cache of another configuration \(dataset jaad, "
                                         r"mode geometry, encoder geometry-v1, videos 9, root .*\); pass "
                                         r"--overwrite to replace it"):
        run_features(cfg(small_jaad_root, out, max_objects=4))
    assert (out.read_bytes(), index_path(out).read_bytes()) == before
    assert not parts_dir(out).exists()
    run_features(cfg(small_jaad_root, out))  # the same configuration: extracted again, as before
    assert (out.read_bytes(), index_path(out).read_bytes()) == before
    run_features(cfg(small_jaad_root, out, max_objects=4, overwrite=True))
    with h5py.File(out, "r") as cache:
        assert json.loads(cache.attrs["config_json"])["max_objects"] == 4


def test_features_overwrite_from_the_command_line(small_jaad_root, tmp_path):
    out = tmp_path / "c.h5"
    command = [sys.executable, "-m", "stipgraph", "features", "--dataset", "jaad", "--root", str(small_jaad_root),
               "--out", str(out), "--no-progress"]
    subprocess.run(command, check=True, capture_output=True)
    refused = subprocess.run([*command, "--max-objects", "3"], capture_output=True, text=True, check=False)
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1
    assert "another configuration" in refused.stderr and "--overwrite" in refused.stderr
    replaced = subprocess.run([*command, "--max-objects", "3", "--overwrite"], capture_output=True, text=True,
                              check=False)
    assert replaced.returncode == 0, replaced.stderr


def test_visual_mode_without_clips_says_so_before_loading_weights(small_jaad_root, tmp_path, monkeypatch):
    from stipgraph.extract import visual

    def no_weights(*args, **kwargs):
        raise AssertionError("the encoder weights were asked for")

    monkeypatch.setattr(visual, "feature_mode", no_weights)
    with pytest.raises(InputError, match=r"--mode visual decodes the videos, and none of the 9 clips is here "
                                         r"\(e\.g\. .*video_\d+\.mp4\); use --mode geometry .* stipgraph synth"):
        run_features(cfg(small_jaad_root, tmp_path / "v.h5", mode="visual"))
    assert not list(tmp_path.iterdir())
