"""A disk that fills up during `stipgraph features`: one line on stderr, exit code 2, nothing on stdout, never
a crash (HDF5's own driver made it 18-20 h5py tracebacks and a segmentation fault); the parts finished
before are kept, and the rerun, once there is room, resumes to the same bytes as a run that never failed.
Everywhere with an injected ENOSPC (`support/full_disk.py`), and on a real tmpfs a few hundred kB large
where the machine lets the test mount one (root; skipped cleanly elsewhere)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from stipgraph.cache.schema import index_path
from stipgraph.cache.writer import parts_dir
from stipgraph.extract.config import FeaturesConfig
from stipgraph.extract.run import run_features

SCRIPT = Path(__file__).resolve().parent / "support" / "full_disk.py"


@pytest.fixture(scope="module")
def three_videos(make_jaad_root):
    return make_jaad_root(train=["video_0012", "video_0157"], val=["video_0073"])


@pytest.fixture(scope="module")
def clean_cache(three_videos, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "c.h5"
    return run_features(FeaturesConfig(dataset="jaad", root=three_videos, out=out, progress=False))


def features(command: list[str], root: Path, out: Path) -> subprocess.CompletedProcess:
    arguments = ["features", "--dataset", "jaad", "--root", str(root), "--out", str(out), "--no-progress"]
    return subprocess.run(command + arguments, cwd=out.parent, capture_output=True, text=True, timeout=120,
                          check=False)


def assert_one_line_full_disk(result: subprocess.CompletedProcess) -> None:
    assert result.returncode == 2, result.stderr[-2000:]
    assert result.stdout == ""
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr[-2000:]
    assert "No space left on device" in lines[0] and ".tmp" not in lines[0]


@pytest.mark.parametrize("share", [pytest.param(0.0, marks=pytest.mark.slow), pytest.param(0.4, marks=pytest.mark.slow), 1.5])
def test_injected_full_disk_is_one_line_and_the_rerun_resumes(three_videos, clean_cache, tmp_path, share):
    """share of the clean cache's size that fits: none, during the parts, while the parts are joined."""
    out = tmp_path / "c.h5"
    budget = int(share * clean_cache.stat().st_size)
    assert_one_line_full_disk(features([sys.executable, str(SCRIPT), str(budget)], three_videos, out))
    assert not out.exists() and not list(tmp_path.rglob("*.tmp"))
    kept = sorted(path.name for path in parts_dir(out).glob("*.h5"))
    rerun = features([sys.executable, "-m", "stipgraph"], three_videos, out)
    assert rerun.returncode == 0, rerun.stderr
    assert out.read_bytes() == clean_cache.read_bytes()
    assert index_path(out).read_bytes() == index_path(clean_cache).read_bytes()
    if share > 1:
        assert len(kept) == 3  # every part was finished before the join ran out of room


@pytest.fixture()
def tmpfs(tmp_path):
    """A 300 kB tmpfs at tmp_path/disk, unmounted after the test; skipped where mounting is refused."""
    mount, target = shutil.which("mount"), tmp_path / "disk"
    target.mkdir()
    if mount is None or os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root and mount(8)")
    done = subprocess.run([mount, "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(target)], capture_output=True,
                          check=False)
    if done.returncode != 0:
        pytest.skip(f"this machine refuses to mount a tmpfs: {done.stderr.decode().strip()}")
    try:
        yield target
    finally:
        subprocess.run(["umount", str(target)], check=True)


def test_a_real_full_disk_is_one_line_and_exit_2(small_jaad_root, tmpfs):
    out = tmpfs / "c.h5"
    assert_one_line_full_disk(features([sys.executable, "-m", "stipgraph"], small_jaad_root, out))
    assert not out.exists() and not list(tmpfs.rglob("*.tmp"))
    assert list(parts_dir(out).glob("*.h5"))  # the videos that fitted are kept for the rerun
