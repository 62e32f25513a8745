"""A `FeaturesConfig` (dataset root, mode, output, shard) -> a complete, resumable feature cache on disk."""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from stipgraph.datasets.registry import get_reader
from stipgraph.errors import InputError
from stipgraph.extract import cache_writer
from stipgraph.extract.cache_writer import FeatureMode, output_errors

MODES = ("geometry", "visual")
SLOW_VIDEO_ENV = "STIPGRAPH_TEST_SLOW_VIDEO_SECONDS"
"""Test hook: seconds to sleep after each extracted video, to kill an extraction mid-run in tests."""


@dataclass
class FeaturesConfig:
    """Options of one `stipgraph features` run; `out`, `progress` and `shard` do not change the
    content of a video, so they are not part of `config_json`."""

    dataset: str
    root: Path
    out: Path
    mode: str = "geometry"
    split_type: str = "default"
    max_objects: int = 10
    videos: list[str] | None = None  # restrict to these video ids; None means every video
    progress: bool = True
    shard: tuple[int, int] | None = None  # (i, n), 1 <= i <= n: every n-th sorted video from the i-th


def feature_mode(cfg: FeaturesConfig) -> FeatureMode:
    """The feature mode a configuration asks for; an unknown or unavailable one is an input error."""
    if cfg.mode == "geometry":
        from stipgraph.extract import geometry

        return geometry.feature_mode(cfg)
    if cfg.mode == "visual":
        raise InputError("mode 'visual' is not available yet; use --mode geometry")
    raise InputError(f"unknown mode {cfg.mode!r}; expected one of {list(MODES)}")


def config_json(cfg: FeaturesConfig, mode: FeatureMode) -> str:
    """The configuration as stored in the cache: everything that changes the content (not the shard)."""
    videos = None if cfg.videos is None else sorted(set(cfg.videos))
    return cache_writer.canonical_json(
        {
            "dataset": cfg.dataset,
            "encoder": mode.encoder,
            "max_objects": int(cfg.max_objects),
            "mode": cfg.mode,
            "root": str(Path(cfg.root).resolve()),
            "schema_version": cache_writer.SCHEMA_VERSION,
            "split_type": cfg.split_type,
            "videos": videos,
        }
    )


def parse_shard(text: str) -> tuple[int, int]:
    """`"i/n"` (1-based, 1 <= i <= n) -> (i, n); anything else is an input error."""
    try:
        index, count = (int(part) for part in text.split("/"))
    except ValueError:
        raise InputError(f"shard {text!r} is not of the form i/n, e.g. 1/4") from None
    return check_shard((index, count))


def check_shard(shard: tuple[int, int]) -> tuple[int, int]:
    """A valid (i, n) with 1 <= i <= n, or an input error."""
    try:
        index, count = shard
        valid = all(isinstance(v, int) and not isinstance(v, bool) for v in shard) and 1 <= index <= count
    except (TypeError, ValueError):
        valid = False
    if not valid:
        raise InputError(f"shard {shard!r} must be (i, n) with 1 <= i <= n (i/n on the command line)")
    return int(index), int(count)


def shard_videos(video_ids: list[str], shard: tuple[int, int]) -> list[str]:
    """Shard i of n (1-based) of the sorted videos: positions i-1, i-1+n, i-1+2n, ..."""
    index, count = check_shard(shard)
    return sorted(video_ids)[index - 1 :: count]


def _select_videos(cfg: FeaturesConfig, available: list[str]) -> list[str]:
    if cfg.videos is None:
        return sorted(available)
    missing = sorted(set(cfg.videos) - set(available))
    if missing:
        raise InputError(f"no annotations for video(s) {missing[:5]}", cfg.root)
    return sorted(set(cfg.videos))


def _test_delay() -> None:
    value = os.environ.get(SLOW_VIDEO_ENV)
    if value:
        try:
            time.sleep(float(value))
        except ValueError:
            raise InputError(f"{SLOW_VIDEO_ENV}={value!r} is not a number of seconds") from None


def run_features(cfg: FeaturesConfig) -> Path:
    """Extract every selected video (of the shard, if any) into `cfg.out` (+ `.parquet`).

    Each video goes to its own part file first, so an interrupted run keeps the videos it
    finished and a rerun with the same configuration resumes; the cache itself appears only
    once complete. A write that fails (full disk, read-only folder) is one InputError naming
    the path, and leaves an existing cache at `cfg.out` and the finished parts as they were.
    """
    if cfg.max_objects < 0:
        raise InputError(f"max_objects must be >= 0, not {cfg.max_objects}")
    shard = None if cfg.shard is None else check_shard(cfg.shard)
    reader = get_reader(cfg.dataset)
    mode = feature_mode(cfg)
    selection = _select_videos(cfg, reader.list_videos(cfg.root))
    if not selection:
        raise InputError("no videos to extract", cfg.root)
    video_ids = selection if shard is None else shard_videos(selection, shard)
    if not video_ids:
        raise InputError(f"shard {shard[0]}/{shard[1]} has no videos: only {len(selection)} are selected", cfg.root)
    splits = reader.read_splits(cfg.root, cfg.split_type)
    content = config_json(cfg, mode)
    digest = cache_writer.config_hash(content)
    out = Path(cfg.out)
    if out.suffix == ".parquet" or out.is_dir():
        raise InputError("the output must be an HDF5 file path such as cache.h5 (its index goes beside it)", out)
    if out.parent.exists() and not out.parent.is_dir():
        raise InputError("is not a folder, so the cache cannot be written in it", out.parent)
    with output_errors(out.parent):
        out.parent.mkdir(parents=True, exist_ok=True)
    with cache_writer.extraction_lock(cache_writer.lock_path(out)):
        with output_errors(cache_writer.parts_dir(out)):
            folder = cache_writer.open_parts(cache_writer.parts_dir(out), content)
        progress = tqdm(
            video_ids, desc=f"features {cfg.dataset}", unit="video", disable=not cfg.progress, file=sys.stderr
        )
        for video_id in progress:
            part = cache_writer.part_path(folder, video_id)
            if part.exists():
                continue
            video = reader.read_video(cfg.root, video_id)
            features = mode.extract_video(video)
            with output_errors(part):
                cache_writer.write_video_part(folder, video, features, mode, digest)
            _test_delay()
        progress.close()
        fps = cache_writer.part_fps(folder, video_ids[0])  # the first video's stands for the dataset's
        info = None if shard is None else cache_writer.shard_info(shard, selection)
        attributes = cache_writer.root_attributes(mode, cfg.dataset, content, fps, shard=info)
        with output_errors(out):
            path, clipped = cache_writer.assemble_cache(folder, out, video_ids, splits, attributes)
    if clipped:
        tqdm.write(f"warning: {clipped} boxes extended past the image and were clipped to it", file=sys.stderr)
    return path
