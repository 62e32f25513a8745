"""`stipgraph features` killed with SIGKILL midway, then rerun: the stale lock is taken over and the
result is byte-identical to an uninterrupted run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from stipgraph.cache.check import check_cache
from stipgraph.cache.lock import lock_path
from stipgraph.cache.schema import index_path
from stipgraph.cache.writer import parts_dir
from stipgraph.datasets import jaad
from stipgraph.extract.config import FeaturesConfig
from stipgraph.extract.run import SLOW_VIDEO_ENV, run_features

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")


def cfg(root, out) -> FeaturesConfig:
    return FeaturesConfig(dataset="jaad", root=root, out=out, progress=False)


@pytest.fixture(scope="module")
def clean_cache(small_jaad_root, tmp_path_factory):
    return run_features(cfg(small_jaad_root, tmp_path_factory.mktemp("clean") / "c.h5"))


def start_features(root: Path, out: Path, seconds_per_video: float) -> subprocess.Popen:
    """`python -m stipgraph.cli features ...` in a child process, slowed down by the test hook."""
    command = [sys.executable, "-m", "stipgraph.cli", "features", "--dataset", "jaad", "--root", str(root),
               "--out", str(out), "--no-progress"]  # fmt: skip
    env = dict(os.environ, **{SLOW_VIDEO_ENV: str(seconds_per_video)})
    return subprocess.Popen(command, env=env, cwd=out.parent, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def finished_parts(out: Path) -> list[str]:
    folder = parts_dir(out)
    return sorted(p.name for p in folder.glob("*.h5")) if folder.is_dir() else []


def kill_after_parts(process: subprocess.Popen, out: Path, count: int, timeout: float = 120.0) -> list[str]:
    """SIGKILL `process` once `count` parts are finished; returns the parts finished at that moment."""
    deadline = time.monotonic() + timeout
    while len(finished_parts(out)) < count:
        if process.poll() is not None:
            stdout, stderr = process.communicate()
            pytest.fail(f"extraction ended (rc {process.returncode}) before it could be killed: {stderr.decode()}")
        if time.monotonic() > deadline:
            process.kill()
            process.wait()
            pytest.fail(f"no {count} finished parts within {timeout} s")
        time.sleep(0.01)
    process.send_signal(signal.SIGKILL)
    process.wait()  # reaped, so its pid is dead and its lock stale
    process.stdout.close()
    process.stderr.close()
    return finished_parts(out)


@pytest.mark.parametrize("killed_after", [1, 5])
@pytest.mark.slow
def test_sigkill_midway_then_rerun_equals_a_clean_run(small_jaad_root, clean_cache, tmp_path, killed_after):
    out = tmp_path / "c.h5"
    videos = jaad.list_videos(small_jaad_root)
    process = start_features(small_jaad_root, out, seconds_per_video=0.4)
    parts = kill_after_parts(process, out, killed_after)
    assert process.returncode == -signal.SIGKILL
    assert killed_after <= len(parts) < len(videos)
    assert not out.exists() and not index_path(out).exists()
    holder = json.loads(lock_path(out).read_text())
    assert holder["pid"] == process.pid  # the killed process could not release its lock

    assert run_features(cfg(small_jaad_root, out)) == out  # takes the stale lock over, resumes
    assert not lock_path(out).exists() and not parts_dir(out).exists()
    assert out.read_bytes() == clean_cache.read_bytes()
    assert index_path(out).read_bytes() == index_path(clean_cache).read_bytes()
    assert check_cache(out).ok


@pytest.mark.slow
def test_sigkill_then_rerun_through_the_cli_again(small_jaad_root, clean_cache, tmp_path):
    out = tmp_path / "c.h5"
    parts = kill_after_parts(start_features(small_jaad_root, out, seconds_per_video=0.4), out, 2)
    assert parts
    rerun = start_features(small_jaad_root, out, seconds_per_video=0)
    stdout, stderr = rerun.communicate(timeout=300)
    assert rerun.returncode == 0, stderr.decode()
    assert out.read_bytes() == clean_cache.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.h5", "c.parquet"]
